"""Tests of the stereo self-supervision (Modified Monodepth, thesis Table 4.5): Monodepth's loss
and pair augmentation (mde.stereo), the disparity models (mde.model.stereo) and the KITTI 2015
scoring as Monodepth scores it (mde.eval.stereo2015, protocol "monodepth").

The synthetic stereo pair is rendered here with exact depth: a rectified pair (right camera B to
the right of the left one) looking at a background plane, a ground plane and a near box. Each
surface carries a smooth texture defined on the 3-D point, so both views are exact renderings
of one world and the left view's disparity is exactly f·B/Z.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import shutil
import time
import warnings
from pathlib import Path

import numpy as np
import pytest

import torch
import torch.nn.functional as F

from mde.errors import InputError

ROOT = Path(__file__).resolve().parents[1]
SHARED = Path(os.environ.get("MDE_SHARED_DATA", ROOT.parent / "shared" / "data"))
IN_CI = os.environ.get("CI", "").lower() == "true"

STEREO_SAMPLE = "kitti_stereo2015_sample"
KEY = "000046_10"
MEASURED: dict[str, float] = {}  # numbers the tests measure, printed with -s


def sample(*parts: str) -> Path:
    p = SHARED.joinpath(*parts)
    if not p.exists():
        if IN_CI:
            pytest.fail(f"CI=true but sample data is missing: {p}")
        pytest.skip(f"sample data not available: {p}")
    return p


def report(name: str, value: float) -> None:
    MEASURED[name] = float(value)
    print(f"[measured] {name} = {value:.6g}")


# ---------------------------------------------------------------------------------------------
# A synthetic rectified stereo pair with exact depth


class Scene:
    """Background plane Z = zb, ground plane Y = cam_h (y points down) and a box face at Z = zn
    spanning box_x × box_y; both cameras share f, cx, cy (rectified), the right one sits at
    X = baseline."""

    def __init__(self, h=96, w=256, f=200.0, baseline=0.54, zb=40.0, cam_h=1.6, zn=6.0,
                 box_x=(-1.2, 0.4), box_y=(-0.8, 1.6), box=True, seed=0):
        self.h, self.w, self.f, self.baseline = h, w, f, baseline
        self.cx, self.cy = (w - 1) / 2.0, h * 0.4
        self.zb, self.cam_h, self.zn = zb, cam_h, zn
        self.box_x, self.box_y, self.box = box_x, box_y, box
        rng = np.random.default_rng(seed)
        # per surface: K sinusoids per channel, wavelengths 6–30 px in left-image coordinates
        self.waves = []
        for _ in range(3):
            k = 10
            lam = rng.uniform(6.0, 30.0, (3, k))
            theta = rng.uniform(0, np.pi, (3, k))
            phase = rng.uniform(0, 2 * np.pi, (3, k))
            amp = rng.uniform(0.02, 0.06, (3, k))
            base = rng.uniform(0.3, 0.7, 3)
            self.waves.append((lam, theta, phase, amp, base))

    def _texture(self, surface: np.ndarray, u: np.ndarray, v: np.ndarray) -> np.ndarray:
        out = np.zeros((3,) + u.shape)
        for s, (lam, theta, phase, amp, base) in enumerate(self.waves):
            m = surface == s
            if not m.any():
                continue
            uu, vv = u[m], v[m]
            for c in range(3):
                arg = (2 * np.pi / lam[c])[:, None] * (np.cos(theta[c])[:, None] * uu + np.sin(theta[c])[:, None] * vv)
                out[c][m] = base[c] + (amp[c][:, None] * np.sin(arg + phase[c][:, None])).sum(0)
        return np.clip(out, 0.0, 1.0)

    def render(self, cam_x: float) -> tuple[np.ndarray, np.ndarray]:
        """(image 3×H×W in [0, 1], depth Z H×W) of a camera at X = cam_x."""
        ys, xs = np.mgrid[0 : self.h, 0 : self.w].astype(np.float64)
        rx, ry = (xs - self.cx) / self.f, (ys - self.cy) / self.f  # ray direction (rx, ry, 1)
        z = np.full(xs.shape, self.zb)
        surface = np.zeros(xs.shape, np.int64)  # 0 background, 1 ground, 2 box
        with np.errstate(divide="ignore"):
            zg = np.where(ry > 0, self.cam_h / np.where(ry > 0, ry, 1.0), np.inf)
        ground = zg < z
        z, surface = np.where(ground, zg, z), np.where(ground, 1, surface)
        if self.box:
            bx, by = cam_x + rx * self.zn, ry * self.zn
            hit = ((bx >= self.box_x[0]) & (bx <= self.box_x[1]) & (by >= self.box_y[0])
                   & (by <= self.box_y[1]) & (self.zn < z))
            z, surface = np.where(hit, self.zn, z), np.where(hit, 2, surface)
        world_x = cam_x + rx * z
        u = self.f * world_x / z  # the point's column offset in the left camera
        v = ys - self.cy  # rectified: the same row in both cameras
        return self._texture(surface, u, v), z

    def pair(self):
        """Torch (left, right, disp_left, disp_right): images 1×3×H×W, disparities 1×1×H×W as
        fractions of the width (d = f·B/Z / W)."""
        il, zl = self.render(0.0)
        ir, zr = self.render(self.baseline)
        t = lambda a: torch.from_numpy(np.ascontiguousarray(a, np.float32))[None]  # noqa: E731
        dl = self.f * self.baseline / zl / self.w
        dr = self.f * self.baseline / zr / self.w
        return t(il), t(ir), t(dl[None]), t(dr[None])


def residual(a, b) -> float:
    return float((a - b).abs().mean())


# ---------------------------------------------------------------------------------------------
# Warping, SSIM, smoothness, left-right consistency


def test_warp_with_exact_disparity_reconstructs_the_left_view():
    from mde.stereo import appearance_loss, warp_left, warp_right

    left, right, dl, dr = Scene().pair()
    exact = residual(warp_left(right, dl), left)
    zero = residual(right, left)  # warp with zero disparity = the right image itself
    assert residual(warp_left(right, torch.zeros_like(dl)), left) == pytest.approx(zero, abs=1e-7)
    too_far = residual(warp_left(right, 0.7 * dl), left)
    too_near = residual(warp_left(right, 1.3 * dl), left)
    shifted = residual(warp_left(right, dl + 2.0 / left.shape[-1]), left)  # +2 px
    wrong_sign = residual(warp_left(right, -dl), left)
    for name, v in (("exact", exact), ("zero", zero), ("0.7x", too_far), ("1.3x", too_near),
                    ("+2px", shifted), ("wrong_sign", wrong_sign)):
        report(f"warp_l1_left_{name}", v)
    assert exact < 0.2 * min(zero, too_far, too_near, shifted, wrong_sign)
    # the right view from the left one, with the right camera's own disparity
    exact_r = residual(warp_right(left, dr), right)
    report("warp_l1_right_exact", exact_r)
    assert exact_r < 0.2 * residual(left, right)
    # the photometric (appearance) term ranks the same way
    ap = {k: float(appearance_loss(left, warp_left(right, d))) for k, d in
          (("exact", dl), ("zero", torch.zeros_like(dl)), ("1.3x", 1.3 * dl))}
    for k, v in ap.items():
        report(f"appearance_left_{k}", v)
    assert ap["exact"] < 0.3 * min(ap["zero"], ap["1.3x"])


def test_sample_horizontal_is_horizontal_linear_and_border_replicating():
    from mde.stereo import sample_horizontal

    img = torch.arange(2 * 3 * 4 * 5, dtype=torch.float64).reshape(2, 3, 4, 5)
    w = img.shape[-1]
    # a constant offset of 0.5 px interpolates halfway between neighbours, row by row
    out = sample_horizontal(img, torch.full((2, 1, 4, 5), 0.5 / w, dtype=torch.float64))
    want = torch.cat([(img[..., :-1] + img[..., 1:]) / 2, img[..., -1:]], dim=-1)
    torch.testing.assert_close(out, want)
    # integer offsets move pixels exactly; beyond the border the edge pixel repeats
    out = sample_horizontal(img, torch.full((2, 1, 4, 5), -2.0 / w, dtype=torch.float64))
    torch.testing.assert_close(out[..., 2:], img[..., :-2])
    torch.testing.assert_close(out[..., :2], img[..., :1].expand(-1, -1, -1, 2))
    # the gradient w.r.t. the offset is W·(right neighbour − left neighbour)
    off = torch.full((1, 1, 1, 5), 0.25 / w, dtype=torch.float64, requires_grad=True)
    row = torch.tensor([[[[0.0, 1.0, 4.0, 9.0, 16.0]]]], dtype=torch.float64)
    sample_horizontal(row, off).sum().backward()
    torch.testing.assert_close(off.grad[0, 0, 0, :4], w * torch.tensor([1.0, 3.0, 5.0, 7.0], dtype=torch.float64))
    with pytest.raises(ValueError):
        sample_horizontal(img, torch.zeros(2, 2, 4, 5))


def _ssim_numpy(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """SSIM over 3×3 windows (box mean, population variance, valid positions), C1 = 0.01²,
    C2 = 0.03² — written independently of mde.stereo."""
    from numpy.lib.stride_tricks import sliding_window_view as win

    wx, wy = win(x, (3, 3), axis=(-2, -1)), win(y, (3, 3), axis=(-2, -1))
    mx, my = wx.mean(axis=(-2, -1)), wy.mean(axis=(-2, -1))
    vx = ((wx - mx[..., None, None]) ** 2).mean(axis=(-2, -1))
    vy = ((wy - my[..., None, None]) ** 2).mean(axis=(-2, -1))
    cxy = ((wx - mx[..., None, None]) * (wy - my[..., None, None])).mean(axis=(-2, -1))
    c1, c2 = 0.01**2, 0.03**2
    return ((2 * mx * my + c1) * (2 * cxy + c2)) / ((mx**2 + my**2 + c1) * (vx + vy + c2))


def test_ssim_equals_an_independent_numpy_implementation():
    from mde.stereo import dssim, ssim

    rng = np.random.default_rng(3)
    x = rng.uniform(0, 1, (2, 3, 17, 23))
    y = np.clip(x + rng.normal(0, 0.1, x.shape), 0, 1)
    got = ssim(torch.from_numpy(x), torch.from_numpy(y)).numpy()
    want = _ssim_numpy(x, y)
    assert got.shape == want.shape == (2, 3, 15, 21)
    np.testing.assert_allclose(got, want, rtol=0, atol=1e-12)
    report("ssim_max_abs_diff_vs_numpy", float(np.abs(got - want).max()))
    same = ssim(torch.from_numpy(x), torch.from_numpy(x)).numpy()
    np.testing.assert_allclose(same, 1.0, atol=1e-12)
    d = dssim(torch.from_numpy(x), torch.from_numpy(y)).numpy()
    np.testing.assert_allclose(d, np.clip((1 - want) / 2, 0, 1), atol=1e-12)


def test_left_right_term_is_zero_for_a_consistent_pair():
    from mde.stereo import lr_consistency_loss

    # a fronto-parallel plane: d_l = d_r = constant; the ground + background scene: both
    # disparities depend on the row only. Either way the pair is exactly consistent.
    const = torch.full((1, 1, 8, 32), 0.05)
    for dl, dr in ((const, const.clone()), Scene(box=False).pair()[2:]):
        a, b = lr_consistency_loss(dl, dr)
        assert float(a) == 0.0 and float(b) == 0.0
    # with the box, the exact pair is consistent except at its occlusion edges; a mismatched
    # pair is not
    _, _, dl, dr = Scene().pair()
    exact = sum(float(t) for t in lr_consistency_loss(dl, dr))
    mismatched = sum(float(t) for t in lr_consistency_loss(dl, 1.5 * dr))
    swapped_scene = sum(float(t) for t in lr_consistency_loss(dl, torch.flip(dr, dims=[-1])))
    report("lr_exact", exact)
    report("lr_right_x1.5", mismatched)
    report("lr_right_flipped", swapped_scene)
    assert exact < 0.2 * min(mismatched, swapped_scene)  # only the occlusion strips of the box differ


def test_smoothness_is_edge_aware():
    from mde.stereo import smoothness_loss

    img = torch.zeros(1, 3, 8, 16)
    img[..., 8:] = 1.0  # an image edge between columns 7 and 8
    step = torch.zeros(1, 1, 8, 16)
    step[..., 8:] = 0.1  # a disparity edge at the same place
    flat_img = torch.zeros_like(img)
    at_edge = float(smoothness_loss(step, img, "x"))
    no_edge = float(smoothness_loss(step, flat_img, "x"))
    assert no_edge == pytest.approx(0.1 / 15)  # one jump of 0.1 over 15 column gradients
    assert at_edge == pytest.approx(no_edge * math.exp(-1.0))
    assert float(smoothness_loss(torch.full_like(step, 0.2), img)) == 0.0
    # "xy" adds the vertical term
    ramp = torch.linspace(0, 0.7, 8).view(1, 1, 8, 1).expand(1, 1, 8, 16)
    assert float(smoothness_loss(ramp, flat_img, "x")) == 0.0
    assert float(smoothness_loss(ramp, flat_img, "xy")) == pytest.approx(0.1)


# ---------------------------------------------------------------------------------------------
# Pair augmentation


def test_flip_swap_keeps_the_pair_consistent():
    from mde.stereo import flip_swap, lr_consistency_loss, random_flip_swap, warp_left, warp_right

    left, right, dl, dr = Scene().pair()
    fl, fr = flip_swap(left, right)
    fdl, fdr = flip_swap(dl, dr)
    orig_l = residual(warp_left(right, dl), left)
    orig_r = residual(warp_right(left, dr), right)
    flipped_l = residual(warp_left(fr, fdl), fl)
    flipped_r = residual(warp_right(fl, fdr), fr)
    plain_flip = residual(warp_left(torch.flip(right, [-1]), torch.flip(dl, [-1])), torch.flip(left, [-1]))
    report("warp_l1_flip_swap_left", flipped_l)
    report("warp_l1_plain_flip_left", plain_flip)
    # the flipped pair's left view is the mirrored right view, and vice versa: same residuals
    assert flipped_l == pytest.approx(orig_r, rel=1e-5)
    assert flipped_r == pytest.approx(orig_l, rel=1e-5)
    assert max(flipped_l, flipped_r) < 0.2 * residual(fl, fr)
    # a plain mirror of both views (no swap) puts the cameras the wrong way round
    assert plain_flip > 4 * flipped_l
    a, b = lr_consistency_loss(fdl, fdr)
    c, d = lr_consistency_loss(dl, dr)
    assert float(a + b) == pytest.approx(float(c + d), rel=1e-5)
    # random per-sample version
    g = torch.Generator().manual_seed(0)
    L, R = torch.cat([left] * 16), torch.cat([right] * 16)
    rl, rr, flipped = random_flip_swap(L, R, g)
    assert 0 < int(flipped.sum()) < 16
    for i in range(16):
        want = (fl[0], fr[0]) if flipped[i] else (left[0], right[0])
        assert torch.equal(rl[i], want[0]) and torch.equal(rr[i], want[1])


def test_photometric_augmentation_is_shared_by_both_views():
    from mde.stereo import MONODEPTH_PHOTOMETRIC, apply_photometric, draw_photometric, photometric_pair

    n = 400
    g = torch.Generator().manual_seed(1)
    params = draw_photometric(n, g)
    assert 0.4 < float(params.apply.float().mean()) < 0.6  # p = 0.5
    for t, (lo, hi) in ((params.gamma, (0.8, 1.2)), (params.brightness, (0.5, 2.0)), (params.gain, (0.8, 1.2))):
        assert float(t.min()) >= lo and float(t.max()) <= hi and float(t.max() - t.min()) > 0.5 * (hi - lo)
    assert MONODEPTH_PHOTOMETRIC["brightness"] == (0.5, 2.0)
    rng = np.random.default_rng(0)
    left = torch.from_numpy(rng.uniform(0, 1, (8, 3, 5, 6)).astype(np.float32))
    right = torch.from_numpy(rng.uniform(0, 1, (8, 3, 5, 6)).astype(np.float32))
    al, ar = photometric_pair(left, right, torch.Generator().manual_seed(7))
    p = draw_photometric(8, torch.Generator().manual_seed(7))  # the same draw
    for img, out in ((left, al), (right, ar)):
        for i in range(8):
            if p.apply[i]:
                want = (img[i] ** p.gamma[i] * p.brightness[i] * p.gain[i].view(3, 1, 1)).clamp(0, 1)
            else:
                want = img[i]
            torch.testing.assert_close(out[i], want)
    assert torch.equal(apply_photometric(left[0], draw_photometric(1, torch.Generator().manual_seed(7))),
                       al[0])


def test_rust_loader_colour_block_matches_the_torch_reference_per_pair():
    """The loader's colour block (mde.data.augment, Rust) draws per (seed, epoch, index); with
    MONODEPTH_PHOTOMETRIC and the same index for both views it gives the pair one shared draw
    that equals apply_photometric's result: how the loader's stereo pairs can plug in."""
    from mde.data.augment import augment_sample
    from mde.stereo import MONODEPTH_PHOTOMETRIC, PhotometricParams, apply_photometric

    cfg = {"preset": "none", **{k: list(v) if isinstance(v, tuple) else v for k, v in MONODEPTH_PHOTOMETRIC.items()}}
    rng = np.random.default_rng(4)
    img_l, img_r = (rng.integers(0, 256, (6, 10, 3), dtype=np.uint8) for _ in range(2))
    applied = 0
    for index in range(12):
        out_l, _, p_l = augment_sample(img_l, None, cfg, 3, 1, index)
        out_r, _, p_r = augment_sample(img_r, None, cfg, 3, 1, index)
        assert p_l == p_r and not p_l["flip"]
        applied += bool(p_l["color"])
        params = PhotometricParams(apply=torch.tensor([bool(p_l["color"])]), gamma=torch.tensor([p_l["gamma"]]),
                                   brightness=torch.tensor([p_l["brightness"]]), gain=torch.tensor([p_l["gain"]]))
        for img, out in ((img_l, out_l), (img_r, out_r)):
            ref = apply_photometric(torch.from_numpy(img).permute(2, 0, 1).float()[None] / 255.0, params)[0]
            np.testing.assert_allclose(out, ref.numpy(), atol=2e-6)
    assert 0 < applied < 12


# ---------------------------------------------------------------------------------------------
# The loss as a whole, and a tiny optimisation


def test_stereo_loss_terms_and_validation():
    from mde.stereo import StereoLoss, StereoLossConfig, stereo_loss

    left, right, dl, dr = Scene(h=64, w=128, f=100.0).pair()
    exact = [torch.cat([dl, dr], 1)]
    for s in (1, 2, 3):
        exact.append(F.interpolate(exact[0], scale_factor=0.5**s, mode="area"))
    zero = [torch.zeros_like(d) for d in exact]
    t_exact = stereo_loss(exact, left, right)
    t_zero = stereo_loss(zero, left, right)
    report("loss_total_exact", float(t_exact.total))
    report("loss_total_zero", float(t_zero.total))
    assert float(t_exact.appearance) < 0.5 * float(t_zero.appearance)
    assert float(t_zero.smoothness) == 0.0 and float(t_zero.lr) == 0.0
    cfg = StereoLossConfig()
    assert float(t_exact.total) == pytest.approx(
        float(t_exact.appearance + cfg.smoothness_weight * t_exact.smoothness + cfg.lr_weight * t_exact.lr))
    assert float(StereoLoss(cfg)(exact, left, right).total) == pytest.approx(float(t_exact.total))
    x_only = stereo_loss(exact, left, right, StereoLossConfig(smoothness_axes="x"))
    assert float(x_only.smoothness) < float(t_exact.smoothness)
    with pytest.raises(ValueError, match="scales"):
        stereo_loss(exact[:3], left, right)
    with pytest.raises(ValueError, match="N×2"):
        stereo_loss([d[:, :1] for d in exact], left, right)
    with pytest.raises(ValueError):
        StereoLossConfig(smoothness_axes="y")


def test_tiny_optimisation_lowers_the_photometric_loss():
    from mde.model.stereo import DisparityHead
    from mde.stereo import stereo_loss

    torch.manual_seed(0)

    class Tiny(torch.nn.Module):
        def __init__(self) -> None:
            super().__init__()
            self.body = torch.nn.Sequential(
                torch.nn.Conv2d(3, 16, 3, padding=1), torch.nn.ELU(),
                torch.nn.Conv2d(16, 16, 3, padding=1), torch.nn.ELU())
            self.heads = torch.nn.ModuleList(DisparityHead(16) for _ in range(4))

        def forward(self, x):
            f = self.body(x)
            return [h(F.avg_pool2d(f, 2**s) if s else f) for s, h in enumerate(self.heads)]

    left, right, _, _ = Scene(h=64, w=128, f=100.0).pair()
    model = Tiny()
    opt = torch.optim.Adam(model.parameters(), lr=1e-2)
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # a net this small only loses from threads on a busy 2-core machine
    try:
        start = time.perf_counter()
        history = []
        for _ in range(25):
            terms = stereo_loss(model(left), left, right)
            history.append(float(terms.appearance.detach()))
            opt.zero_grad()
            terms.total.backward()
            opt.step()
        with torch.no_grad():
            final = float(stereo_loss(model(left), left, right).appearance)
        elapsed = time.perf_counter() - start
    finally:
        torch.set_num_threads(threads)
    report("opt_photometric_start", history[0])
    report("opt_photometric_end", final)
    report("opt_seconds", elapsed)
    assert final < 0.8 * history[0]
    assert elapsed < 30


# ---------------------------------------------------------------------------------------------
# The two registry models


@pytest.mark.parametrize("name", ["monodepth-effnet-b0", "monodepth-effnet-b0-wasp"])
def test_registry_models_give_four_disparity_scales(name):
    from mde.model import WaspRateWarning, create, create_from_config, list_models
    from mde.model.stereo import StereoDisparityModel, left_disparity
    from mde.stereo import stereo_loss

    assert name in list_models("stereo") and name in list_models("all")
    assert name not in list_models()  # the depth list is unchanged
    model = create(name)
    assert isinstance(model, StereoDisparityModel) and model.prediction_kind == "disparity"
    x = torch.randn(2, 3, 64, 128)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", WaspRateWarning)  # a 2×4 stride-32 map at this size
        out = model(x)
    assert [tuple(o.shape) for o in out] == [(2, 2, 64 // 2**s, 128 // 2**s) for s in range(4)]
    for o in out:
        assert float(o.detach().min()) > 0 and float(o.detach().max()) < 0.3
    assert tuple(left_disparity(out).shape) == (2, 1, 64, 128)
    stereo_loss(out, torch.rand(2, 3, 64, 128), torch.rand(2, 3, 64, 128)).total.backward()
    assert all(p.grad is not None for p in model.decoder.parameters())
    # the config round-trips through a checkpoint dict
    cfg = model.config.to_dict()
    assert cfg["name"] == name and cfg["max_disparity"] == 0.3
    again = create_from_config(json.loads(json.dumps(cfg)))
    again.load_state_dict(model.state_dict())
    with pytest.raises(TypeError, match="max_depth"):
        create(name, max_depth=50.0)
    with pytest.raises(TypeError, match="unknown stereo model options"):
        create(name, decoder="x")


def test_b7_models_have_the_thesis_encoder_and_disparity_heads():
    from mde.model import count_parameters, create

    # built on the meta device (shapes without weights); the forward shapes are those of the
    # B0 test above, the code is the same
    with torch.device("meta"):
        mono, wasp = create("monodepth-effnet-b7"), create("monodepth-effnet-b7-wasp")
    for model in (mono, wasp):
        assert model.feature_channels == (32, 48, 80, 224, 640, 2560)
    assert [h.conv.in_channels for h in mono.decoder.heads] == [16, 32, 64, 128]
    assert mono.decoder.iconv32[0].in_channels == 2560 + 640
    assert [h.conv.in_channels for h in wasp.decoder.side_heads] == [32, 64, 128]
    assert wasp.decoder.out[-1].out_channels == 2
    report("params_monodepth_effnet_b7_M", count_parameters(mono) / 1e6)
    report("params_monodepth_effnet_b7_wasp_M", count_parameters(wasp) / 1e6)


# ---------------------------------------------------------------------------------------------
# KITTI 2015 scored as Monodepth scores it


FOCAL_1242 = 721.5377


def _read_png(path: Path) -> np.ndarray:
    from PIL import Image

    with Image.open(path) as im:
        return np.array(im)


def _write_png16(path: Path, a: np.ndarray) -> None:
    from PIL import Image

    path.parent.mkdir(parents=True, exist_ok=True)
    Image.fromarray(np.ascontiguousarray(a, np.uint16)).save(path)
    assert np.array_equal(_read_png(path), a)


@pytest.fixture
def stereo_root(tmp_path) -> Path:
    """The KITTI 2015 sample plus a disp_noc_0 (the sample ships only disp_occ_0): the occ map
    with a lattice of pixels removed (standing in for occlusions) and a small patch of 2-px
    disparity (≈ 195 m, beyond the 80 m cap, which the monodepth protocol does not apply to GT)."""
    src = sample(STEREO_SAMPLE, "training")
    root = tmp_path / "kitti2015" / "training"
    for d in ("image_2", "image_3", "disp_occ_0"):
        shutil.copytree(src / d, root / d)
    occ = _read_png(src / "disp_occ_0" / f"{KEY}.png")
    rows, cols = np.mgrid[0 : occ.shape[0], 0 : occ.shape[1]]
    noc = np.where((rows // 3 + cols // 7) % 4 == 0, 0, occ).astype(np.uint16)
    noc[300:310, 600:640] = 2 * 256
    _write_png16(root / "disp_noc_0" / f"{KEY}.png", noc)
    return root


def _monodepth_reference(gt_disp: np.ndarray, pred_disp_px: np.ndarray | None = None,
                         pred_depth: np.ndarray | None = None) -> dict[str, float]:
    """Monodepth's KITTI-split figures for one image, from plain numpy (independent of mde.eval):
    mask = GT disparity > 0, depth = f·0.54/disparity, predictions clamped to [1e-3, 80]."""
    f = {1242: 721.5377, 1241: 718.856, 1224: 707.0493, 1238: 718.3351}[gt_disp.shape[1]]
    mask = gt_disp > 0
    gd = gt_disp[mask]
    g = f * 0.54 / gd
    if pred_disp_px is not None:
        pdisp = pred_disp_px[mask]
        p = np.clip(f * 0.54 / pdisp, 1e-3, 80.0)
    else:
        p = np.clip(pred_depth[mask], 1e-3, 80.0)
        pdisp = f * 0.54 / p
    thr = np.maximum(g / p, p / g)
    err = np.abs(gd - pdisp)
    return {
        "abs_rel": np.mean(np.abs(g - p) / g),
        "sq_rel": np.mean((g - p) ** 2 / g),
        "rmse": np.sqrt(np.mean((g - p) ** 2)),
        "rmse_log": np.sqrt(np.mean((np.log(g) - np.log(p)) ** 2)),
        "a1": np.mean(thr < 1.25),
        "a2": np.mean(thr < 1.25**2),
        "a3": np.mean(thr < 1.25**3),
        "d1_all": 100.0 * np.mean((err >= 3) & (err >= 0.05 * gd)),
        "n": int(mask.sum()),
    }


def _torch_resize(a: np.ndarray, size) -> np.ndarray:
    t = torch.from_numpy(np.asarray(a, np.float64))[None, None]
    return F.interpolate(t, size=size, mode="bilinear", align_corners=False)[0, 0].numpy()


def _disparity_prediction(gt_disp: np.ndarray, seed: int = 0) -> np.ndarray:
    """A 256×512 disparity (fraction of the width) near the GT: GT where known (30 px elsewhere),
    nearest-sampled, times log-normal noise of 20 %."""
    rng = np.random.default_rng(seed)
    h, w = gt_disp.shape
    filled = np.where(gt_disp > 0, gt_disp, 30.0)
    r = (np.arange(256) * h // 256)[:, None]
    c = (np.arange(512) * w // 512)[None, :]
    return filled[r, c] / w * np.exp(rng.normal(0, 0.2, (256, 512)))


def test_monodepth_protocol_reproduces_hand_computed_numbers(stereo_root, tmp_path):
    from mde.eval.predictions import open_predictions
    from mde.eval.stereo2015 import evaluate_stereo2015

    gt_disp = _read_png(stereo_root / "disp_noc_0" / f"{KEY}.png").astype(np.float64) / 256.0
    h, w = gt_disp.shape
    assert w == 1242
    pred = _disparity_prediction(gt_disp)
    np.savez(tmp_path / "disp.npz", **{KEY: pred})
    want = _monodepth_reference(gt_disp, pred_disp_px=_torch_resize(pred, (h, w)) * w)
    res = evaluate_stereo2015(open_predictions(tmp_path / "disp.npz"), stereo_root.parent,
                              protocol="monodepth", prediction_kind="disparity")
    pr = res.protocols["monodepth"]
    assert res.gt_variant == pr.gt_variant == "kitti2015_disp_noc_0"
    assert pr.n_images == 1 and pr.n_pixels == want["n"]
    # the 2-px patch is scored although its GT depth (≈ 195 m) is beyond the cap
    assert int((FOCAL_1242 * 0.54 / gt_disp[gt_disp > 0] >= 80).sum()) == 400
    assert pr.n_pixels == int((gt_disp > 0).sum())
    for k, v in want.items():
        if k != "n":
            assert math.isclose(pr.metrics[k], float(v), rel_tol=1e-9, abs_tol=1e-12), (k, pr.metrics[k], v)
    assert 5 < pr.metrics["d1_all"] < 95  # a non-trivial mix of inliers and outliers
    # the in-memory scorer (for a training loop's validation) gives the same figures
    from mde.eval.stereo2015 import score_monodepth_frames

    assert score_monodepth_frames([(KEY, pred, gt_disp)]).metrics == pr.metrics
    for k in ("abs_rel", "rmse", "a1", "d1_all"):
        report(f"monodepth_protocol_{k}", pr.metrics[k])
    # a depth prediction: resized as depth, clamped, disparity for D1 = f·B/depth
    depth = FOCAL_1242 * 0.54 / (pred * w)
    np.savez(tmp_path / "depth.npz", **{KEY: depth})
    want_d = _monodepth_reference(gt_disp, pred_depth=_torch_resize(depth, (h, w)))
    res_d = evaluate_stereo2015(open_predictions(tmp_path / "depth.npz"), stereo_root,
                                protocol="monodepth")
    for k, v in want_d.items():
        if k != "n":
            assert math.isclose(res_d.protocols["monodepth"].metrics[k], float(v), rel_tol=1e-9, abs_tol=1e-12), k
    # the GT disparity itself: D1 is 0, and only the GT beyond the cap (the 2-px patch, clamped
    # prediction 80 m vs GT 195 m) keeps the depth errors above 0
    np.savez(tmp_path / "gt.npz", **{KEY: gt_disp / w})
    perfect = evaluate_stereo2015(open_predictions(tmp_path / "gt.npz"), stereo_root, protocol="monodepth",
                                  prediction_kind="disparity").protocols["monodepth"].metrics
    n = int((gt_disp > 0).sum())
    g_patch = FOCAL_1242 * 0.54 / 2.0
    assert perfect["d1_all"] == 0.0
    assert math.isclose(perfect["abs_rel"], 400 * (g_patch - 80) / g_patch / n, rel_tol=1e-9)
    assert math.isclose(perfect["a1"], (n - 400) / n, rel_tol=1e-12)


def test_stereo_protocols_read_their_gt_and_say_so(stereo_root, tmp_path):
    from mde.eval.predictions import open_predictions
    from mde.eval.stereo2015 import evaluate_stereo2015, focal_for_width
    from mde.eval.tables import build_tables, format_markdown

    assert [focal_for_width(w) for w in (1242, 1241, 1224, 1238)] == [721.5377, 718.856, 707.0493, 718.3351]
    with pytest.raises(InputError, match="1226"):
        focal_for_width(1226)
    gt = {g: _read_png(stereo_root / f"disp_{g}_0" / f"{KEY}.png").astype(np.float64) / 256 for g in ("noc", "occ")}
    pred = _disparity_prediction(gt["occ"], seed=1)
    np.savez(tmp_path / "p.npz", **{KEY: pred})
    store = open_predictions(tmp_path / "p.npz")
    out = {}
    for proto in ("noc", "occ"):
        r = evaluate_stereo2015(store, stereo_root, protocol=proto, focal=FOCAL_1242, baseline=0.54,
                                prediction_kind="disparity")
        assert r.gt_variant == f"kitti2015_disp_{proto}_0"
        pr = r.protocols["none"]
        d = gt[proto]
        gdepth = np.where(d > 0, FOCAL_1242 * 0.54 / np.where(d > 0, d, 1), 0)
        assert pr.n_pixels == int(((gdepth > 1e-3) & (gdepth < 80)).sum())  # mde's capped validity
        out[proto] = pr
        md = format_markdown(build_tables([r]))
        assert f"kitti2015_disp_{proto}_0" in md and f"stereo protocol `{proto}`" in md
    assert out["noc"].n_pixels < out["occ"].n_pixels
    mono = evaluate_stereo2015(store, stereo_root, protocol="monodepth", prediction_kind="disparity")
    md = format_markdown(build_tables([mono]))
    for text in ("protocol `monodepth`", "kitti2015_disp_noc_0", "no GT depth cap", "721.538",
                 "B = 0.54 m", "D1-all %", "≥ 3 px"):
        assert text in md, text
    # misuse is refused with a pointer
    with pytest.raises(InputError, match="noc/occ"):
        evaluate_stereo2015(store, stereo_root, protocol="monodepth", focal=700.0, baseline=0.5)
    with pytest.raises(InputError, match="full frame"):
        evaluate_stereo2015(store, stereo_root, protocol="monodepth", protocols=["garg"])
    with pytest.raises(InputError, match="--focal"):
        evaluate_stereo2015(store, stereo_root, protocol="noc")
    only_occ = sample(STEREO_SAMPLE)
    with pytest.raises(InputError, match="disp_noc_0.*disp_occ_0"):
        evaluate_stereo2015(store, only_occ, protocol="monodepth")


def test_table_4_5_layout_and_cli(stereo_root, tmp_path):
    from mde.eval.cli import add_evaluate_arguments, run_evaluate
    from mde.eval.predictions import open_predictions
    from mde.eval.stereo2015 import evaluate_stereo2015
    from mde.eval.table45 import QUOTED_MONODEPTH, format_table_4_5, table_4_5

    gt = _read_png(stereo_root / "disp_noc_0" / f"{KEY}.png").astype(np.float64) / 256
    np.savez(tmp_path / "p.npz", **{KEY: _disparity_prediction(gt, seed=2)})
    r = evaluate_stereo2015(open_predictions(tmp_path / "p.npz"), stereo_root, protocol="monodepth",
                            prediction_kind="disparity", name="Mod. Monodepth Eff.&ASPP (B7)")
    t = table_4_5([r])
    assert [row.model for row in t.rows] == ["Monodepth (VGG)", "Mod. Monodepth Eff.&ASPP (B7)"]
    assert t.rows[0].quoted and not t.rows[1].quoted
    assert QUOTED_MONODEPTH.metrics["abs_rel"] == 0.124 and QUOTED_MONODEPTH.metrics["a3"] == 0.975
    md = format_table_4_5([r], include_thesis=True).splitlines()
    assert md[2] == "| model | train data | AbsRel | SqRel | RMSE | RMSElog | δ1 | δ2 | δ3 | D1-all % |"
    assert md[4].startswith("| Monodepth (VGG) (quoted) | stereo, KITTI (Godard et al. 2017) | 0.124 | 1.388 | "
                            "6.125 | 0.217 | 0.841 | 0.936 | 0.975 | – |")
    assert "quoted" in md[0] and len(md) == 4 + 4
    assert format_table_4_5([]).count("(quoted)") == 1
    # the CLI: monodepth by default, --table45 layout, --disparity-predictions
    parser = add_evaluate_arguments(argparse.ArgumentParser())
    out = tmp_path / "r.json"
    args = parser.parse_args(["--predictions", str(tmp_path / "p.npz"), "--name", "Mod. Monodepth Eff.&ASPP (B7)",
                              "--stereo2015", str(stereo_root), "--disparity-predictions", "--table45",
                              "--json", str(out), "--csv", str(tmp_path / "r.csv"), "--quiet"])
    assert run_evaluate(args) == 0
    doc = json.loads(out.read_text())
    (table,) = doc["tables"]
    assert [row["quoted"] for row in table["rows"]] == [True, False]
    assert table["rows"][1]["metrics"] == r.protocols["monodepth"].metrics
    assert doc["results"][0]["protocols"]["monodepth"]["extra_metrics"] == ["d1_all"]
    csv_lines = (tmp_path / "r.csv").read_text().splitlines()
    assert csv_lines[0].endswith(",d1_all,quoted") and csv_lines[1].endswith(",,1")
    # several protocols: one table each; occ needs the calibration
    args = parser.parse_args(["--predictions", str(tmp_path / "p.npz"), "--stereo2015", str(stereo_root),
                              "--disparity-predictions", "--stereo-protocol", "all", "--focal", "721.5377",
                              "--baseline", "0.54", "--json", str(out), "--quiet"])
    assert run_evaluate(args) == 0
    doc = json.loads(out.read_text())
    assert [(t["protocol"], t["gt_variant"]) for t in doc["tables"]] == [
        ("monodepth", "kitti2015_disp_noc_0"), ("none", "kitti2015_disp_noc_0"), ("none", "kitti2015_disp_occ_0")]
    with pytest.raises(SystemExit):
        parser.parse_args(["--stereo2015", str(stereo_root), "--stereo-protocol", "garg"])
    bad = parser.parse_args(["--predictions", str(tmp_path / "p.npz"), "--stereo2015", str(stereo_root),
                             "--focal", "700", "--baseline", "0.5"])
    with pytest.raises(InputError, match="noc/occ"):
        run_evaluate(bad)


def test_checkpoint_of_a_stereo_model_is_scored_as_disparity(stereo_root):
    from mde.predictor import load_predictor
    from mde.eval.stereo2015 import evaluate_stereo2015
    from mde.model import create

    model = create("monodepth-effnet-b0")
    ckpt = {"model_config": model.config.to_dict(), "model": model.state_dict(), "input_size": [64, 128],
            "name": "Mod. Monodepth Eff. (B0)"}
    predictor = load_predictor(ckpt)
    assert predictor.kind == "disparity"
    rgb = _read_png(stereo_root / "image_2" / f"{KEY}.png")
    disp = predictor.predict(rgb)
    assert disp.shape == (64, 128) and 0 < disp.min() and disp.max() < 0.3
    r = evaluate_stereo2015(predictor, stereo_root, protocol="monodepth")
    pr = r.protocols["monodepth"]
    assert r.model == "Mod. Monodepth Eff. (B0)" and pr.n_images == 1
    want = _monodepth_reference(
        _read_png(stereo_root / "disp_noc_0" / f"{KEY}.png").astype(np.float64) / 256,
        pred_disp_px=_torch_resize(disp, (375, 1242)) * 1242)
    assert math.isclose(pr.metrics["abs_rel"], want["abs_rel"], rel_tol=1e-6)
    assert math.isclose(pr.metrics["d1_all"], want["d1_all"], rel_tol=1e-6, abs_tol=1e-9)
    # on a prepared split it is scored as depth f·B/disparity (tests/test_stereo_train.py)
