"""Wall time per named part of a step, for the speed benchmarks' ``--breakdown``.

The detector wraps each part of a training step or a prediction in
``with self._part(name)`` which does nothing unless a :class:`PartTimer` is attached
(``model.timer = PartTimer(device)``). On CUDA the timer synchronises before reading
the clock, so a part is charged for its own kernels.
"""

from __future__ import annotations

import time
from collections import defaultdict
from contextlib import contextmanager

import torch


class PartTimer:
    """Accumulates seconds and call counts per part name, in first-seen order."""

    def __init__(self, device="cpu"):
        self.cuda = torch.device(device).type == "cuda"
        self.seconds = defaultdict(float)
        self.calls = defaultdict(int)

    def _sync(self):
        if self.cuda:
            torch.cuda.synchronize()

    @contextmanager
    def __call__(self, name: str):
        self._sync()
        t = time.perf_counter()
        try:
            yield
        finally:
            self._sync()
            self.seconds[name] += time.perf_counter() - t
            self.calls[name] += 1

    def reset(self) -> None:
        self.seconds.clear()
        self.calls.clear()


__all__ = ["PartTimer"]
