"""Data parallelism under ``torchrun``: rank discovery, batch sharding, small collectives.

Gradient averaging is torch's ``DistributedDataParallel``: the trainer wraps the
loss module (which owns the model) in it, so communication overlaps backward
in buckets. CPU uses the ``gloo`` backend, CUDA ``nccl``.
"""

from __future__ import annotations

import os
from dataclasses import dataclass

import torch
import torch.distributed as dist


@dataclass(frozen=True)
class DistInfo:
    """Where this process sits in a data-parallel run."""

    rank: int = 0
    """Global rank of this process."""
    world_size: int = 1
    """Number of processes."""
    local_rank: int = 0
    """Rank on this node (selects the CUDA device)."""

    @property
    def is_main(self) -> bool:
        """True on the process that logs, evaluates and checkpoints."""
        return self.rank == 0

    @property
    def enabled(self) -> bool:
        """True when more than one process takes part."""
        return self.world_size > 1


def init_distributed(device: str | torch.device = "cpu") -> DistInfo:
    """Join the process group described by torchrun's environment, if any.

    Without ``WORLD_SIZE`` (or with ``WORLD_SIZE=1``) nothing is initialised.
    """
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world <= 1:
        return DistInfo()
    rank = int(os.environ["RANK"])
    local_rank = int(os.environ.get("LOCAL_RANK", "0"))
    if not dist.is_initialized():
        backend = "nccl" if torch.device(device).type == "cuda" else "gloo"
        dist.init_process_group(backend=backend)
    return DistInfo(rank=rank, world_size=world, local_rank=local_rank)


def gather_objects(obj, info: DistInfo) -> list:
    """Every rank's ``obj`` (picklable), in rank order, on every rank; ``[obj]`` alone.

    A collective: every rank must call it.
    """
    if not info.enabled:
        return [obj]
    out = [None] * info.world_size
    dist.all_gather_object(out, obj)
    return out


def process_rank() -> int:
    """This process's global rank (0 when no process group is initialised)."""
    return dist.get_rank() if dist.is_available() and dist.is_initialized() else 0


def shutdown_distributed() -> None:
    """Leave the process group, if one was joined (call once, at the end of a job)."""
    if dist.is_available() and dist.is_initialized():
        dist.destroy_process_group()


def barrier(info: DistInfo) -> None:
    """Wait for every rank (no-op in a single process)."""
    if info.enabled:
        dist.barrier()


def any_rank(flag: bool, info: DistInfo, device: torch.device) -> bool:
    """True on every rank when ``flag`` is true on any (a collective; ``flag`` alone)."""
    if not info.enabled:
        return flag
    t = torch.tensor([int(flag)], device=device)
    dist.all_reduce(t, op=dist.ReduceOp.MAX)
    return bool(t.item())


def shard_batch(batch, info: DistInfo):
    """This rank's contiguous shard of a global batch (a TensorDict with batch dim 0)."""
    if not info.enabled:
        return batch
    total = batch.batch_size[0]
    if total % info.world_size:
        raise ValueError(
            f"batch_size: expected a multiple of the world size {info.world_size}, found {total}"
        )
    per = total // info.world_size
    return batch[info.rank * per : (info.rank + 1) * per]
