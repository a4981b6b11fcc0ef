"""The process group, the device, the collectives and the samplers: one place for all of them.

One code path for a single process (no process group) and ``torchrun --nproc_per_node W ...``
(``torch.distributed``): every helper here is a no-op when no process group is initialised, so
training, evaluation and the tokenizer's reconstruction run unchanged in either. The backend
follows the device: NCCL for CUDA, gloo for CPU (:func:`backend_for`).

Why a W-process training run follows the 1-process run on the same global batch B: with
``DistributedSampler`` rank r takes positions r, r + W, r + 2W, ... of the epoch's seeded
permutation, so its i-th batch of b = B / W items covers positions [i*B, (i+1)*B) together with
the other ranks' i-th batches: the *same set* of samples as the single process's i-th batch. Each
rank's loss is a mean over its b items and DDP averages gradients over ranks, so the update is the
mean gradient over the same B samples (equal only up to float summation order).

That holds for losses that are means of per-sample (or per-voxel) terms. Batch-level ratios,
such as Lovasz-softmax or MonoScene's scal losses computed over all voxels of the batch, are
per-rank statistics under DDP (as in every public DDP implementation of them): a W-process run
then optimises a slightly different objective than one process on the whole global batch.

Evaluation shards with :class:`ShardSampler`'s rule (rank r takes items r, r + W, ...; no
padding) and sums integer counts with :func:`all_reduce_sum`, so its numbers do not depend on W.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass
from typing import Any, Callable, Iterator

import torch
import torch.distributed as dist
from torch.utils.data import DistributedSampler, Sampler

__all__ = [
    "DistEnv",
    "backend_for",
    "init_distributed",
    "shutdown_distributed",
    "rank_world",
    "all_reduce_sum",
    "all_gather_objects",
    "broadcast_object",
    "decide_on_main",
    "barrier",
    "ResumableDistributedSampler",
    "ShardSampler",
]


@dataclass(frozen=True)
class DistEnv:
    """Where this process sits: rank / world size and the device it computes on."""

    rank: int = 0
    world_size: int = 1
    local_rank: int = 0
    device: torch.device = torch.device("cpu")

    @property
    def is_main(self) -> bool:
        return self.rank == 0

    @property
    def distributed(self) -> bool:
        return self.world_size > 1 and dist.is_available() and dist.is_initialized()


def _env_int(name: str, default: int) -> int:
    v = os.environ.get(name)
    if v is None or v == "":
        return default
    try:
        return int(v)
    except ValueError:
        raise ValueError(f"environment variable {name}={v!r} is not an integer") from None


def backend_for(device: torch.device) -> str:
    """The collective backend for tensors on ``device``: NCCL for CUDA, gloo otherwise."""
    return "nccl" if torch.device(device).type == "cuda" else "gloo"


def _pick_device(device: str, world: int, local_rank: int) -> torch.device:
    """``device`` ("auto", "cpu", "cuda", "cuda:N") -> the device this rank computes on.

    Under torchrun (world > 1) each rank takes cuda:LOCAL_RANK, so an explicit index is refused
    there; in a single process "cuda" is cuda:LOCAL_RANK (0) and "cuda:N" is that device.
    """
    if device == "auto":
        use_cuda, index = torch.cuda.is_available(), None
    else:
        try:
            asked = torch.device(device)
        except RuntimeError:
            asked = None
        if asked is None or asked.type not in ("cpu", "cuda"):
            raise ValueError(f"device must be 'auto', 'cpu', 'cuda' or 'cuda:N', got {device!r}")
        use_cuda, index = asked.type == "cuda", asked.index
    if not use_cuda:
        return torch.device("cpu")
    if not torch.cuda.is_available():
        raise ValueError(f"device {device!r} was asked for but CUDA is not available")
    if index is not None and world > 1:
        raise ValueError(f"device {device!r}: under torchrun each rank uses cuda:LOCAL_RANK; pass 'cuda'")
    index = local_rank if index is None else index
    if index >= torch.cuda.device_count():
        raise ValueError(f"cuda:{index} asked for (LOCAL_RANK {local_rank}) but only "
                         f"{torch.cuda.device_count()} CUDA device(s) are visible")
    return torch.device("cuda", index)


def init_distributed(device: str = "auto") -> DistEnv:
    """Read torchrun's environment (RANK, WORLD_SIZE, LOCAL_RANK) and set up the process group.

    Without that environment (or with WORLD_SIZE=1) no process group is created and the run is a
    plain single process. ``device``: "auto" = cuda:LOCAL_RANK when CUDA is available, else cpu;
    "cpu"; "cuda" (= cuda:LOCAL_RANK); "cuda:N" (single process only). The backend follows the
    device (:func:`backend_for`). A process group that already exists is joined as it is.
    """
    world = _env_int("WORLD_SIZE", 1)
    rank = _env_int("RANK", 0)
    local_rank = _env_int("LOCAL_RANK", 0)
    dev = _pick_device(device, world, local_rank)
    if dev.type == "cuda":
        torch.cuda.set_device(dev)
    if world > 1 and not dist.is_initialized():
        kwargs: dict[str, Any] = {"backend": backend_for(dev)}
        if dev.type == "cuda":
            kwargs["device_id"] = dev
        dist.init_process_group(**kwargs)
    if world > 1:
        rank, world = dist.get_rank(), dist.get_world_size()
    return DistEnv(rank=rank, world_size=world, local_rank=local_rank, device=dev)


def shutdown_distributed() -> None:
    if dist.is_available() and dist.is_initialized():
        dist.destroy_process_group()


def _initialised() -> bool:
    return dist.is_available() and dist.is_initialized() and dist.get_world_size() > 1


def rank_world() -> tuple[int, int]:
    """(rank, world size) of this process: (0, 1) without a process group."""
    if dist.is_available() and dist.is_initialized():
        return dist.get_rank(), dist.get_world_size()
    return 0, 1


def _staging_device() -> torch.device:
    """Where a CPU tensor travels for an NCCL collective: this rank's current CUDA device."""
    return torch.device("cuda", torch.cuda.current_device())


def all_reduce_sum(t: torch.Tensor) -> torch.Tensor:
    """Sum ``t`` over ranks in place (no-op in a single process); returns ``t``.

    gloo reduces tensors where they are; NCCL reduces CUDA tensors only, so a CPU tensor (the
    metric accumulators keep their counts on the CPU) is copied to the current CUDA device,
    reduced there and copied back into ``t``.
    """
    if not _initialised():
        return t
    if dist.get_backend() == "nccl" and t.device.type != "cuda":
        staged = t.to(_staging_device(), copy=True)
        dist.all_reduce(staged, op=dist.ReduceOp.SUM)
        t.copy_(staged)
    else:
        dist.all_reduce(t, op=dist.ReduceOp.SUM)
    return t


def all_gather_objects(obj: Any) -> list[Any]:
    """Every rank's ``obj``, in rank order (``[obj]`` in a single process)."""
    if not _initialised():
        return [obj]
    out: list[Any] = [None] * dist.get_world_size()
    dist.all_gather_object(out, obj)
    return out


def broadcast_object(obj: Any, src: int = 0) -> Any:
    """Rank ``src``'s ``obj`` on every rank."""
    if not _initialised():
        return obj
    box = [obj]
    dist.broadcast_object_list(box, src=src)
    return box[0]


def barrier() -> None:
    if _initialised():
        dist.barrier()


def decide_on_main(decide: Callable[[], Any], is_main: bool,
                   errors: tuple[type[BaseException], ...] = (ValueError, OSError)) -> Any:
    """Run ``decide()`` on rank 0 only and give its result to every rank; if it raised one of
    ``errors``, every rank raises that error (a rank that raised alone would leave the others
    waiting in the next collective). Ends with a barrier."""
    result, error = None, None
    if is_main:
        try:
            result = decide()
        except errors as e:
            error = e
    result, error = broadcast_object((result, error))
    if error is not None:
        raise error
    barrier()
    return result


class ResumableDistributedSampler(DistributedSampler):
    """``DistributedSampler`` (seeded, epoch-aware shuffle, drop_last) that can start mid-epoch.

    ``set_position(epoch, start_batch, batch_size)`` skips the first ``start_batch`` per-rank
    batches of that epoch's order *without loading them*, which is how ``--resume`` continues on
    exactly the batch after the last checkpointed step.
    """

    def __init__(self, dataset: Any, num_replicas: int, rank: int, seed: int, shuffle: bool = True) -> None:
        super().__init__(dataset, num_replicas=num_replicas, rank=rank, shuffle=shuffle, seed=seed, drop_last=True)
        self._skip = 0

    def set_position(self, epoch: int, start_batch: int, batch_size: int) -> None:
        self.set_epoch(epoch)
        self._skip = start_batch * batch_size

    def __iter__(self) -> Iterator[int]:
        it = super().__iter__()
        for i, idx in enumerate(it):
            if i >= self._skip:
                yield idx

    def __len__(self) -> int:
        return max(0, self.num_samples - self._skip)


class ShardSampler(Sampler[int]):
    """Validation order: rank r takes items r, r + W, ... with no padding and no repeats.

    ``DistributedSampler`` pads the last round by repeating items, which would count them twice
    in summed metrics; here ranks may get one item fewer, which is harmless because validation
    runs the bare model (no DDP collectives during the forward pass).
    """

    def __init__(self, n: int, num_replicas: int, rank: int) -> None:
        self.n, self.num_replicas, self.rank = int(n), int(num_replicas), int(rank)

    def __iter__(self) -> Iterator[int]:
        return iter(range(self.rank, self.n, self.num_replicas))

    def __len__(self) -> int:
        return max(0, math.ceil((self.n - self.rank) / self.num_replicas))
