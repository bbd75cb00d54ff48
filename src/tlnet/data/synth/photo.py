"""The v2 camera: from scene radiance to the 8-bit image a real camera would write.

v1 treats the renderer's colours as display values (times 255, plus noise). Real cameras
(KITTI's Point Grey Flea2) see *radiance*, which spans far more than 8 bits in a sunny
street: this module exposes it, blurs it (optics, focus), adds sensor noise, clips it at
full well (bright skies and white walls become 255, as 13 % of KITTI's pixels are) and maps
it through a response curve (gamma and an S-curve).

The same parameters (:func:`.street.sample_camera`) develop both views of a frame; only
the per-camera gain (``Scene.gains``) and the noise stream differ, as between two real
cameras of a rig, so the pair stays photometrically consistent for stereo matching.
"""

from __future__ import annotations

import numpy as np

LUT_SIZE = 4096  # linear input levels of the response table (12 bits, as the sensor's ADC)
_R2_CACHE: dict = {}


def response_lut(gamma: float, contrast: float) -> np.ndarray:
    """(LUT_SIZE,) uint8 response: linear [0, 1] -> ``v ** (1 / gamma)`` blended by
    ``contrast`` (0..1) with its smoothstep (an S-curve: deeper shadows, a soft shoulder)."""
    v = np.linspace(0.0, 1.0, LUT_SIZE)
    y = v ** (1.0 / gamma)
    y = (1.0 - contrast) * y + contrast * (y * y * (3.0 - 2.0 * y))
    return np.clip(np.floor(y * 255.0 + 0.5), 0, 255).astype(np.uint8)


def _radius2(height: int, width: int) -> np.ndarray:
    """(H, W, 1) float32 squared distance from the image centre over the squared half diagonal."""
    key = (height, width)
    if key not in _R2_CACHE:
        if len(_R2_CACHE) > 8:
            _R2_CACHE.clear()
        v = (np.arange(height, dtype=np.float64) - (height - 1) / 2) ** 2
        u = (np.arange(width, dtype=np.float64) - (width - 1) / 2) ** 2
        r2 = (v[:, None] + u[None]) / ((height / 2) ** 2 + (width / 2) ** 2)
        _R2_CACHE[key] = r2.astype(np.float32)[..., None]
    return _R2_CACHE[key]


def _scratch(shape) -> np.ndarray:
    """A reusable float32 buffer of ``shape`` (frames of one size reuse it: fresh 5 MB arrays
    cost page faults on every view)."""
    key = ("scratch",) + tuple(shape)
    if key not in _R2_CACHE:
        _R2_CACHE[key] = np.empty(shape, dtype=np.float32)
    return _R2_CACHE[key]


def blur3(img: np.ndarray, a: float) -> np.ndarray:
    """Blur (H, W, C) float32 ``img`` in place by the separable kernel [a, 1 - 2a, a] (a <= 1/3;
    edges repeat the border pixel): a lens's point spread, ~0.2-0.6 px. Returns ``img``."""
    if a <= 0:
        return img
    a32, c32 = np.float32(a), np.float32(1.0 - 2.0 * a)
    s = _scratch(img.shape)
    for axis in (1, 0):
        x, t = np.moveaxis(img, axis, 0), np.moveaxis(s, axis, 0)
        np.add(x[:-2], x[2:], out=t[1:-1])  # the two neighbours' sum
        np.add(x[0], x[1], out=t[0])
        np.add(x[-1], x[-2], out=t[-1])
        t *= a32
        x *= c32
        x += t
    return img


def develop(radiance: np.ndarray, camera: dict, gain: float, noise: np.ndarray, height: int,
            width: int) -> np.ndarray:
    """The 8-bit image of a view.

    Args:
        radiance: (H*W, 3) float32 linear scene radiance (the renderer's colours); used as
            the working buffer (overwritten).
        camera: :func:`.street.sample_camera`'s dict (exposure, gamma, contrast, saturation,
            white (3,), blur, read, shot, vignette).
        gain: this camera's exposure gain (``Scene.gains[view]``).
        noise: (H*W*3,) float32 unit Gaussian noise (this view's stream).

    Returns:
        (H, W, 3) uint8.
    """
    x = radiance.reshape(height, width, 3)
    x *= np.asarray(camera["white"], dtype=np.float32) * np.float32(camera["exposure"] * gain)
    if camera["vignette"] > 0:
        x *= np.float32(1.0) - np.float32(camera["vignette"]) * _radius2(height, width)
    blur3(x, float(camera["blur"]))
    # the colour matrix of the camera's processing: chroma pushed away from luminance
    lum = x[..., 0:1] * np.float32(0.299)
    lum += x[..., 1:2] * np.float32(0.587)
    lum += x[..., 2:3] * np.float32(0.114)
    x -= lum
    x *= np.float32(camera["saturation"])
    x += lum
    flat = x.reshape(-1)
    np.maximum(flat, 0.0, out=flat)
    # read noise plus photon (shot) noise, whose variance grows with the signal
    sigma = _scratch(flat.shape)
    np.multiply(flat, np.float32(camera["shot"]), out=sigma)
    sigma += np.float32(camera["read"] ** 2)
    np.sqrt(sigma, out=sigma)
    sigma *= noise
    flat += sigma
    np.clip(flat, 0.0, 1.0, out=flat)  # full well: highlights clip here, before the curve
    flat *= np.float32(LUT_SIZE - 1)
    flat += np.float32(0.5)
    lut = response_lut(float(camera["gamma"]), float(camera["contrast"]))
    return lut.take(flat.astype(np.int32)).reshape(height, width, 3)
