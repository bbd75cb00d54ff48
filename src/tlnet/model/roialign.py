"""torchvision's RoIAlign, with the RoIs shared out over torch's CPU threads.

torchvision's CPU kernel (forward and backward) loops over the RoIs on one thread, while a
frame crops 10,000-20,000 anchor RoIs for the RPN: the largest cost outside the backbone
(docs/results.md, "Inference"). :func:`roi_align` splits the RoIs into one block per intra-op
thread (``torch.get_num_threads()``) and runs torchvision's own kernel on each block at once;
the op releases the GIL. The forward output is bit for bit torchvision's (each RoI is
computed alone); the backward sums the blocks' map gradients, so it differs from
torchvision's by float32 rounding only.

With one thread, on CUDA, or for few RoIs it is torchvision's op unchanged. The worker
threads run nothing but that kernel, which uses no OpenMP of its own, so they start no
thread teams that compete with the main thread (the failure of an earlier thread pool
around whole steps: docs/experiments.md, "RoIAlign from torch ops, or over a thread pool").
"""

from __future__ import annotations

import os
import threading
from concurrent.futures import ThreadPoolExecutor

import torch
from torchvision.ops import roi_align as _tv_roi_align

MIN_BLOCK = 256  # fewer RoIs than this a thread: one call (the threads' hand-off costs more)

_lock = threading.Lock()
_pool = None
_pool_size = 0


def _forget_pool() -> None:
    # a forked child has the pool object but none of its threads: it starts its own
    global _pool, _pool_size
    _pool, _pool_size = None, 0


os.register_at_fork(after_in_child=_forget_pool)


def _executor(workers: int) -> ThreadPoolExecutor:
    global _pool, _pool_size
    with _lock:
        if _pool is None or _pool_size < workers:
            if _pool is not None:
                _pool.shutdown(wait=False)
            _pool = ThreadPoolExecutor(workers, thread_name_prefix="tlnet-roialign")
            _pool_size = workers
        return _pool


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
    if len(parts) == 1:
        return [fn(*parts[0])]
    futures = [_executor(len(parts) - 1).submit(_no_grad, fn, *p) for p in parts[1:]]
    first = fn(*parts[0])
    return [first] + [f.result() for f in futures]


class _BlockRoIAlign(torch.autograd.Function):
    @staticmethod
    def forward(ctx, fmap, rois, size, sampling, spans):
        ctx.save_for_backward(rois)
        ctx.meta = (fmap.shape, size, sampling, spans)
        op = torch.ops.torchvision.roi_align
        outs = _run_blocks(lambda a, b: op(fmap, rois[a:b], 1.0, size, size, sampling, True), spans)
        return torch.cat(outs)

    @staticmethod
    def backward(ctx, grad):
        (rois,) = ctx.saved_tensors
        (n, c, h, w), size, sampling, spans = ctx.meta
        grad = grad.contiguous()
        op = torch.ops.torchvision._roi_align_backward
        parts = _run_blocks(lambda a, b: op(grad[a:b], rois[a:b], 1.0, size, size, n, c, h, w, sampling, True), spans)
        total = parts[0]
        for p in parts[1:]:
            total = total + p
        return total, None, None, None, None


def roi_align(fmap: torch.Tensor, rois: torch.Tensor, size: int, sampling: int) -> torch.Tensor:
    """(N, C, size, size) crops of (N, 5) RoIs (batch index, x1, y1, x2, y2 in map pixels) of
    the (B, C, H, W) float32 map: ``torchvision.ops.roi_align(fmap, rois, size, 1.0, sampling,
    aligned=True)``, over torch's CPU threads (module docstring). Differentiable in ``fmap``."""
    spans = blocks(len(rois), torch.get_num_threads()) if fmap.device.type == "cpu" else [(0, len(rois))]
    if len(spans) == 1:
        return _tv_roi_align(fmap, rois, output_size=size, spatial_scale=1.0, sampling_ratio=sampling, aligned=True)
    return _BlockRoIAlign.apply(fmap, rois.contiguous(), size, sampling, spans)
