"""Loss balance and pseudo-label coverage (issue 13, items 2-3) against hand-computed examples."""

from __future__ import annotations

import math
from types import SimpleNamespace

import pytest

torch = pytest.importorskip("torch")

from mde.model.loss import silog_loss  # noqa: E402
from mde.train.objective import batch_loss, coverage_mask, gt_top_row_fraction, per_image_silog  # noqa: E402


def lo(**kw):
    base = dict(form="thesis", lam=0.5, alpha=10.0, min_depth=0.0, balance="pooled", pseudo_weight=1.0,
                pseudo_coverage="full", pseudo_top=0.0)
    base.update(kw)
    return SimpleNamespace(**base)


def two_images():
    """Image 0: sparse GT (2 pixels), log-errors 0.2 and 0.0 → SILog(thesis, λ=.5) = .02 − .5·.01 = .015.
    Image 1: dense pseudo-label (all 16 pixels), log-error 0.1 on 8 and −0.1 on 8 → .01 − 0 = .01."""
    pred = torch.ones(2, 1, 4, 4)
    gt = torch.zeros(2, 1, 4, 4)
    gt[0, 0, 3, 0] = math.exp(0.2)
    gt[0, 0, 3, 1] = 1.0
    gt[1] = math.exp(0.1)
    gt[1, 0, :2] = math.exp(-0.1)
    return pred, gt, torch.tensor([False, True])


def test_per_image_balance_weighs_a_sparse_and_a_dense_map_equally():
    pred, gt, pseudo = two_images()
    v, has = per_image_silog(pred, gt, form="thesis", lam=0.5, alpha=10.0, min_depth=0.0)
    assert v.tolist() == pytest.approx([0.015, 0.01]) and has.tolist() == [True, True]
    assert float(batch_loss(pred, gt, pseudo, lo(balance="image"))) == pytest.approx((0.015 + 0.01) / 2)
    # weight 0.5 on the pseudo-labelled image: (.015 + .5·.01) / 1.5
    assert float(batch_loss(pred, gt, pseudo, lo(balance="image", pseudo_weight=0.5))) == pytest.approx(0.02 / 1.5)
    # pooled (thesis): 18 pixels, d = (.2, 0, 8×.1, 8×−.1): mean d = .2/18, mean d² = (.04 + .16)/18
    pooled = 0.2 / 18 - 0.5 * (0.2 / 18) ** 2
    assert float(batch_loss(pred, gt, pseudo, lo())) == pytest.approx(pooled)
    # the pooled loss is the dense map's (≈ .011): the sparse GT image barely counts
    assert abs(pooled - 0.01) < abs(pooled - 0.015)


def test_source_balance_is_l_gt_plus_w_l_pseudo():
    pred, gt, pseudo = two_images()
    got = float(batch_loss(pred, gt, pseudo, lo(balance="source", pseudo_weight=0.25)))
    assert got == pytest.approx(0.015 + 0.25 * 0.01)
    # a batch with GT images only: L_gt, and the graph survives for backward
    p = pred[:1].clone().requires_grad_(True)
    only_gt = batch_loss(p, gt[:1], torch.tensor([False]), lo(balance="source"))
    only_gt.backward()
    assert only_gt.item() == pytest.approx(0.015) and p.grad is not None


def test_image_balance_in_bts_form_matches_silog_per_image():
    pred, gt, pseudo = two_images()
    kw = dict(form="bts", lam=0.85, alpha=10.0, min_depth=0.0)
    each = [float(silog_loss(pred[i:i + 1], gt[i:i + 1], **kw)) for i in range(2)]
    got = float(batch_loss(pred, gt, pseudo, lo(balance="image", form="bts", lam=0.85)))
    assert got == pytest.approx(sum(each) / 2, rel=1e-6)


def test_pooled_default_is_the_thesis_loss_bit_for_bit():
    g = torch.Generator().manual_seed(0)
    pred = torch.rand(4, 1, 8, 16, generator=g) * 50 + 1
    gt = torch.rand(4, 1, 8, 16, generator=g) * 60 * (torch.rand(4, 1, 8, 16, generator=g) > 0.7)
    a = silog_loss(pred, gt, form="bts", lam=0.85, alpha=10.0, min_depth=0.0)
    b = batch_loss(pred, gt, torch.tensor([False, True, True, False]), lo(form="bts", lam=0.85))
    assert a.item() == b.item() and torch.equal(a, b)


def test_top_coverage_drops_exactly_the_top_rows_of_pseudo_labels():
    m = coverage_mask((2, 1, 8, 4), 0.25)
    assert m[:, :, :2].sum() == 0 and bool(m[:, :, 2:].all())
    pred, gt, pseudo = two_images()
    cfg = lo(balance="image", pseudo_coverage="top", pseudo_top=0.5)
    base = float(batch_loss(pred, gt, pseudo, cfg, top_fraction=0.5))
    # Without the top half of image 1 (rows 0-1, error −0.1) its SILog is that of a constant
    # error 0.1: .01 − .5·.01 = .005; image 0's GT lies in row 3 and is kept: (.015 + .005) / 2.
    assert base == pytest.approx((0.015 + 0.005) / 2)
    changed = pred.clone()
    changed[1, 0, :2] = 7.0  # the pseudo-labelled image's top rows: masked, no effect
    assert float(batch_loss(changed, gt, pseudo, cfg, top_fraction=0.5)) == pytest.approx(base)
    gt_top = gt.clone()
    gt_top[0, 0, 0, 0] = 3.0  # a GT pixel in the top rows of a GT image: it counts
    assert float(batch_loss(pred, gt_top, pseudo, cfg, top_fraction=0.5)) != pytest.approx(base)
    # the same rows of a GT image are never masked
    assert float(batch_loss(pred, gt_top, torch.tensor([False, False]), cfg, top_fraction=0.5)) == pytest.approx(
        float(batch_loss(pred, gt_top, torch.tensor([False, False]), cfg)))


def test_gt_top_row_fraction_on_a_split(tiny_data):
    frac = gt_top_row_fraction(tiny_data / "labeled")
    # The synthetic velodyne, like KITTI's, sees nothing in the top of the frame.
    assert 0.05 < frac < 0.7


def test_config_keys_validate_and_keep_old_hashes():
    from mde.errors import ConfigError
    from mde.train.config import load_config

    base = load_config("thesis")
    assert not {"balance", "pseudo_weight", "pseudo_coverage", "pseudo_top"} & set(base.to_dict()["loss"])
    c = load_config("thesis", ["loss.balance=image", "loss.pseudo_weight=0.5"])
    assert c.to_dict()["loss"]["balance"] == "image" and c.hash() != base.hash()
    with pytest.raises(ConfigError, match="pseudo_top"):
        load_config("thesis", ["loss.pseudo_coverage=top"])
    with pytest.raises(ConfigError, match="pseudo_top"):
        load_config("thesis", ["loss.pseudo_top=0.3"])
    with pytest.raises(ConfigError, match="loss.balance"):
        load_config("thesis", ["loss.balance=mean"])
    assert load_config("thesis", ["loss.pseudo_coverage=top", "loss.pseudo_top=0.3"]).loss.pseudo_top == 0.3


# --- confidence (issue 13 item 1) -------------------------------------------------------------

def conf_batch():
    """Image 0: GT (2 pixels); image 1: a dense pseudo-label whose confidences are 0, 1/15, …, 1
    along its 16 pixels in row-major order."""
    pred, gt, pseudo = two_images()
    conf = torch.ones(2, 1, 4, 4)
    conf[1, 0] = torch.arange(16, dtype=torch.float32).view(4, 4) / 15
    return pred, gt, pseudo, conf


def test_threshold_drops_exactly_the_pixels_below_it():
    from mde.train.objective import confidence_mask

    pred, gt, pseudo, conf = conf_batch()
    valid = gt > 0
    m = confidence_mask(conf, valid, pseudo, "threshold", threshold=0.5, keep=1.0)
    # pseudo image: pixels 8..15 have confidence ≥ 0.5 (7.5/15), 0..7 are dropped; GT untouched
    assert m[1, 0].flatten().tolist() == [False] * 8 + [True] * 8
    assert bool(m[0].all())
    # a confidence exactly at the threshold stays
    m = confidence_mask(conf, valid, pseudo, "threshold", threshold=3 / 15, keep=1.0)
    assert int(m[1].sum()) == 13
    # in the loss: the pooled SILog over GT + the kept half of the pseudo-label
    got = float(batch_loss(pred, gt, pseudo, lo(confidence="threshold", confidence_threshold=0.5,
                                                confidence_keep=0.8), confidence=conf))
    mask = torch.ones_like(gt, dtype=torch.bool)
    mask[1, 0] = torch.arange(16).view(4, 4) >= 8
    want = float(silog_loss(pred, gt, form="thesis", lam=0.5, alpha=10.0, min_depth=0.0, mask=mask))
    assert got == pytest.approx(want, rel=1e-7)


def test_keep_keeps_the_top_fraction_of_each_image_valid_pixels():
    from mde.train.objective import confidence_mask

    pred, gt, pseudo, conf = conf_batch()
    valid = gt > 0
    m = confidence_mask(conf, valid, pseudo, "keep", threshold=0.5, keep=0.75)
    assert m[1, 0].flatten().tolist() == [False] * 4 + [True] * 12  # 12 of 16
    # counted among valid pixels only: with the top half of the map invalid, ⌈0.5·8⌉ = 4 of the 8 left
    v2 = valid.clone()
    v2[1, 0, :2] = False
    m = confidence_mask(conf, v2, pseudo, "keep", threshold=0.5, keep=0.5)
    assert (m[1, 0] & v2[1, 0]).flatten().tolist() == [False] * 12 + [True] * 4
    # ties at the cut are all kept
    flat = torch.full((2, 1, 4, 4), 0.5)
    assert bool(confidence_mask(flat, valid, pseudo, "keep", threshold=0.5, keep=0.1)[1].all())


def test_weight_mode_is_a_weighted_silog():
    from mde.train.objective import weighted_silog

    pred, gt, pseudo, conf = conf_batch()
    kw = dict(form="thesis", lam=0.5, alpha=10.0, min_depth=0.0)
    # all weights 1 = the plain SILog; 0/1 weights = a mask
    ones = torch.ones_like(gt)
    assert float(weighted_silog(pred, gt, ones, **kw)[0]) == pytest.approx(float(silog_loss(pred, gt, **kw)), rel=1e-6)
    half = (torch.arange(16).view(1, 1, 4, 4) >= 8).float().expand(2, 1, 4, 4)
    assert float(weighted_silog(pred, gt, half, **kw)[0]) == pytest.approx(
        float(silog_loss(pred, gt, mask=half.bool(), **kw)), rel=1e-6)
    # by hand: GT pixels weight 1 (errors .2, 0), pseudo pixel i weight i/15 (error −.1 for i < 8, +.1 after)
    w = [1.0, 1.0] + [i / 15 for i in range(16)]
    e = [0.2, 0.0] + [-0.1] * 8 + [0.1] * 8
    sw = sum(w)
    md = sum(a * b for a, b in zip(w, e)) / sw
    md2 = sum(a * b * b for a, b in zip(w, e)) / sw
    got = float(batch_loss(pred, gt, pseudo, lo(confidence="weight", confidence_threshold=0.5, confidence_keep=0.8),
                           confidence=conf))
    assert got == pytest.approx(md2 - 0.5 * md * md, rel=1e-6)
    # per image: the GT image's SILog and the pseudo image's weighted one, averaged
    wp, ep = w[2:], e[2:]
    s = sum(wp)
    v1 = sum(a * b * b for a, b in zip(wp, ep)) / s - 0.5 * (sum(a * b for a, b in zip(wp, ep)) / s) ** 2
    got = float(batch_loss(pred, gt, pseudo, lo(balance="image", confidence="weight", confidence_threshold=0.5,
                                                confidence_keep=0.8), confidence=conf))
    assert got == pytest.approx((0.015 + v1) / 2, rel=1e-6)


def test_confidence_needs_the_map_and_does_nothing_without_pseudo_labels():
    pred, gt, pseudo, conf = conf_batch()
    with pytest.raises(ValueError, match="confidence map"):
        batch_loss(pred, gt, pseudo, lo(confidence="keep", confidence_threshold=0.5, confidence_keep=0.8))
    only_gt = torch.tensor([False, False])
    a = batch_loss(pred, gt, only_gt, lo(confidence="weight", confidence_threshold=0.5, confidence_keep=0.8))
    assert torch.equal(a, batch_loss(pred, gt, only_gt, lo()))


def test_confidence_config_keys_validate_and_keep_old_hashes():
    from mde.errors import ConfigError
    from mde.train.config import load_config

    base = load_config("thesis")
    assert not {"confidence", "confidence_threshold", "confidence_keep"} & set(base.to_dict()["loss"])
    assert "mc_passes" not in base.to_dict()["pseudo"]
    c = load_config("thesis", ["loss.confidence=keep", "pseudo.confidence=flip"])
    assert c.loss.confidence == "keep" and c.hash() != base.hash()
    assert load_config("thesis", ["pseudo.confidence=mc_dropout", "pseudo.mc_passes=4"]).pseudo.mc_passes == 4
    for bad, match in ((["loss.confidence=top"], "loss.confidence"), (["loss.confidence_keep=0"], "confidence_keep"),
                       (["loss.confidence_threshold=1.5"], "confidence_threshold"),
                       (["pseudo.mc_passes=1"], "mc_passes"), (["pseudo.confidence=ensemble"], "pseudo.confidence")):
        with pytest.raises(ConfigError, match=match):
            load_config("thesis", bad)
    # a student that reads confidences needs a generation that stores them
    with pytest.raises(ConfigError, match="pseudo.confidence"):
        load_config({"iterate": {"student": {"loss": {"confidence": "keep"}}}})
    ok = load_config({"iterate": {"student": {"loss": {"confidence": "keep"}}}, "pseudo": {"confidence": "flip"}})
    assert ok.pseudo.confidence == "flip"
