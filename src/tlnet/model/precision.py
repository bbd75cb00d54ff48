"""Numeric precision of the network: one switch (``train.precision``) for CPU and CUDA.

``fp32`` runs everything in float32. ``bf16`` and ``fp16`` run the convolutions and the
fully connected heads under :func:`torch.autocast` on the model's device; the weights,
the optimiser state and the checkpoints stay float32 (autocast casts on the fly).

What never runs in reduced precision, and why:

* geometry (anchor pools, projections, box encodings and decoding, target assignment,
  NMS) is numpy float64 or torch float32/64 outside autocast: a bf16 depth has 8 bits
  of mantissa, 0.25 m at 40 m, coarser than the anchor stride;
* RoIAlign reads a float32 copy of the feature map (torchvision's CPU kernel has no
  bf16 path, and the RoI coordinates must not be rounded);
* the coherence score s_i is computed in float32 (a cosine over a few hundred products
  loses its small differences, which carry the depth signal, in bf16);
* losses and their reductions are float32.

Where the hardware lacks a fast path the request falls back to float32 with a one-line
notice: bf16 on a CPU without AVX-512-BF16/AMX (or on a CUDA card before Ampere), fp16 on
a CPU (fp16 is for CUDA, with a gradient scaler; see :func:`grad_scaler`).
"""

from __future__ import annotations

import contextlib
import sys

import torch

from ..config import PRECISIONS
_DTYPES = {"bf16": torch.bfloat16, "fp16": torch.float16}
_NOTICED = set()


def _cpu_has_bf16() -> bool:
    """Native bf16 arithmetic (AVX-512-BF16 or AMX). oneDNN also runs bf16 on plain AVX-512 by
    emulation, several times slower than fp32, which is not a fast path."""
    try:
        return bool(torch.backends.mkldnn.is_available()
                    and (torch.cpu._is_avx512_bf16_supported() or torch.cpu._is_amx_tile_supported()))
    except (AttributeError, RuntimeError):  # torch builds without the probes
        return False


def supported(precision: str, device) -> bool:
    """Whether ``precision`` has a fast path on ``device`` (a torch.device or its name)."""
    device = torch.device(device)
    if precision == "fp32":
        return True
    if device.type == "cuda":
        if precision == "fp16":
            return True
        try:  # native bf16 only (Ampere and later): emulated bf16 is slower than fp32
            return torch.cuda.is_bf16_supported(including_emulation=False)
        except TypeError:  # torch before 2.3 has no emulation and no such argument
            return torch.cuda.is_bf16_supported()
    if device.type == "cpu":
        return precision == "bf16" and _cpu_has_bf16()
    return False


def resolve(precision: str, device, notice: bool = True) -> str:
    """The precision that will run on ``device``: ``precision`` where it is supported,
    else ``fp32`` (with a one-line notice on stderr, once per request and device)."""
    if precision not in PRECISIONS:
        raise ValueError(f"unknown precision {precision!r} (valid: {', '.join(PRECISIONS)})")
    device = torch.device(device)
    if supported(precision, device):
        return precision
    key = (precision, device.type)
    if notice and key not in _NOTICED:
        _NOTICED.add(key)
        why = "fp16 runs on CUDA only" if precision == "fp16" and device.type == "cpu" else \
            f"this {device.type.upper()} has no fast {precision} path"
        print(f"tlnet: train.precision={precision} requested but {why}; running in fp32", file=sys.stderr)
    return "fp32"


def autocast(precision: str, device):
    """Context that runs the network in ``precision`` on ``device`` (fp32: no-op)."""
    if precision == "fp32":
        return contextlib.nullcontext()
    return torch.autocast(device_type=torch.device(device).type, dtype=_DTYPES[precision])


def grad_scaler(precision: str, device):
    """A GradScaler for fp16 on CUDA (fp16 gradients underflow without one), else None."""
    if precision == "fp16" and torch.device(device).type == "cuda":
        return torch.amp.GradScaler("cuda")
    return None


__all__ = ["PRECISIONS", "supported", "resolve", "autocast", "grad_scaler"]
