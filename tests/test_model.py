"""Tests for mde.model: architecture, loss, noise, registry (CPU, small inputs, no downloads)."""

from __future__ import annotations

import json
import math
import warnings

import numpy as np
import pytest
import timm
import torch

import mde.model as M
from mde.errors import InputError
from mde.model import ModelConfig, WaspRateWarning, create, silog_loss

B0 = "effnet-b0-wasp"
SMALL = (64, 128)  # s32 map 2×4: even compact rates exceed it, so silence that warning here
small_input_warning = pytest.mark.filterwarnings("ignore::mde.model.WaspRateWarning")

# SPEC §1.1 table: s2, s4, s8, s16, s32, head.
SPEC_CHANNELS = {
    "b0": (16, 24, 40, 112, 320, 1280),
    "b1": (16, 24, 40, 112, 320, 1280),
    "b2": (16, 24, 48, 120, 352, 1408),
    "b3": (24, 32, 48, 136, 384, 1536),
    "b4": (24, 32, 56, 160, 448, 1792),
    "b5": (24, 40, 64, 176, 512, 2048),
    "b6": (32, 40, 72, 200, 576, 2304),
    "b7": (32, 48, 80, 224, 640, 2560),
}
SPEC_ENCODER_PARAMS_M = {"b5": 27.29, "b6": 39.40, "b7": 62.14}


def _images(n: int, hw: tuple[int, int], seed: int = 0) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    return torch.rand(n, 3, *hw, generator=g)


@pytest.fixture(scope="module")
def meta_models() -> dict[str, M.DepthModel]:
    # The meta device gives real module structure and parameter shapes without allocating or
    # initialising weights, so even B7 is built in a fraction of a second.
    with torch.device("meta"):
        return {name: create(name) for name in M.list_models()}


# --------------------------------------------------------------------------- architecture


@small_input_warning
def test_output_shape_and_range_small() -> None:
    torch.manual_seed(0)
    model = create(B0).eval()
    with torch.no_grad():
        out = model(_images(2, SMALL))
    assert out.shape == (2, 1, *SMALL)
    assert out.dtype == torch.float32
    assert torch.isfinite(out).all()
    assert out.min() > 0 and out.max() < 80
    assert out.std() > 0  # not a constant map


def test_output_full_resolution_and_no_rate_warning_with_default() -> None:
    torch.manual_seed(0)
    model = create(B0, max_depth=50.0).eval()
    with warnings.catch_warnings():
        warnings.simplefilter("error", WaspRateWarning)  # default rates fit the 8×16 map
        with torch.no_grad():
            out = model(_images(1, (256, 512)))
    assert out.shape == (1, 1, 256, 512)
    assert out.min() > 0 and out.max() < 50


def test_paper_rates_warn_once_at_256x512() -> None:
    model = create(B0, wasp_rates="paper").eval()
    assert model.decoder.wasp.rates == (6, 12, 18, 24)
    x = _images(1, (256, 512))
    with pytest.warns(WaspRateWarning, match=r"8x16.*\[18, 24\] collapse to a 1x1"):
        with torch.no_grad():
            model(x)
    with warnings.catch_warnings():
        warnings.simplefilter("error", WaspRateWarning)
        with torch.no_grad():
            model(x)  # warned once already


@pytest.mark.parametrize("hw", [(250, 512), (256, 500), (16, 32)])
def test_input_not_multiple_of_32_raises(hw: tuple[int, int]) -> None:
    with torch.device("meta"):
        model = create(B0)
    with pytest.raises(InputError, match="multiples of 32"):
        model(torch.empty(1, 3, *hw, device="meta"))


def test_wrong_channel_count_raises() -> None:
    with torch.device("meta"):
        model = create(B0)
    with pytest.raises(InputError, match=r"N×3×H×W"):
        model(torch.empty(1, 1, 64, 64, device="meta"))


@small_input_warning
def test_every_parameter_gets_a_finite_nonzero_gradient() -> None:
    torch.manual_seed(0)
    model = create(B0, noise=True).train()
    gt = 1.0 + 79.0 * torch.rand(2, *SMALL)  # N×H×W target is accepted
    silog_loss(model(_images(2, SMALL)), gt).backward()
    for name, p in model.named_parameters():
        assert p.grad is not None, name
        assert torch.isfinite(p.grad).all(), name
        assert p.grad.abs().sum() > 0, f"{name} is disconnected from the loss"


def test_feature_channels_match_spec_table(meta_models: dict[str, M.DepthModel]) -> None:
    for key, channels in SPEC_CHANNELS.items():
        model = meta_models[f"effnet-{key}-wasp"]
        assert model.feature_channels == channels, key
        assert model.encoder.reductions == (2, 4, 8, 16, 32)
    b7 = meta_models["effnet-b7-wasp"]
    assert b7.encoder.head_channels == 2560
    assert b7.decoder.wasp.cascade[0][0].in_channels == 2560


def test_encoder_parameter_counts_match_timm(meta_models: dict[str, M.DepthModel]) -> None:
    for key, spec_m in SPEC_ENCODER_PARAMS_M.items():
        with torch.device("meta"):
            reference = timm.create_model(
                f"efficientnet_{key}", pretrained=False, features_only=True,
                out_indices=(0, 1, 2, 3, 4),
            )
        expected = M.count_parameters(reference)
        enc = meta_models[f"effnet-{key}-wasp"].encoder
        assert M.count_parameters(enc.body) == expected, key
        assert round(expected / 1e6, 2) == spec_m, key
        # The head adds exactly one bias-free 1×1 conv and its BN affine parameters.
        head = SPEC_CHANNELS[key][-1]
        assert M.count_parameters(enc) - expected == SPEC_CHANNELS[key][4] * head + 2 * head


def test_decoder_convs_are_xavier_initialised_with_zero_bias() -> None:
    torch.manual_seed(0)
    model = create(B0)
    conv = model.decoder.iconv32[0]
    fan_in = conv.in_channels * 9
    fan_out = conv.out_channels * 9
    bound = math.sqrt(6.0 / (fan_in + fan_out))
    assert conv.weight.abs().max() <= bound
    assert conv.weight.abs().max() > 0.9 * bound
    assert torch.count_nonzero(model.decoder.out[2].bias) == 0


# --------------------------------------------------------------------------- noise


def _built(noise: bool, seed: int = 0) -> M.DepthModel:
    torch.manual_seed(seed)
    return create(B0, noise=noise)


@small_input_warning
def test_noise_active_in_train_only() -> None:
    x = _images(2, SMALL)
    # Two instances built independently from the same seed, compared before either has run in
    # train mode (a train-mode forward moves the BN running stats that eval mode reads).
    noisy, twin = _built(True), _built(True)
    assert noisy.config.effective_dropout == 0.2
    assert noisy.config.effective_drop_path_rate == M.DEFAULT_DROP_PATH_RATE
    with torch.no_grad():
        noisy.eval()
        twin.eval()
        torch.manual_seed(1)
        ref = noisy(x)
        torch.manual_seed(2)  # eval mode draws nothing: the RNG state does not matter
        assert torch.equal(twin(x), ref)
        noisy.train()
        twin.train()
        a, b = noisy(x), noisy(x)
        assert not torch.allclose(a, b)  # fresh noise in every train-mode call
        # ... drawn from torch's RNG: the same seed gives the twin the same noise.
        torch.manual_seed(3)
        c = noisy(x)
        torch.manual_seed(3)
        assert torch.equal(twin(x), c)

    # Control: without noise, train mode is deterministic: two independently built models (same
    # seed) agree under different RNG states, so the differences above are noise; a model of
    # another seed differs, so the agreement is not vacuous.
    p1, p2, other = _built(False).train(), _built(False).train(), _built(False, seed=1).train()
    with torch.no_grad():
        torch.manual_seed(1)
        y1 = p1(x)
        torch.manual_seed(2)
        assert torch.equal(p2(x), y1)
        assert not torch.allclose(other(x), y1)


def test_noise_rates_per_size_and_overrides() -> None:
    assert [ModelConfig(name=n, noise=True).effective_dropout for n in M.list_models()] == [
        0.2, 0.2, 0.3, 0.3, 0.4, 0.4, 0.5, 0.5,
    ]
    assert ModelConfig(name="effnet-b7-wasp").effective_dropout == 0.0
    cfg = ModelConfig(name=B0, noise=True, dropout=0.35, drop_path_rate=0.1)
    assert (cfg.effective_dropout, cfg.effective_drop_path_rate) == (0.35, 0.1)
    with pytest.raises(ValueError, match="noise=False"):
        ModelConfig(name=B0, dropout=0.3)
    with torch.device("meta"):
        model = create(B0, noise=True, dropout=0.35)
    assert model.decoder.wasp.fuse[-1].p == 0.35
    drop_probs = [m.drop_prob for m in model.encoder.body.modules()
                  if type(m).__name__ == "DropPath"]
    assert drop_probs and max(drop_probs) <= 0.2 and max(drop_probs) > 0.15


# --------------------------------------------------------------------------- loss


def _silog_reference(pred, gt, mask, *, form, lam, alpha, min_depth):
    pred = pred.astype(np.float64)
    gt = gt.astype(np.float64)
    valid = (gt > min_depth) & mask
    d = np.log(gt[valid]) - np.log(np.maximum(pred[valid], 1e-3))
    value = np.mean(d**2) - lam * np.mean(d) ** 2
    return alpha * np.sqrt(value) if form == "bts" else value


@pytest.mark.parametrize("form", ["bts", "thesis"])
@pytest.mark.parametrize(
    "lam, alpha, min_depth", [(0.85, 10.0, 0.0), (0.85, 10.0, 1.0), (0.5, 3.0, 2.5)]
)
def test_silog_matches_numpy_reference(form, lam, alpha, min_depth) -> None:
    rng = np.random.default_rng(7)
    shape = (3, 1, 12, 20)
    pred = rng.uniform(0.5, 80.0, shape).astype(np.float32)
    gt = rng.uniform(0.0, 80.0, shape).astype(np.float32)
    gt[rng.random(shape) < 0.4] = 0.0  # sparse LiDAR-like holes
    gt[0, 0, 0, :5] = 0.7  # positive but below min_depth=1.0 for some cases
    mask = rng.random(shape) < 0.8
    # Unequal valid counts per sample: a per-sample mean would give a different value.
    mask[2] &= rng.random(shape[1:]) < 0.3
    got = silog_loss(
        torch.from_numpy(pred), torch.from_numpy(gt), form=form, lam=lam, alpha=alpha,
        min_depth=min_depth, mask=torch.from_numpy(mask),
    )
    want = _silog_reference(pred, gt, mask, form=form, lam=lam, alpha=alpha, min_depth=min_depth)
    assert got.dtype == torch.float32
    assert got.item() == pytest.approx(want, rel=1e-5)


@pytest.mark.parametrize("form", ["bts", "thesis"])
def test_silog_empty_mask_is_zero_with_graph(form) -> None:
    pred = torch.full((2, 1, 4, 4), 10.0, requires_grad=True)
    cases = [
        dict(gt=torch.zeros(2, 1, 4, 4)),
        dict(gt=torch.full((2, 1, 4, 4), 0.5), min_depth=1.0),
        dict(gt=torch.full((2, 1, 4, 4), 5.0), mask=torch.zeros(2, 1, 4, 4, dtype=torch.bool)),
    ]
    for kwargs in cases:
        pred.grad = None
        loss = silog_loss(pred, form=form, **kwargs)
        assert loss.item() == 0.0
        assert loss.requires_grad
        loss.backward()
        assert torch.equal(pred.grad, torch.zeros_like(pred))


@pytest.mark.parametrize("form", ["bts", "thesis"])
@pytest.mark.parametrize("value", [0.0, 1e-9, 1e6, "exact"])
def test_silog_extreme_predictions_stay_finite(form, value) -> None:
    gt = torch.linspace(0.0, 80.0, 64).reshape(1, 1, 8, 8)
    pred = (gt.clone() if value == "exact" else torch.full_like(gt, value)).requires_grad_()
    loss = silog_loss(pred, gt, form=form)
    loss.backward()
    assert torch.isfinite(loss)
    assert torch.isfinite(pred.grad).all()
    if value == "exact":
        assert loss.item() == pytest.approx(0.0, abs=1e-2)


def test_silog_is_fp32_under_bf16_autocast() -> None:
    pred = torch.linspace(1.0, 80.0, 64).reshape(1, 1, 8, 8).to(torch.bfloat16)
    gt = torch.linspace(2.0, 70.0, 64).reshape(1, 1, 8, 8)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        loss = silog_loss(pred, gt)
    assert loss.dtype == torch.float32
    assert loss.item() == pytest.approx(silog_loss(pred.float(), gt).item(), rel=1e-6)


def test_silog_rejects_bad_arguments() -> None:
    pred = torch.ones(1, 1, 4, 4)
    with pytest.raises(ValueError, match="form"):
        silog_loss(pred, pred, form="eigen")
    with pytest.raises(ValueError, match="shape"):
        silog_loss(pred, torch.ones(1, 1, 4, 5))


# --------------------------------------------------------------------------- training


@small_input_warning
def test_overfits_one_image() -> None:
    torch.manual_seed(0)
    model = create(B0).train()
    x = _images(1, SMALL, seed=1)
    rows = torch.linspace(0.0, 1.0, SMALL[0]).view(1, 1, -1, 1)
    cols = torch.linspace(0.0, 1.0, SMALL[1]).view(1, 1, 1, -1)
    gt = 5.0 + 40.0 * rows + 10.0 * cols  # smooth ramp, 5–55 m
    opt = torch.optim.Adam(model.parameters(), lr=1e-3)
    first = None
    for _step in range(120):
        loss = silog_loss(model(x), gt)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        first = loss.item() if first is None else first
        if loss.item() < first / 10:
            break
    assert loss.item() < first / 10, (first, loss.item())


@small_input_warning
def test_compile_channels_last_and_bf16() -> None:
    torch.manual_seed(0)
    model = create(B0).eval()
    x = _images(1, SMALL)
    with torch.no_grad():
        ref = model(x)
        # fullgraph: the forward (incl. the rate check and the fp32 output block) traces without
        # graph breaks. The eager backend keeps this quick on CPU; inductor is exercised by
        # tools/bench_model.py --compile.
        compiled = torch.compile(model, backend="eager", fullgraph=True)
        torch.testing.assert_close(compiled(x), ref)
        model = model.to(memory_format=torch.channels_last)
        xcl = x.to(memory_format=torch.channels_last)
        torch.testing.assert_close(model(xcl), ref, rtol=1e-4, atol=1e-3)
        with torch.autocast("cpu", dtype=torch.bfloat16):
            low = model(xcl)
    assert low.dtype == torch.float32  # the sigmoid head runs outside autocast
    assert low.shape == ref.shape and low.min() > 0 and low.max() < 80
    assert (low - ref).abs().mean() < 2.0  # bf16 trunk, same function


# --------------------------------------------------------------------------- registry & config


def test_registry_names_and_unknowns() -> None:
    assert M.list_models() == [f"effnet-b{i}-wasp" for i in range(8)]
    with pytest.raises(ValueError, match="unknown model"):
        create("effnet-b9-wasp")
    with pytest.raises(TypeError, match="unknown model options"):
        create(B0, droput=0.1)
    with pytest.raises(ValueError, match="preset"):
        create(B0, wasp_rates="huge")
    with pytest.raises(ValueError, match="positive ints"):
        create(B0, wasp_rates=(1, 0, 2))


def test_config_round_trip_through_json() -> None:
    torch.manual_seed(0)
    model = create(B0, noise=True, max_depth=60.0, drop_path_rate=0.1, activation="relu")
    saved = json.loads(json.dumps(model.config.to_dict()))
    assert saved["wasp_rates"] == [1, 2, 4, 6]  # "auto" is pinned to what it meant at save time
    rebuilt = M.create_from_config(saved)
    assert rebuilt.config.rates == model.config.rates
    assert rebuilt.config.to_dict() == saved
    rebuilt.load_state_dict(model.state_dict())  # same architecture, strict
    model.eval()
    rebuilt.eval()
    x = _images(1, (32, 64))
    with torch.no_grad(), warnings.catch_warnings():
        warnings.simplefilter("ignore", WaspRateWarning)
        torch.testing.assert_close(rebuilt(x), model(x))
    with pytest.raises(ValueError, match="unknown ModelConfig keys"):
        M.create_from_config({**saved, "width": 3})


def test_models_table_lists_every_variant() -> None:
    table = M.models_table()
    for name in M.list_models():
        assert name in table
    b7_row = next(line for line in table.splitlines() if line.startswith("effnet-b7-wasp"))
    assert "62.14M" in b7_row and "2560" in b7_row


def test_encoder_checkpoint_loads_timm_full_model_state(tmp_path) -> None:
    torch.manual_seed(1)
    timm_full = timm.create_model("efficientnet_b0", pretrained=False)
    path = tmp_path / "b0.pth"
    torch.save({"state_dict": timm_full.state_dict()}, path)
    model = create(B0, checkpoint=path)
    torch.testing.assert_close(model.encoder.body.conv_stem.weight, timm_full.conv_stem.weight)
    torch.testing.assert_close(model.encoder.conv_head.weight, timm_full.conv_head.weight)
    torch.testing.assert_close(model.encoder.bn2.running_var, timm_full.bn2.running_var)

    # An mde encoder state dict loads too (e.g. exported from a trained model).
    own = tmp_path / "enc.pth"
    torch.save(model.encoder.state_dict(), own)
    create(B0, checkpoint=own)


def test_encoder_checkpoint_mismatch_is_a_clear_error(tmp_path) -> None:
    path = tmp_path / "b2.pth"
    torch.save(timm.create_model("efficientnet_b2", pretrained=False).state_dict(), path)
    with pytest.raises(InputError, match=r"does not match.*shape mismatch.*different EfficientNet"):
        create(B0, checkpoint=path)
    with pytest.raises(FileNotFoundError):
        create(B0, checkpoint=tmp_path / "absent.pth")
