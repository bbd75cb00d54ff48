"""Procedural textures shared by every frame (built once per process, fixed seed).

Textures are tileable noise images sampled at *world* (or object-surface)
coordinates, never at pixel coordinates, so the left and right images see the same
surface pattern from their own viewpoints -- that is what makes stereo
correspondence real. Per-frame variety comes from random offsets, scales and
colours, not from new noise, which keeps a frame cheap.
"""

from __future__ import annotations

from functools import lru_cache

import numpy as np

TEX = 256  # texture side, texels (power of two: wrap-around by bit mask)
MIP_LEVELS = 5


def _pink_noise(rng, size: int, beta: float) -> np.ndarray:
    """Tileable (size, size) noise with power spectrum ~ 1/f^beta, scaled to [-1, 1]."""
    white = rng.standard_normal((size, size))
    fy = np.fft.fftfreq(size)[:, None]
    fx = np.fft.fftfreq(size)[None, :]
    freq = np.sqrt(fx ** 2 + fy ** 2)
    freq[0, 0] = 1.0
    spec = np.fft.fft2(white) / freq ** (beta / 2.0)
    spec[0, 0] = 0.0
    out = np.real(np.fft.ifft2(spec))
    out -= out.mean()
    return (out / np.abs(out).max()).astype(np.float32)


def _box_blur_wrap(img: np.ndarray, radius: int) -> np.ndarray:
    """Separable box blur with wrap-around (keeps the texture tileable)."""
    out = img
    for axis in (0, 1):
        acc = np.zeros_like(out)
        for s in range(-radius, radius + 1):
            acc += np.roll(out, s, axis=axis)
        out = acc / (2 * radius + 1)
    return out


@lru_cache(maxsize=1)
def textures() -> dict:
    """The shared textures (float32, values about [-1, 1]).

    Returns:
        dict with ``fine`` (MIP_LEVELS, TEX, TEX): high-frequency grain with blurred
        versions at the same resolution (level k ~ blur of 2^k texels, so the same
        index reads a pre-filtered value -- cheap anti-aliasing for far ground);
        ``smooth`` (TEX, TEX): low-frequency blotches; ``mid`` (TEX, TEX).
    """
    rng = np.random.default_rng(20190601)
    fine = _pink_noise(rng, TEX, 0.6)
    mips = [fine]
    for k in range(1, MIP_LEVELS):
        mips.append(_box_blur_wrap(fine, 2 ** (k - 1)))
    # keep the contrast of blurred levels comparable, as a real mip chain would not:
    # far asphalt should look smoother, but not flat grey
    mips = [m / max(np.abs(m).max(), 1e-6) * (1.0 if k == 0 else 0.85 ** k) for k, m in enumerate(mips)]
    return {
        "fine": np.stack(mips).astype(np.float32),
        "smooth": _pink_noise(rng, TEX, 3.0),
        "mid": _pink_noise(rng, TEX, 1.8),
    }


# Added before truncating to int so that coordinates down to -_BIAS texels still
# floor correctly (int conversion truncates towards zero); a multiple of TEX, so the
# pattern is unchanged.
_BIAS = float(TEX * 4096)


def _texel(u):
    return (np.asarray(u) + _BIAS).astype(np.int32) & (TEX - 1)


def sample(tex: np.ndarray, u, v) -> np.ndarray:
    """Nearest-texel lookup of a (TEX, TEX) texture at texel coordinates (u, v), wrapping."""
    return tex[_texel(v), _texel(u)]


def sample_mip(stack: np.ndarray, u, v, level) -> np.ndarray:
    """Lookup in a (L, TEX, TEX) mip stack at a per-sample integer level."""
    return stack[level, _texel(v), _texel(u)]
