"""Stereo depth alignment: move each detected box along its left ray to the depth at which
the right image matches the left one over the box.

Beyond the paper (``model.stereo_align``, off by default; ``model.align.*`` set the search).
Why it exists: TLNet's coherence s_i is a per-channel cosine over the whole RoI, so it says *that* the two views
disagree but not *which way*, and a box 1 m too far at 20 m moves the right RoI by only
0.6 px at 832 px. The refinement head therefore learns little depth from it
(docs/results.md, "Depth probe"). The pixels themselves hold the answer: for the right depth
every surface point of the car lands in the right image where its colour is. This step
reads it off directly, with no parameters to train.

For one box ``b`` (KITTI rectified frame, :mod:`tlnet.geometry.boxes`) and a candidate
depth change ``dz``:

1. points: a ``grid`` of pixels inside the lower, inner part of the box's left 2D
   projection (``region``: fractions of its width and height; the lower part holds the
   body and wheels, the upper part windows and the background above the roof);
2. each pixel's ray from the left camera centre is intersected with the box slid along its
   centre's ray by ``dz`` (:func:`tlnet.geometry.slide_along_ray`): the pixel's 3D point if
   the box were at that depth (a ray that misses the box takes the point at the depth it
   had at ``dz = 0`` plus ``dz``);
3. the point is projected with P3 and the right image sampled there (bilinear);
4. cost(dz) = mean over points of the absolute difference of the left and right values,
   each view's mean over the points removed first (robust to an offset between the cameras'
   levels),
   truncated at ``truncate`` (an occluder or background pixel costs at most that).

The candidates are ``steps`` depths evenly spread over +-max(``range_m``, ``range_frac`` * z),
the minimum is refined by a parabola through its neighbours, and a box is moved only where
the curve has a clear minimum (``min_contrast``: the minimum at least that fraction below the
curve's median cost, and not at an end of the span; a minimum at an end is searched once
more over a span centred there). Points outside the right image at any candidate are left out.

The surface (``surface``): a car fills its box, but a person's torso and legs fill about a
third of a pedestrian box's length and width (the box holds the stride and the arms), and a
bicycle a fifth of a cyclist box's width. Rays that meet the box's faces there meet empty
space in front of the body, and the depth found is the body's surface pushed back by the
gap: +0.35 m median for true pedestrian and cyclist boxes (benchmarks/stereo_align.py
``--class``; docs/results.md, "The alignment's surface for pedestrians and cyclists"). So the rays of step 2 meet the box shrunk about its centre to
the fractions of :data:`SURFACE` (width, length; per class, in the detector), and the box
returned keeps its own size.

The heading (``yaws``): where the box's yaw is wrong, so is the depth profile of its surface,
and the depth found is biased by up to half the difference of its length and width. So the
heading can be searched too: ``yaws`` headings over 180 degrees, each at a quarter of the
depth candidates, then finer turns; a box turns only where that lowers the cost by a clear
fraction (``yaw_gain``), so a detector whose headings are right keeps them (measured:
benchmarks/stereo_align.py; docs/results.md, "Each part").

In the detector (:meth:`tlnet.model.detector.TLNet.align`, after the refinement's NMS) each
box's score then becomes a weighted geometric mean of itself and its contrast, score^(1 - w) *
contrast^w (``model.align.rescore``, w = ``model.align.rescore_weight``, 0.25), which lies
between the two: a box the right image confirms clearly at some depth keeps much of its score
(a weak one can even rise), one it cannot confirm (background, a box without texture or off
the right image) ranks lower. A higher weight ranks more by the contrast: on four demo models
0.25 scored best at AP_3D@0.3 and kept AP_2D@0.7, where 0.5 lost 2 of it (docs/results.md,
"Rescoring after the alignment"). Boxes that meet after the move (two detections of one car found at different
depths) go through a BEV NMS once more (``model.align.nms_iou``) and a vote.

Pixels: the images are the network's inputs (resized, mean-subtracted), so the projections
are scaled to input pixels with pixel centres kept: ``u_in = (u + 0.5) * sx - 0.5``, the
mapping of the resize (bilinear, half-pixel centres).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F

from ..geometry import camera_center, project_box3d_to_2d, slide_along_ray, wrap_angle


# (width, length) fractions of an object's KITTI box that its visible surface fills, by type;
# a type not named fills its box. Measured on the synthetic shapes (tlnet.data.synth.shapes:
# a walker's torso is 0.26 m of a 0.84 m box length, a bicycle's wheels 0.05 m of a 0.6 m
# width): docs/results.md, "The alignment's surface for pedestrians and cyclists"
SURFACE = {"Pedestrian": (0.3, 0.3), "Cyclist": (0.2, 1.0)}


def surface_fractions(types) -> np.ndarray:
    """(N, 2) :data:`SURFACE` fractions (width, length) of N type names (1, 1 where not named)."""
    return np.array([SURFACE.get(t, (1.0, 1.0)) for t in types], dtype=np.float64).reshape(-1, 2)


@dataclass
class AlignResult:
    """boxes: (N, 7) moved boxes; dz: (N,) depth change applied (0 where not moved);
    moved: (N,) bool; shifts: (N, S) candidate depth changes of the last search (relative to
    the box given, turned or not); cost: (N, S) their costs
    (NaN for a box without usable points); contrast: (N,) how far the cost's minimum lies
    below its median, as a fraction of the median (0 without a usable curve): how clearly
    the right image confirms the box somewhere in depth."""

    boxes: np.ndarray
    dz: np.ndarray
    moved: np.ndarray
    shifts: np.ndarray
    cost: np.ndarray
    contrast: np.ndarray


def input_projection(P: np.ndarray, image_size, input_size) -> np.ndarray:
    """(3, 4) projection into the network input of ``input_size`` (W_in, H_in) of an image of
    ``image_size`` (W, H) resized with half-pixel centres."""
    sx, sy = input_size[0] / image_size[0], input_size[1] / image_size[1]
    A = np.array([[sx, 0.0, 0.5 * sx - 0.5], [0.0, sy, 0.5 * sy - 0.5], [0.0, 0.0, 1.0]])
    return A @ np.asarray(P, dtype=np.float64)


def ray_box_depth(origin: np.ndarray, dirs: np.ndarray, boxes: np.ndarray) -> np.ndarray:
    """Ray parameter of the first hit of each ray with its box (slab method).

    origin: (3,) ray origin; dirs: (N, M, 3) directions; boxes: (N, 7) or (N, S, 7)
    broadcast against the rays as (N, S, M). Returns t with hit = origin + t * dir, shape
    (N, S, M) (or (N, M) for (N, 7) boxes); NaN where the ray misses the box or it lies
    behind the origin.
    """
    single = boxes.ndim == 2
    b = boxes[:, None] if single else boxes  # (N, S, 7)
    cos, sin = np.cos(b[..., 6]), np.sin(b[..., 6])
    # box frame: local = R_y^T (p - centre); R_y = [[c, 0, s], [0, 1, 0], [-s, 0, c]]
    def to_local(v):  # v: (N, S, M, 3) -> local (a, y, b)
        c, s = cos[..., None], sin[..., None]
        return np.stack([c * v[..., 0] - s * v[..., 2], v[..., 1], s * v[..., 0] + c * v[..., 2]], axis=-1)

    p = to_local(np.broadcast_to(origin - b[..., None, :3], b.shape[:2] + (1, 3)))  # (N, S, 1, 3)
    d = to_local(np.broadcast_to(dirs[:, None], (b.shape[0], b.shape[1]) + dirs.shape[1:]))  # (N, S, M, 3)
    h, w, l = b[..., 3], b[..., 4], b[..., 5]
    lo = np.stack([-l / 2, -h, -w / 2], axis=-1)[..., None, :]
    hi = np.stack([l / 2, np.zeros_like(h), w / 2], axis=-1)[..., None, :]
    with np.errstate(divide="ignore", invalid="ignore"):
        t1, t2 = (lo - p) / d, (hi - p) / d
    # a direction component of 0 gives +-inf (or NaN inside the slab: 0/0): inside -> no limit
    inside = (p >= lo) & (p <= hi)
    tmin = np.where(np.isnan(t1) | np.isnan(t2), np.where(inside, -np.inf, np.inf), np.minimum(t1, t2))
    tmax = np.where(np.isnan(t1) | np.isnan(t2), np.where(inside, np.inf, -np.inf), np.maximum(t1, t2))
    near, far = tmin.max(axis=-1), tmax.min(axis=-1)
    t = np.where((near <= far) & (near > 0), near, np.nan)
    return t[:, 0] if single else t


def _sample(image: torch.Tensor, uv: np.ndarray) -> torch.Tensor:
    """Bilinear values (C, *uv.shape[:-1]) of a (C, H, W) image at pixel coordinates (u, v)
    (pixel centres at integers)."""
    c, h, w = image.shape
    g = torch.as_tensor(uv.reshape(1, -1, 1, 2), dtype=torch.float32, device=image.device).clone()
    g[..., 0] = g[..., 0] * (2.0 / max(w - 1, 1)) - 1.0
    g[..., 1] = g[..., 1] * (2.0 / max(h - 1, 1)) - 1.0
    out = F.grid_sample(image[None].float(), g, mode="bilinear", padding_mode="border", align_corners=True)
    return out.reshape(c, *uv.shape[:-1])


def _costs(cands: np.ndarray, fill_dz: np.ndarray, rays: dict, right: torch.Tensor, truncate: float):
    """Photometric cost (N, S) of candidate boxes (N, S, 7) of the same N detections, and the
    (N,) number of points each detection's costs are taken over. ``fill_dz`` (N, S): the depth
    change a ray that misses a candidate takes on top of its depth on the detection itself."""
    centre, dirs, uv, hit0, z0, lv = (rays[k] for k in ("centre", "dirs", "uv", "hit0", "z0", "lv"))
    h_in, w_in = right.shape[-2:]
    t = ray_box_depth(centre, dirs, cands)  # (N, S, M)
    t_fill = (z0[:, None] + fill_dz[..., None] - centre[2]) / dirs[:, None, :, 2]
    t = np.where(np.isfinite(t), t, t_fill)
    pts = centre + t[..., None] * dirs[:, None]  # (N, S, M, 3)
    P3i = rays["P3i"]
    hom = pts @ P3i[:, :3].T + P3i[:, 3]
    with np.errstate(divide="ignore", invalid="ignore"):
        uv_r = hom[..., :2] / hom[..., 2:3]  # (N, S, M, 2)
    inside = (hom[..., 2] > 0) & (uv_r[..., 0] >= 0) & (uv_r[..., 0] <= w_in - 1) & \
        (uv_r[..., 1] >= 0) & (uv_r[..., 1] <= h_in - 1)
    # a point counts for every candidate or for none, so that the costs compare
    use = hit0 & inside.all(axis=1) & (uv[..., 0] >= 0) & (uv[..., 0] <= w_in - 1)  # (N, M)
    with torch.no_grad():
        rv = _sample(right, np.nan_to_num(uv_r))  # (C, N, S, M)
        w = torch.as_tensor(use, dtype=torch.float32, device=lv.device)  # (N, M)
        count = w.sum(1)
        denom = count.clamp_min(1.0)
        # each view's mean over the points removed: an offset between the cameras' exposures costs nothing
        lc = lv - (lv * w).sum(-1, keepdim=True) / denom[:, None]
        rc = rv - (rv * w[:, None]).sum(-1, keepdim=True) / denom[:, None, None]
        diff = (lc[:, :, None] - rc).abs().sum(0).clamp_max(truncate)  # (N, S, M)
        cost = ((diff * w[:, None]).sum(-1) / denom[:, None]).cpu().numpy().astype(np.float64)
    return cost, count.cpu().numpy()


def _best(cost: np.ndarray, shifts: np.ndarray, min_contrast: float) -> tuple:
    """(N,) best shift (parabola through the minimum and its neighbours), (N,) whether the
    curve's minimum is clear (inside the span, ``min_contrast`` below the median) and (N,) the
    contrast, of costs (N, S) over evenly spaced shifts (N, S)."""
    n, steps = cost.shape
    ok = np.isfinite(cost).all(axis=1)
    k = np.where(ok, np.argmin(np.where(ok[:, None], cost, 0.0), axis=1), 0)
    rows = np.arange(n)
    kk = np.clip(k, 1, steps - 2)
    c0, c1, c2 = cost[rows, kk - 1], cost[rows, kk], cost[rows, kk + 1]
    curv = c0 - 2 * c1 + c2
    with np.errstate(divide="ignore", invalid="ignore"):
        frac = np.where((curv > 0) & (k == kk), 0.5 * (c0 - c2) / curv, 0.0)
    step = shifts[:, 1] - shifts[:, 0]
    best = shifts[rows, k] + np.clip(np.nan_to_num(frac), -0.5, 0.5) * step
    median = np.full(n, np.nan)
    if ok.any():
        median[ok] = np.median(cost[ok], axis=1)
    with np.errstate(invalid="ignore"):
        contrast = np.where(ok, (median - cost[rows, k]) / np.maximum(median, 1e-9), 0.0)
    # a minimum at either end of the span is no minimum: the cost may fall further outside it
    # (align_depth then searches once more around that end)
    inner = (k > 0) & (k < steps - 1)
    return best, ok & inner & (contrast >= min_contrast), np.nan_to_num(contrast), ok & ~inner


class _Search:
    """What every depth search of one frame's alignment shares: the projections into the
    input pixels, the left camera's rays through a box's grid of pixels, the right image and
    the search's constants (:func:`align_depth`'s arguments)."""

    def __init__(self, left: torch.Tensor, right: torch.Tensor, P2: np.ndarray, P3: np.ndarray, image_size,
                 steps: int, grid, region, truncate: float, min_contrast: float):
        self.left, self.right, self.P2 = left, right, P2
        self.steps, self.truncate, self.min_contrast = steps, truncate, min_contrast
        self.h_in, self.w_in = left.shape[-2:]
        self.P2i = input_projection(P2, image_size, (self.w_in, self.h_in))
        self.P3i = input_projection(P3, image_size, (self.w_in, self.h_in))
        gy, gx = self.grid = grid
        self.fx = region[0] + (region[2] - region[0]) * (np.arange(gx) + 0.5) / gx
        self.fy = region[1] + (region[3] - region[1]) * (np.arange(gy) + 0.5) / gy
        self.centre = camera_center(self.P2i)  # the same centre as P2's: the resize only scales pixels
        self.Minv = np.linalg.inv(self.P2i[:, :3])
        self.enough = 0.25 * gx * gy  # fewer points on the box than this: no alignment

    def rays(self, base: np.ndarray) -> dict:
        """1-2. pixels of the lower, inner part of each (B, 7) box's left projection (input
        pixels), their rays from the left camera centre and their depths on the box."""
        n, (gy, gx) = len(base), self.grid
        b2d = project_box3d_to_2d(base, self.P2i, (self.w_in, self.h_in))[0]
        bw, bh = b2d[:, 2] - b2d[:, 0], b2d[:, 3] - b2d[:, 1]
        u = b2d[:, 0, None, None] + bw[:, None, None] * self.fx[None, None, :]
        v = b2d[:, 1, None, None] + bh[:, None, None] * self.fy[None, :, None]
        u, v = np.broadcast_arrays(u, v)
        uv = np.stack([u, v], axis=-1).reshape(n, gy * gx, 2)  # (N, M, 2)
        dirs = np.concatenate([uv, np.ones(uv.shape[:2] + (1,))], axis=-1) @ self.Minv.T
        t0 = ray_box_depth(self.centre, dirs, base)  # (N, M)
        return {"centre": self.centre, "dirs": dirs, "uv": uv, "hit0": np.isfinite(t0),
                "z0": self.centre[2] + t0 * dirs[..., 2], "P3i": self.P3i, "lv": _sample(self.left, np.nan_to_num(uv))}

    def curve(self, base: np.ndarray, sh: np.ndarray) -> tuple:
        """3-4. costs (B, S) of (B, 7) boxes slid by shifts (B, S), NaN where too few points
        count, and :func:`_best` of them."""
        slid = slide_along_ray(np.repeat(base, self.steps, axis=0), self.P2, sh.reshape(-1))
        cost, count = _costs(slid.reshape(len(base), self.steps, 7), sh, self.rays(base), self.right, self.truncate)
        cost[count < self.enough] = np.nan
        return (cost, *_best(cost, sh, self.min_contrast))

    def depth(self, base: np.ndarray, sh: np.ndarray) -> tuple:
        """5. (dz, clear, cost, contrast, shifts searched) of (B, 7) boxes over shifts (B, S)."""
        cost, best, clear, contrast, edge = self.curve(base, sh)
        # a minimum at an end of the span: once more over a span centred on that end
        e = np.flatnonzero(edge)
        if len(e):
            centre_dz = sh[e, 0] + (sh[e, -1] - sh[e, 0]) * (np.argmin(cost[e], axis=1) > 0)
            sh2 = sh[e] + centre_dz[:, None]
            cost2, best2, clear2, contrast2, _ = self.curve(base[e], sh2)
            best[e], clear[e], contrast[e], cost[e] = best2, clear2, contrast2, cost2
            sh = sh.copy()
            sh[e] = sh2
        return np.where(clear, best, 0.0), clear, cost, contrast, sh


def _heading_rounds(yaws: int, yaw_gain: float, coarse: np.ndarray) -> list:
    """The heading search's rounds, (turns, depth candidates or None, gain asked): a coarse
    round over 180 degrees (every heading at the ``coarse`` (N, S') depths: a wrong heading
    biases the depth found with it), then two finer ones around the heading kept, which gain
    less than a coarse turn and are asked a quarter of ``yaw_gain``."""
    if yaws <= 0:
        return []
    step = np.pi / yaws
    return [(np.arange(yaws) * step, coarse, yaw_gain), (np.array([0.0, -1, 1, -0.5, 0.5]) * step, None, yaw_gain / 4),
            (np.array([0.0, -0.25, 0.25]) * step, None, yaw_gain / 4)]


def _best_turns(search: _Search, boxes, dz, moved, rays, turns, depths, gain) -> tuple:
    """One heading round: each of the (N, 7) boxes (at its depth change dz where ``moved``)
    tried at each of ``turns``, on the pixels of the ``rays`` of the box as it was given.
    Returns (N,) whether a turn lowers the cost by ``gain``, (N,) the index of the best turn."""
    n = len(boxes)
    at = boxes.copy()
    at[moved] = slide_along_ray(boxes[moved], search.P2, dz[moved])
    base = boxes if depths is not None else at
    d = depths if depths is not None else np.zeros((n, 1))
    fill = d if depths is not None else dz[:, None]
    k = d.shape[1]
    cands = np.repeat(base[:, None], len(turns), axis=1)
    cands[..., 6] += turns[None]
    cands = slide_along_ray(np.repeat(cands.reshape(-1, 7), k, axis=0), search.P2,
                            np.tile(np.repeat(d, len(turns), axis=0), (1, 1)).reshape(-1))
    cands = cands.reshape(n, len(turns) * k, 7)
    ycost, count = _costs(cands, np.repeat(fill, len(turns), axis=0).reshape(n, len(turns) * k), rays,
                          search.right, search.truncate)
    ycost = ycost.reshape(n, len(turns), k).min(axis=2)  # each heading at its best depth
    ok = np.isfinite(ycost).all(axis=1) & (count >= search.enough)
    j = np.argmin(np.where(ok[:, None], ycost, np.inf), axis=1)
    return ok & (ycost[np.arange(n), j] <= (1.0 - gain) * ycost[:, 0]), j


def align_depth(boxes: np.ndarray, left: torch.Tensor, right: torch.Tensor, P2: np.ndarray, P3: np.ndarray,
                image_size, range_m: float = 2.0, range_frac: float = 0.1, steps: int = 41, grid=(8, 16),
                region=(0.15, 0.5, 0.85, 0.95), truncate: float = 30.0, min_contrast: float = 0.05,
                yaws: int = 0, yaw_gain: float = 0.03, surface=None) -> AlignResult:
    """Stereo depth alignment of (N, 7) boxes (module docstring).

    left, right: (C, H_in, W_in) images of one frame (the network inputs); P2, P3: (3, 4)
    projections in original pixels of an image of ``image_size`` (W, H).

    ``yaws > 0``: after the depth search, ``yaws`` headings evenly over 180 degrees (a box
    looks the same turned by 180) are tried at the depth found; a box takes the best one where
    it lowers the cost by at least ``yaw_gain`` (a fraction), and its depth is searched again
    with that heading; then twice more with turns of one and a half step, and of a quarter
    step (each asking a quarter of ``yaw_gain``). The coarse round tries each heading at a
    quarter of the depth candidates (a wrong heading biases the depth found with it). The
    returned cost and shifts are those of the last depth search.

    ``surface``: (N, 2) fractions of each box's width and length that the rays meet (module
    docstring; :func:`surface_fractions`); None: the whole box.
    """
    boxes = np.array(boxes, dtype=np.float64).reshape(-1, 7)  # a copy: rows are replaced below
    size = boxes[:, 3:6].copy()
    if surface is not None:  # searched as the shrunk box; returned with its own size (at the end)
        boxes[:, 4:6] *= np.asarray(surface, dtype=np.float64).reshape(-1, 2)
    n = len(boxes)
    # never nearer than 30 % of the box's distance to the camera plane: a near car's nearest
    # candidates would throw its points out of the right image (and the box onto the camera)
    reach = np.minimum(np.maximum(range_m, range_frac * boxes[:, 2]), 0.3 * np.maximum(boxes[:, 2], 0.0)) \
        if n else np.zeros(0)
    shifts = np.linspace(-1.0, 1.0, steps)[None] * reach[:, None]  # (N, S)
    if n == 0:
        return AlignResult(boxes.copy(), np.zeros(0), np.zeros(0, bool), shifts, np.zeros((0, steps)), np.zeros(0))
    search = _Search(left, right, P2, P3, image_size, steps, grid, region, truncate, min_contrast)
    # 3-5. the depth with the lowest cost, where the minimum is clear
    dz, moved, cost, contrast, searched = search.depth(boxes, shifts)
    # headings, searched jointly with the depth; always on the pixels of the detection as given
    rays = search.rays(boxes)
    coarse = np.linspace(-1.0, 1.0, 2 * (steps // 8) + 1)[None] * reach[:, None]  # (N, S'), S' odd: dz = 0 in it
    for turns, depths, gain in _heading_rounds(yaws, yaw_gain, coarse):  # turn 0 first: the box as it is
        turn, j = _best_turns(search, boxes, dz, moved, rays, turns, depths, gain)
        if not turn.any():
            continue
        # the depth again, for the turned boxes only; a new heading stays only with a clear depth
        idx = np.flatnonzero(turn)
        turned = boxes[idx].copy()
        turned[:, 6] = wrap_angle(turned[:, 6] + turns[j[idx]])
        dz2, clear2, cost2, contrast2, searched2 = search.depth(turned, shifts[idx])
        idx, turned = idx[clear2], turned[clear2]
        boxes[idx], dz[idx], moved[idx], cost[idx], contrast[idx] = turned, dz2[clear2], True, cost2[clear2], \
            contrast2[clear2]
        searched[idx] = searched2[clear2]
    out = boxes.copy()
    if moved.any():
        out[moved] = slide_along_ray(boxes[moved], P2, dz[moved])
    out[:, 3:6] = size
    return AlignResult(out, dz, moved, searched, cost, contrast)
