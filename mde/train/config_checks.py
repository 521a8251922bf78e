"""The checks of a config that a field's type cannot express: ranges, shapes, choices known at
runtime, and which keys belong to which objective. Each error names the key (ConfigError)."""

from __future__ import annotations

import re
from typing import Any, Protocol

from mde.errors import ConfigError
from mde.train.config_sections import (
    AUGMENT_CHOICES,
    DataSection,
    IterateSection,
    LossSection,
    ModelSection,
    OptimSection,
    PseudoSection,
    TrainSection,
)

__all__ = ["MAX_THREADS", "Sections", "check_config"]

MAX_THREADS = 256  # loader or torch threads: more than any machine mde runs on has cores


class Sections(Protocol):
    """What the checks read of a ``mde.train.config.Config`` (which sits above this module)."""

    @property
    def model(self) -> ModelSection: ...
    @property
    def data(self) -> DataSection: ...
    @property
    def optim(self) -> OptimSection: ...
    @property
    def loss(self) -> LossSection: ...
    @property
    def train(self) -> TrainSection: ...
    @property
    def pseudo(self) -> PseudoSection: ...
    @property
    def iterate(self) -> IterateSection: ...


def check_config(cfg: Sections, where: str = "config") -> None:
    """The checks a field's type cannot express (ranges, shapes, choices known at runtime), of
    ``cfg`` itself; its iterate.student overlay is built and checked by ``Config.validate``."""

    def bad(msg: str) -> ConfigError:
        return ConfigError(f"{where}: {msg}")

    d, o, t, p, it = cfg.data, cfg.optim, cfg.train, cfg.pseudo, cfg.iterate
    if d.input_size is not None:
        if (len(d.input_size) != 2 or any(int(s) < 32 or int(s) % 32 for s in d.input_size)
                or d.input_size[0] * d.input_size[1] > 4096 * 4096):
            # the bound is the predictor's MAX_INPUT_PIXELS: what a checkpoint may declare
            raise bad(f"data.input_size must be [H, W], multiples of 32, at most 4096x4096 pixels in all, "
                      f"got {d.input_size}")
    if isinstance(d.augment, str) and d.augment not in AUGMENT_CHOICES:
        raise bad(f"data.augment must be one of {AUGMENT_CHOICES} or a mapping, got {d.augment!r}")
    if d.val_limit is not None and d.val_limit < 1:
        raise bad("data.val_limit must be ≥ 1 or null")
    if not d.pseudo_weight > 0:
        raise bad("data.pseudo_weight must be > 0")
    lo = cfg.loss
    if d.unlabeled_ratio < 0:
        raise bad("data.unlabeled_ratio must be ≥ 0 (0 = uniform mixing)")
    if d.unlabeled_ratio > 0 and lo.balance != "source":
        raise bad("data.unlabeled_ratio > 0 (separate labeled and pseudo-labelled batches) takes its loss "
                  "per source: set loss.balance = source (L_gt + loss.pseudo_weight · L_pseudo)")
    if lo.pseudo_weight != "auto" and not lo.pseudo_weight >= 0:
        raise bad("loss.pseudo_weight must be ≥ 0 or auto")
    if not 0 <= lo.pseudo_drop_top < 1:
        raise bad(f"loss.pseudo_drop_top must be in [0, 1), got {lo.pseudo_drop_top}")
    if not (lo.photometric_weight >= 0 and lo.smoothness_weight >= 0):
        raise bad("loss.photometric_weight and loss.smoothness_weight must be ≥ 0")
    if not 1 <= lo.photometric_scales <= 6:
        raise bad(f"loss.photometric_scales must be 1 to 6, got {lo.photometric_scales}")
    if not 0 <= lo.pseudo_top < 1 or (lo.pseudo_coverage == "top") != (lo.pseudo_top > 0):
        raise bad("loss.pseudo_top must be in (0, 1) with loss.pseudo_coverage = top, and 0 otherwise")
    if not 0 <= lo.confidence_threshold <= 1:
        raise bad(f"loss.confidence_threshold must be in [0, 1], got {lo.confidence_threshold}")
    if not 0 < lo.confidence_keep <= 1:
        raise bad(f"loss.confidence_keep must be in (0, 1], got {lo.confidence_keep}")
    if p.mc_passes < 2:
        raise bad(f"pseudo.mc_passes must be ≥ 2 (an ensemble), got {p.mc_passes}")
    if not (o.lr > 0 and o.eps > 0 and o.weight_decay >= 0):
        raise bad("optim.lr and optim.eps must be > 0, optim.weight_decay ≥ 0")
    if len(o.betas) != 2 or not all(0 <= b < 1 for b in o.betas):
        raise bad(f"optim.betas must be two numbers in [0, 1), got {o.betas}")
    if o.lr_decay_every < 1 or not (0 < o.lr_decay_factor <= 1):
        raise bad("optim.lr_decay_every must be ≥ 1 and optim.lr_decay_factor in (0, 1]")
    if t.epochs < 1 or t.batch_size < 1:
        raise bad("train.epochs and train.batch_size must be ≥ 1")
    if t.steps_per_epoch is not None and t.steps_per_epoch < 1:
        raise bad("train.steps_per_epoch must be ≥ 1 or null")
    if t.checkpoint_every < 0 or t.log_every < 1:
        raise bad("train.checkpoint_every must be ≥ 0 and train.log_every ≥ 1")
    for key, n in (("data.threads", d.threads), ("train.threads", t.threads)):
        if n is not None and not 1 <= n <= MAX_THREADS:
            raise bad(f"{key} must be 1 … {MAX_THREADS} or null (the default), got {n}")
    if not 0 <= d.prefetch <= 64:
        raise bad(f"data.prefetch must be 0 … 64 batches, got {d.prefetch}")
    if not 0 <= t.seed < 2**32:
        raise bad(f"train.seed must be in [0, 2^32), got {t.seed}")
    if not re.fullmatch(r"auto|cpu|cuda(:\d{1,3})?|mps", t.device):
        raise bad(f"train.device must be auto, cpu, cuda, cuda:N or mps, got {t.device[:40]!r}")
    _check_objective(cfg, bad)
    if p.batch_size < 1 or p.shard_rows < 1:
        raise bad("pseudo.batch_size and pseudo.shard_rows must be ≥ 1")
    if it.generations < 0:
        raise bad("iterate.generations must be ≥ 0")
    from mde.scoring.crops import PROTOCOLS

    for pr in it.eval_protocols:
        if pr not in PROTOCOLS:
            raise bad(f"iterate.eval_protocols: unknown protocol {pr!r}; choose from {PROTOCOLS}")


def _check_objective(cfg: Sections, bad: Any) -> None:
    """The model must predict what the objective trains, and a key of another objective's loss
    is an error rather than silently ignored."""
    m, lo, d, obj = cfg.model, cfg.loss, cfg.data, cfg.train.objective
    hybrid_only = {"loss.photometric_weight": (lo.photometric_weight, 20.0),
                   "loss.smoothness_weight": (lo.smoothness_weight, 0.1),
                   "loss.photometric_scales": (lo.photometric_scales, 1),
                   "data.stereo_splits": (d.stereo_splits, None)}
    if obj != "hybrid":
        set_ = [k for k, (v, default) in hybrid_only.items() if v != default]
        if set_:
            raise bad(f"{', '.join(set_)}: options of train.objective = hybrid (got {obj})")
    if obj in ("supervised", "hybrid"):
        if m.is_stereo:
            raise bad(f"model.name {m.name} predicts disparity: set train.objective = stereo, or choose a "
                      "depth model (effnet-bN-wasp)")
        if obj == "supervised" and lo.smoothness_axes != "xy":
            raise bad("loss.smoothness_axes belongs to the stereo losses: it has no meaning with "
                      "train.objective = supervised")
        if obj == "hybrid" and lo.confidence != "off":
            raise bad("loss.confidence: the hybrid objective's stereo pairs carry no confidence maps; "
                      "leave it off (loss.pseudo_drop_top filters pseudo-label pixels by their loss)")
        return
    if not m.is_stereo:
        raise bad(f"train.objective = stereo trains a disparity model: set model.name to monodepth-effnet-bN "
                  f"or monodepth-effnet-bN-wasp (got {m.name}), or use --config modified-monodepth-aspp "
                  "(thesis Table 4.5)")
    supervised = {"loss.balance": (lo.balance, "pooled"), "loss.pseudo_coverage": (lo.pseudo_coverage, "full"),
                  "loss.confidence": (lo.confidence, "off"), "data.unlabeled_ratio": (d.unlabeled_ratio, 0),
                  "loss.pseudo_drop_top": (lo.pseudo_drop_top, 0.0)}
    set_ = [k for k, (v, default) in supervised.items() if v != default]
    if set_:
        raise bad(f"{', '.join(set_)}: supervised-loss options have no meaning with train.objective = stereo")
