"""Distributed helpers: process-group setup, barriers, collectives (rank discovery: mde.rank).

Launch with ``torchrun --standalone --nproc-per-node=G -m mde.cli train ...`` (or
``--rdzv-endpoint localhost:0`` to avoid port clashes). Backend: nccl on CUDA, gloo on CPU.
Only rank 0 logs and writes checkpoints/manifests; the others wait at :func:`barrier`.
Without a launcher everything here is a no-op single process.
"""

from __future__ import annotations

import os
from typing import Any

from mde.rank import DistInfo, env_world

__all__ = ["DistInfo", "env_world", "setup", "teardown", "barrier", "is_main", "all_gather_object",
           "broadcast_object", "any_flag", "all_reduce_sum"]


def _initialised() -> bool:
    import torch.distributed as dist

    return dist.is_available() and dist.is_initialized()


def setup(device: str = "auto") -> DistInfo:
    """Initialise the default process group once (idempotent); returns this process's place.

    SLURM launches without torchrun need MASTER_ADDR/MASTER_PORT in the environment.
    """
    info = env_world()
    if not info.distributed or _initialised():
        return info
    import torch
    import torch.distributed as dist

    cuda = device.startswith("cuda") or (device == "auto" and torch.cuda.is_available())
    if cuda:
        torch.cuda.set_device(info.local_rank)
    os.environ.setdefault("RANK", str(info.rank))
    os.environ.setdefault("WORLD_SIZE", str(info.world_size))
    dist.init_process_group("nccl" if cuda else "gloo")
    return info


def teardown() -> None:
    if _initialised():
        import torch.distributed as dist

        dist.destroy_process_group()


def barrier() -> None:
    if _initialised():
        import torch.distributed as dist

        dist.barrier()


def is_main() -> bool:
    if _initialised():
        import torch.distributed as dist

        return dist.get_rank() == 0
    return True


def all_gather_object(obj: Any) -> list[Any]:
    if not _initialised():
        return [obj]
    import torch.distributed as dist

    out: list[Any] = [None] * dist.get_world_size()
    dist.all_gather_object(out, obj)
    return out


def broadcast_object(obj: Any, src: int = 0) -> Any:
    if not _initialised():
        return obj
    import torch.distributed as dist

    box = [obj]
    dist.broadcast_object_list(box, src=src)
    return box[0]


def _device_for_collectives() -> Any:
    import torch
    import torch.distributed as dist

    if dist.get_backend() == "nccl":
        return torch.device("cuda", torch.cuda.current_device())
    return torch.device("cpu")


def any_flag(flag: bool) -> bool:
    """True on every rank if any rank passes True (used to stop all ranks at the same step)."""
    if not _initialised():
        return flag
    import torch
    import torch.distributed as dist

    t = torch.tensor([1.0 if flag else 0.0], device=_device_for_collectives())
    dist.all_reduce(t, op=dist.ReduceOp.MAX)
    return bool(t.item() > 0)


def all_reduce_sum(values: list[float]) -> list[float]:
    if not _initialised():
        return list(values)
    import torch
    import torch.distributed as dist

    t = torch.tensor(values, dtype=torch.float64, device=_device_for_collectives())
    dist.all_reduce(t)
    return [float(v) for v in t.cpu()]
