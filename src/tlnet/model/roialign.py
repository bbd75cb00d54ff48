"""torchvision's RoIAlign, with the forward's RoIs shared out over two CPU threads.

torchvision's CPU kernel loops over the RoIs on one thread, while a frame crops 10,000-20,000
anchor RoIs for the RPN: the largest cost outside the backbone (docs/results.md,
"Inference"). Where torch has two or more intra-op threads, :func:`roi_align` splits the RoIs
into two blocks and runs torchvision's own kernel on both at once (the op releases the GIL).
The output is bit for bit torchvision's (each RoI is computed alone). The backward is
torchvision's single call on all RoIs, so the gradients are torchvision's bit for bit too,
with one map-sized buffer (per-block gradients measured no faster in a training step, and
cost a map each at the paper's size).

Two blocks at most: the kernel's zero fill of its output opens an OpenMP team in the worker
thread, so more workers would multiply the threads on a many-core machine, as an earlier pool
around whole steps did (docs/experiments.md, "RoIAlign from torch ops, or over a thread
pool"); splitting each worker's calls under ATen's parallel grain size avoids the team but
lost the whole gain to call overhead (measured on the 2-core EPYC). With one thread, on
CUDA, or for few RoIs it is torchvision's op unchanged.
"""

from __future__ import annotations

import os
import threading
from concurrent.futures import ThreadPoolExecutor

import torch
from torchvision.ops import roi_align as _tv_roi_align

MIN_BLOCK = 256  # fewer RoIs than this a thread: one call (the threads' hand-off costs more)
MAX_BLOCKS = 2  # one worker thread (module docstring)

_lock = threading.Lock()
_pool = None
_pool_size = 0


def _forget_pool() -> None:
    # a forked child has the pool object (and maybe a held lock) but none of the threads
    global _lock, _pool, _pool_size
    _lock, _pool, _pool_size = threading.Lock(), None, 0


os.register_at_fork(after_in_child=_forget_pool)


def blocks(n: int, threads: int) -> list:
    """The (start, stop) row blocks of n RoIs for ``threads`` threads: as many blocks as
    threads, none under MIN_BLOCK rows (so one block for small n), sizes within one row."""
    k = max(1, min(threads, n // MIN_BLOCK))
    edges = [round(i * n / k) for i in range(k + 1)]
    return list(zip(edges[:-1], edges[1:]))


def _no_grad(fn, *args):
    # grad mode is per thread: a worker would otherwise record a graph of torchvision's own
    with torch.no_grad():
        return fn(*args)


def _run_blocks(fn, parts: list) -> list:
    """fn(*part) for every part, the first on this thread and the rest on the pool, in order."""
    global _pool, _pool_size
    if len(parts) == 1:
        return [fn(*parts[0])]
    with _lock:  # grown (never shut down) and submitted to under one lock
        if _pool is None or _pool_size < len(parts) - 1:
            _pool = ThreadPoolExecutor(len(parts) - 1, thread_name_prefix="tlnet-roialign")
            _pool_size = len(parts) - 1
        futures = [_pool.submit(_no_grad, fn, *p) for p in parts[1:]]
    first = fn(*parts[0])
    return [first] + [f.result() for f in futures]


class _BlockRoIAlign(torch.autograd.Function):
    @staticmethod
    def forward(ctx, fmap, rois, size, sampling, spans):
        ctx.save_for_backward(rois)
        ctx.meta = (fmap.shape, size, sampling)
        op = torch.ops.torchvision.roi_align
        return torch.cat(_run_blocks(lambda a, b: op(fmap, rois[a:b], 1.0, size, size, sampling, True), spans))

    @staticmethod
    def backward(ctx, grad):
        (rois,) = ctx.saved_tensors
        (n, c, h, w), size, sampling = ctx.meta
        d = torch.ops.torchvision._roi_align_backward(grad.contiguous(), rois, 1.0, size, size, n, c, h, w,
                                                      sampling, True)
        return d, None, None, None, None


def roi_align(fmap: torch.Tensor, rois: torch.Tensor, size: int, sampling: int) -> torch.Tensor:
    """(N, C, size, size) crops of (N, 5) RoIs (batch index, x1, y1, x2, y2 in map pixels) of
    the (B, C, H, W) float32 map: ``torchvision.ops.roi_align(fmap, rois, size, 1.0, sampling,
    aligned=True)``, its forward over two CPU threads (module docstring). Differentiable
    in ``fmap``."""
    spans = blocks(len(rois), min(torch.get_num_threads(), MAX_BLOCKS)) if fmap.device.type == "cpu" else [(0, len(rois))]
    if len(spans) == 1:
        return _tv_roi_align(fmap, rois, output_size=size, spatial_scale=1.0, sampling_ratio=sampling, aligned=True)
    return _BlockRoIAlign.apply(fmap, rois.contiguous(), size, sampling, spans)
