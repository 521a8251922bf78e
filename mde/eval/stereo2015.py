"""KITTI stereo 2015 scoring (thesis Table 4.5): three protocols.

``disp_{noc,occ}_0/<id>_10.png`` is uint16 disparity·256 with 0 = invalid (``noc``: non-occluded
pixels only; ``occ``: all pixels with GT, occluded ones included).

``monodepth`` (Table 4.5's protocol: Monodepth's "KITTI split" evaluation, written from its
description, not its code)
    GT from ``disp_noc_0``; focal length by image width (:data:`WIDTH_TO_FOCAL`: 1242 → 721.5377,
    1241 → 718.856, 1224 → 707.0493, 1238 → 718.3351), baseline 0.54 m. Scored pixels: every pixel
    with GT disparity > 0, full frame, **no cap on the GT depth**; predictions clamped to
    [min_depth, max_depth] (1e-3, 80). A disparity model's prediction (a fraction of the width) is
    resized bilinearly to the GT grid, times the width → pixels, and depth = f·B / disparity; a
    depth model's prediction is resized as depth and its disparity for D1 is f·B / depth (after
    the clamp). Besides the seven depth metrics: **D1-all** (percent), the share of GT pixels with
    |d* − d| ≥ 3 px and |d* − d| ≥ 5 % of d* (Monodepth's code uses ≥; KITTI's devkit uses >,
    which differs only on exact ties). Mean over images, as everywhere.
``noc`` / ``occ``
    mde's generic scoring of the Eigen protocols (valid min < d* < cap, clamp, optional crop,
    default ``none``) on depth = f·B/disparity of ``disp_noc_0`` / ``disp_occ_0``. KITTI 2015
    ships no calibration with the images, so focal and baseline must be given, either directly
    or through a calibration file in the ``calib_cam_to_cam`` format (``P_rect_02``/``P_rect_03``;
    a folder of ``<id>.txt`` files as in ``data_scene_flow_calib/training/calib_cam_to_cam/``
    also works); there is deliberately no default here. ``occ`` is the default of
    :func:`evaluate_stereo2015` (its behaviour before the protocols existed); the CLI and the
    Table 4.5 helper default to ``monodepth``.

Keys are the file stems (``000046_10``), which is also how ``--predictions`` files must name these
frames.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from mde.errors import InputError
from mde.eval.evaluate import EvalResult, describe_source
from mde.scoring.metrics import MAX_DEPTH, MIN_DEPTH, MetricAccumulator, clamp_prediction, pixel_sums
from mde.scoring.resize import resize_bilinear
from mde.scoring.score import ProtocolResult, Scorer, expand_protocols, prediction_hw
from mde.scoring.stereo_depth import read_stereo_calibration

__all__ = [
    "GT_VARIANT",
    "GT_VARIANTS",
    "STEREO_PROTOCOLS",
    "STEREO_PROTOCOL_DESCRIPTIONS",
    "DEFAULT_STEREO_PROTOCOL",
    "WIDTH_TO_FOCAL",
    "MONODEPTH_BASELINE",
    "PREDICTION_KINDS",
    "focal_for_width",
    "d1_bad_pixels",
    "score_monodepth_frames",
    "expand_stereo_protocols",
    "StereoFrame",
    "read_disparity_png",
    "disparity_to_depth",
    "read_stereo_calibration",
    "find_stereo2015_frames",
    "evaluate_stereo2015",
]

GT_VARIANT = "kitti2015_disp_occ_0"  # the GT of the `occ` protocol
GT_VARIANTS = {"noc": "kitti2015_disp_noc_0", "occ": "kitti2015_disp_occ_0"}
GT_FOLDERS = {"noc": "disp_noc_0", "occ": "disp_occ_0"}
STEREO_PROTOCOLS = ("monodepth", "noc", "occ")
DEFAULT_STEREO_PROTOCOL = "monodepth"  # of Table 4.5 and `mde evaluate --stereo2015`
STEREO_PROTOCOL_DESCRIPTIONS = {
    "monodepth": "Monodepth's KITTI-split scoring: GT disp_noc_0, f by image width, B = 0.54 m, "
                 "every pixel with GT disparity > 0 (no GT depth cap), full frame, plus D1-all",
    "noc": "GT disp_noc_0 (non-occluded), f and B as given, mde's scoring (valid min < d* < cap, crop)",
    "occ": "GT disp_occ_0 (occluded pixels included), f and B as given, mde's scoring",
}
# Monodepth's focal length per KITTI frame width (the rectified fx of the raw dates' cameras).
WIDTH_TO_FOCAL = {1242: 721.5377, 1241: 718.856, 1224: 707.0493, 1238: 718.3351}
MONODEPTH_BASELINE = 0.54
D1_ABS_PX = 3.0
D1_REL = 0.05
PREDICTION_KINDS = ("depth", "disparity")


@dataclass(frozen=True)
class StereoFrame:
    key: str  # "000046_10"
    image: Path  # image_2/<key>.png
    disparity: Path  # disp_occ_0/<key>.png or disp_noc_0/<key>.png


def expand_stereo_protocols(names: Iterable[str] | str | None) -> tuple[str, ...]:
    """Validate stereo protocol names (``all`` = every one); None → ``monodepth``."""
    if names is None:
        return (DEFAULT_STEREO_PROTOCOL,)
    if isinstance(names, str):
        names = [names]
    out: list[str] = []
    for n in names:
        for p in STEREO_PROTOCOLS if n == "all" else (n,):
            if p not in STEREO_PROTOCOLS:
                raise InputError(f"unknown stereo protocol {p!r}; choose from {STEREO_PROTOCOLS} or 'all'")
            if p not in out:
                out.append(p)
    return tuple(out)


def focal_for_width(width: int) -> float:
    """Monodepth's focal length (pixels) for a KITTI frame ``width``."""
    try:
        return WIDTH_TO_FOCAL[int(width)]
    except KeyError:
        raise InputError(
            f"no Monodepth focal length for {width}-pixel-wide frames (known widths: "
            f"{sorted(WIDTH_TO_FOCAL)}); score with --stereo-protocol noc/occ and --focal/--baseline"
        ) from None


def d1_bad_pixels(gt_disp: np.ndarray, pred_disp: np.ndarray) -> np.ndarray:
    """KITTI's D1 outliers (as Monodepth scores them): |Δ| ≥ 3 px and |Δ| ≥ 5 % of the GT, on
    1-D arrays of GT pixels (GT > 0)."""
    err = np.abs(np.asarray(gt_disp, np.float64) - np.asarray(pred_disp, np.float64))
    return (err >= D1_ABS_PX) & (err >= D1_REL * np.asarray(gt_disp, np.float64))


def read_disparity_png(path: str | Path) -> np.ndarray:
    """Float32 disparity in pixels (uint16 / 256); 0 = invalid."""
    from mde import _native

    path = Path(path)
    try:
        a = _native.read_depth_png(path)  # KITTI's 16-bit grey PNG, whatever the quantity
    except (OSError, _native.MdeError) as exc:
        raise InputError(f"{path}: cannot read disparity PNG; expected a 16-bit single-channel "
                             f"disparity PNG ({exc})") from exc
    return a.astype(np.float32) / np.float32(256.0)


def disparity_to_depth(disparity: np.ndarray, focal: float, baseline: float) -> np.ndarray:
    """``focal·baseline / disparity`` (float64) where disparity > 0, else 0 (invalid)."""
    if not (focal > 0 and baseline > 0):
        raise InputError(f"focal and baseline must be positive, got {focal}, {baseline}")
    d = np.asarray(disparity, dtype=np.float64)
    out = np.zeros_like(d)
    ok = d > 0
    out[ok] = focal * baseline / d[ok]
    return out


def find_stereo2015_frames(stereo_dir: str | Path, gt: str = "occ") -> list[StereoFrame]:
    """Frames with both ``image_2/<id>_10.png`` and ``disp_<gt>_0/<id>_10.png``, sorted.

    ``stereo_dir`` is the ``training`` folder or its parent; ``gt`` is ``occ`` or ``noc``."""
    if gt not in GT_FOLDERS:
        raise ValueError(f"gt must be one of {sorted(GT_FOLDERS)}, got {gt!r}")
    folder = GT_FOLDERS[gt]
    root = Path(stereo_dir)
    if not (root / folder).is_dir() and (root / "training").is_dir():
        root = root / "training"
    disp_dir = root / folder
    if not disp_dir.is_dir():
        other = root / GT_FOLDERS["occ" if gt == "noc" else "noc"]
        hint = f"; {other.name}/ is there, choose its protocol" if other.is_dir() else ""
        raise InputError(f"{disp_dir}: not found (expected a KITTI 2015 training folder{hint})")
    frames = []
    for d in sorted(disp_dir.glob("*_10.png")):
        img = root / "image_2" / d.name
        if not img.is_file():
            raise InputError(f"{img}: missing left image for {d}")
        frames.append(StereoFrame(d.stem, img, d))
    if not frames:
        raise InputError(f"{disp_dir}: holds no *_10.png disparity maps")
    return frames


def _frame_calib(
    frame: StereoFrame, focal: float | None, baseline: float | None, calib: Path | None
) -> tuple[float, float]:
    if calib is not None:
        path = calib / f"{frame.key.split('_')[0]}.txt" if calib.is_dir() else calib
        return read_stereo_calibration(path)
    if focal is None or baseline is None:
        raise InputError(
            "KITTI 2015 scoring needs --focal and --baseline (or a calibration file): "
            f"{frame.disparity.parent} ships without calibration"
        )
    return float(focal), float(baseline)


class _MonodepthScorer:
    """Accumulates the ``monodepth`` protocol for a stream of frames (see the module docstring)."""

    def __init__(self, *, min_depth: float, max_depth: float, median_scaling: bool,
                 keep_per_image: bool) -> None:
        self.min_depth, self.max_depth = min_depth, max_depth
        self.median_scaling = median_scaling
        self.keep_per_image = keep_per_image
        self.acc = MetricAccumulator()
        self.d1: list[float] = []
        self.bad = 0
        self.empty: list[str] = []
        self.focals: set[tuple[int, float]] = set()

    def add(self, key: str, pred: np.ndarray, gt_disp: np.ndarray, kind: str) -> None:
        pred = prediction_hw(key, pred)
        h, w = gt_disp.shape
        f = focal_for_width(w)
        self.focals.add((w, f))
        fb = f * MONODEPTH_BASELINE
        mask = gt_disp > 0
        if not mask.any():
            self.empty.append(key)
            return
        g_disp = gt_disp[mask].astype(np.float64)
        up = resize_bilinear(pred, (h, w))[mask]
        if kind == "disparity":
            p_disp = np.nan_to_num(up * w, nan=0.0)  # fraction of the width → pixels
            with np.errstate(divide="ignore"):
                # 0 → +inf → the cap; a negative disparity → negative depth → min_depth
                p_depth = clamp_prediction(fb / p_disp, self.min_depth, self.max_depth)
        else:
            p_depth = clamp_prediction(up, self.min_depth, self.max_depth)
            p_disp = fb / p_depth
        g_depth = fb / g_disp
        ratio = None
        if self.median_scaling:
            ratio = float(np.median(g_depth) / np.median(p_depth))
            p_depth = np.clip(p_depth * ratio, self.min_depth, self.max_depth)
        bad = d1_bad_pixels(g_disp, p_disp)
        self.acc.add(key, pixel_sums(p_depth, g_depth), ratio)
        self.d1.append(100.0 * float(bad.mean()))
        self.bad += int(bad.sum())

    def result(self, flip: bool) -> ProtocolResult:
        acc = self.acc
        if len(acc) == 0:
            raise InputError("protocol 'monodepth': no frame has a GT disparity to score")
        macro = acc.macro()
        macro["d1_all"] = float(np.mean(self.d1, dtype=np.float64))
        micro = acc.micro()
        micro["d1_all"] = 100.0 * self.bad / max(1, int(sum(acc.n_pixels)))
        ratios = None
        if self.median_scaling and acc.median_ratios:
            r = np.asarray(acc.median_ratios)
            ratios = {"mean": float(r.mean()), "std": float(r.std()), "median": float(np.median(r))}
        per_image = None
        if self.keep_per_image:
            per_image = [{"key": k, "n_pixels": n, **m, "d1_all": d}
                         for k, n, m, d in zip(acc.keys, acc.n_pixels, acc.per_image, self.d1)]
        focals = ", ".join(f"{w} px → {f:g}" for w, f in sorted(self.focals))
        return ProtocolResult(
            protocol="monodepth", crop="full frame, no crop", gt_variant=GT_VARIANTS["noc"],
            n_images=len(acc), averaging="macro", min_depth=self.min_depth, cap=self.max_depth,
            median_scaling=self.median_scaling, flip=flip, metrics=macro, micro=micro,
            n_pixels=int(sum(acc.n_pixels)), excluded_empty=list(self.empty), median_ratio=ratios,
            per_image=per_image,
            valid_rule="every pixel with GT disparity > 0 (no GT depth cap)",
            extra_metrics=["d1_all"],
            notes=[f"Monodepth's focal by width ({focals}), B = {MONODEPTH_BASELINE:g} m, "
                   "depth = f·B/disparity",
                   "D1-all = % of GT pixels with |Δd| ≥ 3 px and ≥ 5 %"],
        )


def score_monodepth_frames(
    frames: Iterable[tuple[str, np.ndarray, np.ndarray]],
    *,
    prediction_kind: str = "disparity",
    median_scaling: bool = False,
    min_depth: float = MIN_DEPTH,
    max_depth: float = MAX_DEPTH,
    flip: bool = False,
    keep_per_image: bool = False,
) -> ProtocolResult:
    """The ``monodepth`` protocol on in-memory ``(key, prediction, GT disparity in pixels)``
    triples (e.g. a stereo training loop's validation); the GT's width picks the focal length."""
    if prediction_kind not in PREDICTION_KINDS:
        raise ValueError(f"prediction_kind must be one of {PREDICTION_KINDS}, got {prediction_kind!r}")
    scorer = _MonodepthScorer(min_depth=min_depth, max_depth=max_depth, median_scaling=median_scaling,
                              keep_per_image=keep_per_image)
    for key, pred, gt_disp in frames:
        scorer.add(key, pred, np.asarray(gt_disp, np.float64), prediction_kind)
    return scorer.result(flip)


def _prediction_kind(source: Any, kind: str | None) -> str:
    k = kind if kind is not None else str(getattr(source, "kind", "depth"))
    if k not in PREDICTION_KINDS:
        raise ValueError(f"prediction_kind must be one of {PREDICTION_KINDS}, got {k!r}")
    return k


def evaluate_stereo2015(
    source: Any,
    stereo_dir: str | Path,
    *,
    protocol: str = "occ",
    focal: float | None = None,
    baseline: float | None = None,
    calib: str | Path | None = None,
    protocols: Iterable[str] | str = ("none",),
    median_scaling: bool = False,
    min_depth: float = MIN_DEPTH,
    max_depth: float = MAX_DEPTH,
    keep_per_image: bool = False,
    name: str | None = None,
    prediction_kind: str | None = None,
) -> EvalResult:
    """Score a Predictor or PredictionStore (keys = file stems) on KITTI 2015 under one stereo
    ``protocol`` (``monodepth``, ``noc`` or ``occ``; see the module docstring).

    ``protocols`` are the crops of ``noc``/``occ`` (``monodepth`` is full-frame only).
    ``prediction_kind`` says what the source predicts: ``depth`` in metres or ``disparity`` as a
    fraction of the image width; by default the source's ``kind`` (a Predictor of a stereo
    model says ``disparity``), else ``depth``. The result's protocol key is ``monodepth`` for
    that protocol and the crop names otherwise.
    """
    from mde import _native

    if protocol not in STEREO_PROTOCOLS:
        raise InputError(f"unknown stereo protocol {protocol!r}; choose from {STEREO_PROTOCOLS}")
    pkind = _prediction_kind(source, prediction_kind)
    mono = protocol == "monodepth"
    crops = expand_protocols(protocols)
    if mono and crops != ("none",):
        raise InputError(f"the monodepth protocol scores the full frame; crops {list(crops)} apply "
                         "to the noc/occ protocols")
    if mono and (focal is not None or baseline is not None or calib is not None):
        raise InputError("the monodepth protocol fixes f by image width and B = 0.54 m; "
                         "--focal/--baseline/--stereo-calib apply to the noc/occ protocols")
    gt_name = "noc" if mono else protocol
    frames = find_stereo2015_frames(stereo_dir, gt_name)
    calib_path = Path(calib) if calib is not None else None
    label, tdata, generation, kind, path, sha, flip = describe_source(source)
    scorer = Scorer(crops, median_scaling=median_scaling,
                     min_depth=min_depth, max_depth=max_depth, keep_per_image=keep_per_image)
    mono_scorer = _MonodepthScorer(min_depth=min_depth, max_depth=max_depth,
                                   median_scaling=median_scaling, keep_per_image=keep_per_image)
    missing = []
    for fr in frames:
        disp = read_disparity_png(fr.disparity)
        if kind == "predictions":
            if fr.key not in source:
                missing.append(fr.key)
                continue
            pred = source.get(fr.key)
        else:
            try:
                rgb = _native.read_rgb_png(fr.image)
            except (OSError, _native.MdeError) as exc:
                raise InputError(f"{fr.image}: cannot read image ({exc})") from exc
            pred = source.predict(rgb)
        if mono:
            mono_scorer.add(fr.key, pred, disp, pkind)
            continue
        f, b = _frame_calib(fr, focal, baseline, calib_path)
        gt = disparity_to_depth(disp, f, b)
        if pkind == "disparity":  # resize the disparity (not the depth), then convert
            h, w = gt.shape
            pred = disparity_to_depth(resize_bilinear(np.asarray(pred).squeeze(), (h, w)) * w, f, b)
            pred[pred == 0] = np.inf  # no disparity = infinitely far (clamped to the cap)
        scorer.add(fr.key, pred, gt)
    if missing:
        raise InputError(f"{path}: no prediction for {len(missing)} frame(s), e.g. {missing[:5]}")
    if mono:
        results = {"monodepth": mono_scorer.result(flip)}
    else:
        results = scorer.results(GT_VARIANTS[protocol], flip)
        for r in results.values():
            r.notes = [f"stereo protocol `{protocol}`: {STEREO_PROTOCOL_DESCRIPTIONS[protocol]}"]
            if pkind == "disparity":
                r.notes.append("disparity predictions: depth = f·B/(W·disparity)")
    return EvalResult(
        model=name or label, train_data=tdata, generation=generation, source=kind,
        source_path=path, checkpoint_sha256=sha, data_dir=str(frames[0].disparity.parent.parent),
        split="kitti2015-training", gt_variant=GT_VARIANTS[gt_name], n_rows=len(frames),
        excluded_null=[], protocols=results,
    )
