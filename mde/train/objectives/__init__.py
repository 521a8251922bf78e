"""What a training run learns from (``train.objective``): one protocol, one module per objective.

The trainer (mde.train.loop) owns everything an objective shares: the model, the optimiser, the
loader's position, checkpoints, DDP, the history. An :class:`Objective` owns what differs:

* the loader options (``pairs``: stereo pairs or single rows; ``normalize``: what the loader
  hands over) and which sources it accepts (:meth:`Objective.check_sources`);
* the loss of a batch and its logged parts (:attr:`Objective.terms`: each an epoch mean in the
  history, reduced over DDP ranks and resumed bit for bit like the loss);
* the depth the network's output means, for validation (:meth:`Objective.val_depths`).

``supervised`` (mde.train.objectives.supervised)
    SILog on depth GT and pseudo-labels (the thesis; mde.train.objective's levers).
``stereo`` (mde.train.objectives.stereo)
    Monodepth's self-supervision of a disparity model from stereo pairs (thesis Table 4.5).
``hybrid`` (mde.train.objectives.hybrid)
    A depth model on SILog of its depth target plus the stereo photometric and smoothness terms
    of the disparity its depth implies (issue 21; Kuznietsov et al. 2017's combination).
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from mde.train.objectives.base import OBJECTIVES, Forward, Objective, RunContext

if TYPE_CHECKING:
    from mde.train.config_sections import LossSection

__all__ = ["Objective", "RunContext", "Forward", "build_objective", "OBJECTIVES"]


def build_objective(name: str, loss: LossSection) -> Objective:
    """The objective ``train.objective`` names, with the run's loss settings (an objective reads
    the loss section only; what it derives from the rest comes resolved in its RunContext)."""
    if name == "stereo":
        from mde.train.objectives.stereo import StereoObjective

        return StereoObjective(loss)
    if name == "hybrid":
        from mde.train.objectives.hybrid import HybridObjective

        return HybridObjective(loss)
    from mde.train.objectives.supervised import SupervisedObjective

    return SupervisedObjective(loss)
