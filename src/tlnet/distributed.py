"""Multi-process training with torch.distributed, launched by torchrun::

    torchrun --standalone --nproc_per_node=K -m tlnet train --data ... --out RUN [--set train.batch_size=B]

torchrun sets WORLD_SIZE, RANK and LOCAL_RANK in each process; :func:`setup` reads them
and joins the process group (gloo on the CPU, nccl on CUDA, each rank on cuda:LOCAL_RANK).
Without them (plain ``tlnet train``) everything here is a no-op for one process.

How a step is shared (tlnet.training): a step takes the K * B frames that one process
with ``train.batch_size = K * B`` would take; rank r takes places r, r + K, r + 2K, ...
of that global batch, and every random draw of a frame is keyed by its place, so the
split does not change what is computed. DistributedDataParallel averages the gradients
of the ranks, each of which averaged its own frames' losses: the step's gradient is the
mean over all K * B frames, as in one process. Rank 0 alone writes checkpoints, logs and
validation results; the others wait for it where it matters.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from datetime import timedelta

import torch
import torch.distributed as dist

from .checkpoint import resolve_device
from .errors import TLNetError

# validation on rank 0 can take minutes while the others wait at a barrier
TIMEOUT = timedelta(minutes=60)


@dataclass(frozen=True)
class Context:
    """This process's place: rank in [0, world), local_rank on its machine."""

    rank: int = 0
    world: int = 1
    local_rank: int = 0
    owns_group: bool = False  # setup() started the process group (and teardown() ends it)

    @property
    def main(self) -> bool:
        return self.rank == 0

    @property
    def distributed(self) -> bool:
        return self.world > 1


def _env_int(name: str, default: int) -> int:
    raw = os.environ.get(name)
    if raw is None or raw == "":
        return default
    try:
        return int(raw)
    except ValueError:
        raise TLNetError(f"environment variable {name}={raw!r} is not an integer (set by torchrun)") from None


def launched_rank() -> int:
    """This process's rank as torchrun set it (0 without torchrun): who prints."""
    return _env_int("RANK", 0) if _env_int("WORLD_SIZE", 1) > 1 else 0


def setup(device_setting: str, setting: str = "train.device") -> tuple:
    """(Context, torch.device) of this process; joins the process group when torchrun
    started several processes. A CUDA run puts rank r on cuda:LOCAL_RANK."""
    world = _env_int("WORLD_SIZE", 1)
    if world <= 1:
        return Context(), resolve_device(device_setting, setting)
    rank, local = _env_int("RANK", 0), _env_int("LOCAL_RANK", 0)
    device = resolve_device(device_setting, setting)
    if device.type == "cuda":
        count = torch.cuda.device_count()
        if local >= count:
            raise TLNetError(f"{setting}: local rank {local} has no GPU of its own (this machine has {count}); "
                             f"start at most {count} processes per node")
        device = torch.device("cuda", local)
        torch.cuda.set_device(device)
        backend = "nccl"
    elif device.type == "cpu":
        backend = "gloo"
    else:
        raise TLNetError(f"{setting}: multi-process training runs on cpu (gloo) or cuda (nccl), not {device.type}")
    owns = not dist.is_initialized()
    if owns:
        dist.init_process_group(backend, timeout=TIMEOUT)
    if dist.get_world_size() != world or dist.get_rank() != rank:
        raise TLNetError(f"process group is rank {dist.get_rank()} of {dist.get_world_size()}, but the environment "
                         f"says rank {rank} of {world}")
    return Context(rank, world, local, owns), device


def teardown(ctx: Context) -> None:
    if ctx.owns_group and dist.is_initialized():
        dist.destroy_process_group()


def barrier(ctx: Context) -> None:
    if ctx.distributed:
        if dist.get_backend() == "nccl":
            dist.barrier(device_ids=[ctx.local_rank])
        else:
            dist.barrier()


def mean(ctx: Context, values: torch.Tensor) -> torch.Tensor:
    """The mean over ranks of a tensor (a copy; the input itself on one process)."""
    if not ctx.distributed:
        return values
    out = values.detach().clone()
    dist.all_reduce(out, op=dist.ReduceOp.SUM)
    return out / ctx.world


def gather_rng(ctx: Context, device: torch.device) -> list:
    """Every rank's torch RNG state (CPU, then CUDA of its device if any) as uint8 tensors,
    in rank order (on every rank). A checkpoint keeps them so that each rank's dropout
    continues exactly on resume."""
    state = torch.get_rng_state()
    if device.type == "cuda":
        state = torch.cat([state, torch.cuda.get_rng_state(device)])
    if not ctx.distributed:
        return [state]
    comm = state.to(device) if device.type == "cuda" else state  # nccl moves CUDA tensors only
    out = [torch.empty_like(comm) for _ in range(ctx.world)]
    dist.all_gather(out, comm)
    return [t.cpu() for t in out]


def set_rng(state: torch.Tensor, device: torch.device) -> None:
    """Restore one rank's state from :func:`gather_rng`."""
    cpu = torch.get_rng_state()
    torch.set_rng_state(state[: len(cpu)].clone())
    if device.type == "cuda" and len(state) > len(cpu):  # a CPU run resumed on CUDA has no CUDA part
        torch.cuda.set_rng_state(state[len(cpu):].clone(), device)


def wrap(model: torch.nn.Module, ctx: Context):
    """The model as the training step calls it: DistributedDataParallel when distributed.

    find_unused_parameters: the early stages leave the RPN and refinement heads unused, and
    a frame without anchors leaves them unused on its rank only. No buffers to broadcast
    (BatchNorm keeps no running statistics, tlnet.model.backbone)."""
    if not ctx.distributed:
        return model
    return torch.nn.parallel.DistributedDataParallel(model, device_ids=None, find_unused_parameters=True,
                                                     broadcast_buffers=False)
