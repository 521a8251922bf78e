"""Which process this is among a launcher's ranks (torchrun, SLURM), from the environment alone.

Its own module at the bottom of the package, os only: the run lock (``mde.runlock``), which the
prepare commands below training also take, needs the rank without importing training or torch.
:mod:`mde.train.ddp` builds the process group on it.
"""

from __future__ import annotations

import os
from dataclasses import dataclass

__all__ = ["DistInfo", "env_world"]


@dataclass(frozen=True)
class DistInfo:
    rank: int = 0
    world_size: int = 1
    local_rank: int = 0

    @property
    def distributed(self) -> bool:
        return self.world_size > 1

    @property
    def main(self) -> bool:
        return self.rank == 0


def env_world() -> DistInfo:
    """Rank/world from torchrun's RANK/WORLD_SIZE/LOCAL_RANK, else SLURM's, else single."""
    env = os.environ
    if "WORLD_SIZE" in env and "RANK" in env:
        return DistInfo(int(env["RANK"]), int(env["WORLD_SIZE"]), int(env.get("LOCAL_RANK", 0)))
    if "SLURM_NTASKS" in env and "SLURM_PROCID" in env and int(env["SLURM_NTASKS"]) > 1:
        return DistInfo(int(env["SLURM_PROCID"]), int(env["SLURM_NTASKS"]), int(env.get("SLURM_LOCALID", 0)))
    return DistInfo()
