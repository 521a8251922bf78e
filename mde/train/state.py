"""The state of a training run: what it trains (:class:`RunSpec`), where it stands
(:class:`TrainState`, which checkpoints and restores itself) and the facts of the run that stay
out of the checkpoint (:class:`RunFacts`, OUT/train.json).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from mde import __version__
from mde.errors import InputError
from mde.format import checkpoint as ckpt_io
from mde.format.checkpoint_meta import check_resume_meta

__all__ = ["RunSpec", "TrainState", "RunFacts"]


@dataclass(frozen=True)
class RunSpec:
    """What a run trains; fixed for the run. A checkpoint records it, and resuming requires
    the same config hash and data fingerprint."""

    model_config: dict[str, Any]
    input_size: tuple[int, int]
    name: str
    generation: int
    train_data: str
    config: dict[str, Any]  # Config.training_dict()
    config_hash: str
    data_fingerprint: str
    steps_per_epoch: int
    world_size: int


@dataclass
class TrainState:
    """Everything that changes while training and that a resume restores."""

    model: Any  # the bare module (not the DDP wrapper): its state_dict has no "module." prefix
    optimizer: Any
    scheduler: Any
    epoch: int = 0  # epochs finished
    batch: int = 0  # loader position within the current epoch
    step: int = 0
    loss_sum: float = 0.0  # this epoch, this rank: summed finite losses, their count, skipped steps
    loss_n: int = 0
    skipped: int = 0
    # this epoch, this rank: summed parts of the loss (the stereo objective's appearance,
    # smoothness and left-right terms), recorded in the epoch's history as their means
    term_sums: dict[str, float] = field(default_factory=dict)
    history: list[dict[str, Any]] = field(default_factory=list)

    def to_checkpoint(self, spec: RunSpec, *, complete: bool, rng: list[dict[str, Any]]) -> dict[str, Any]:
        """The checkpoint dict (``mde.format.checkpoint`` stores it as safetensors + JSON); ``rng``
        holds every rank's RNG states (``checkpoint.rng_state``)."""
        return {
            "format": ckpt_io.FORMAT, "version": ckpt_io.VERSION, "mde_version": __version__,
            "model_config": spec.model_config, "model": self.model.state_dict(), "input_size": list(spec.input_size),
            "name": spec.name, "generation": spec.generation, "train_data": spec.train_data,
            "config": spec.config, "config_hash": spec.config_hash, "data_fingerprint": spec.data_fingerprint,
            "optimizer": self.optimizer.state_dict(), "scheduler": self.scheduler.state_dict(),
            "epoch": self.epoch, "batch": self.batch, "step": self.step,
            "epoch_loss": [self.loss_sum, self.loss_n, self.skipped],
            "steps_per_epoch": spec.steps_per_epoch, "world_size": spec.world_size,
            "history": self.history, "complete": complete, "rng": rng,
            # only when there are terms: a supervised checkpoint's bytes stay as they were
            **({"epoch_terms": dict(self.term_sums)} if self.term_sums else {}),
        }

    @classmethod
    def from_checkpoint(cls, ck: dict[str, Any], model: Any, optimizer: Any, scheduler: Any,
                        rank: int, where: str | Path = "checkpoint") -> TrainState:
        """Load ``ck`` into the fresh objects and this process's RNGs. On another world size,
        ranks beyond the saved ones take a saved rank's streams. A resume state of the wrong
        shape (a hand-edited or foreign file) is an InputError naming ``where`` and the field."""
        counters = _resume_fields(ck, where)
        try:
            model.load_state_dict(ck["model"])
            optimizer.load_state_dict(ck["optimizer"])
            scheduler.load_state_dict(ck["scheduler"])
            rngs = ck["rng"]
            ckpt_io.set_rng_state(rngs[rank % len(rngs)])
        except (KeyError, ValueError, TypeError, RuntimeError, IndexError) as e:
            raise InputError(f"{where}: its resume state does not fit this run ({type(e).__name__}: "
                             f"{str(e)[:300]}); start afresh without --resume or use another --out") from None
        loss_sum, loss_n, skipped = counters["epoch_loss"]
        return cls(model, optimizer, scheduler, epoch=counters["epoch"], batch=counters["batch"],
                   step=counters["step"], loss_sum=loss_sum, loss_n=loss_n, skipped=skipped,
                   term_sums=counters["epoch_terms"], history=counters["history"])

    def finish_epoch(self, record: dict[str, Any]) -> None:
        self.history.append(record)
        self.epoch += 1
        self.batch = 0
        self.loss_sum, self.loss_n, self.skipped = 0.0, 0, 0
        self.term_sums = {}


@dataclass
class RunFacts:
    """OUT/train.json: facts of the run that are no part of the model (so not in the checkpoint,
    which must not depend on wall-clock time)."""

    device: str
    world_size: int
    amp_bf16: bool
    channels_last: bool
    loader: str
    torch_threads: int
    resumed_from: list[int]
    epoch_seconds: list[float]
    seconds_before: float  # of the runs this one resumes
    seconds: float = 0.0

    @classmethod
    def for_run(cls, out: Path, resumed: bool, *, step: int, device: str, world_size: int, amp: bool,
                channels_last: bool) -> RunFacts:
        """The facts of a run starting now, continuing those in ``out/train.json`` on resume."""
        import torch

        from mde.format import read_json_or_empty

        prev = read_json_or_empty(Path(out) / "train.json") if resumed else {}
        return cls(
            device=device, world_size=world_size, amp_bf16=amp, channels_last=bool(channels_last),
            loader="mde.data.ShardLoader", torch_threads=torch.get_num_threads(),
            resumed_from=list(prev.get("resumed_from", [])) + [step] if resumed else [],
            epoch_seconds=prev.get("epoch_seconds", []) if resumed else [],
            seconds_before=float(prev.get("seconds", 0.0)),
        )


def _resume_fields(ck: dict[str, Any], where: str | Path) -> dict[str, Any]:
    """The resume counters of ``ck``, checked (mde.format.checkpoint_meta): what a crafted file
    could make crash later."""
    meta = check_resume_meta(ck, where)
    loss_sum, loss_n, skipped = meta.epoch_loss
    return {"epoch": meta.epoch, "batch": meta.batch, "step": meta.step,
            "epoch_loss": (float(loss_sum), loss_n, skipped),
            "epoch_terms": {str(k): float(v) for k, v in meta.epoch_terms.items()}, "history": list(ck.get("history", []))}
