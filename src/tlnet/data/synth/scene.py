"""Scene description (what is where) and the random scene sampler.

A :class:`Scene` holds everything needed to render both views of a frame: the
ground plane, the background (road, kerbs, buildings, backdrop, sky, sun) and the
objects as 3D boxes ``(x, y, z, h, w, l, ry)`` (reference camera frame, bottom
centre, see :mod:`tlnet.geometry.boxes`) with their part models. Tests build scenes
by hand with :func:`make_scene`; :func:`sample_scene` draws a random one.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

import numpy as np

from ...geometry import as_boxes, iou_bev, normalize_plane, plane_y
from ...geometry.plane import DEFAULT_PLANE
from .shapes import BUILDERS, Part

# Size statistics (mean, std, clip range) of h, w, l in metres. Car from KITTI
# training labels; the others are KITTI-like.
SIZE_STATS = {
    "Car": ((1.53, 0.14, 1.25, 2.0), (1.63, 0.10, 1.4, 1.95), (3.88, 0.43, 2.9, 5.2)),
    "Van": ((2.2, 0.22, 1.8, 2.8), (1.9, 0.12, 1.65, 2.2), (5.1, 0.5, 4.2, 6.2)),
    "Pedestrian": ((1.76, 0.11, 1.45, 2.0), (0.66, 0.08, 0.5, 0.85), (0.84, 0.15, 0.5, 1.2)),
    "Cyclist": ((1.74, 0.08, 1.5, 1.95), (0.6, 0.06, 0.5, 0.75), (1.76, 0.12, 1.5, 2.0)),
}
# Mean count per frame (Poisson) and depth range (metres) per class.
COUNT_MEAN = {"Car": 5.0, "Van": 0.4, "Pedestrian": 0.7, "Cyclist": 0.3, "Misc": 0.4}
DEPTH_RANGE = {"Car": (3.0, 70.0), "Van": (3.0, 70.0), "Pedestrian": (3.0, 50.0),
               "Cyclist": (3.0, 50.0), "Misc": (3.0, 45.0)}
EMPTY_FRAME_P = 0.03  # extra frames with no objects at all (KITTI has a few)
# "v1": the original scenes (bit-for-bit what they always were); "v2": street.sample_street_scene
SCENE_STYLES = ("v1", "v2")
BEV_MARGIN = 0.3  # metres of free space kept around every footprint


@dataclass
class SceneObject:
    """One object: KITTI type, 3D box (7,) and its part model (local frame)."""

    type: str
    box: np.ndarray
    parts: list[Part]


@dataclass
class Background:
    """Everything that is not an object.

    Road along +z: centre x ``road_x``, half width ``road_half`` (lanes of
    ``lane_w``); kerbside surfaces to the walls; ``walls`` is a list of dicts, one per
    side (``x`` of the facade plane, segment ``bounds`` along z and per-segment
    ``height``, ``colour``, ``kind``, window spacing); ``far_z`` is the backdrop
    plane z = far_z. ``sun`` (3,) points towards the sun (y < 0: above).
    """

    road_x: float
    road_half: float
    lane_w: float
    asphalt: np.ndarray
    marking: np.ndarray
    kerb: list  # per side (left, right): dict(kind, colour)
    walls: list
    far_z: float
    far_colour: np.ndarray
    far_height: float
    far_amp: float
    sky_horizon: np.ndarray
    sky_zenith: np.ndarray
    clouds: float
    sun: np.ndarray
    sun_k: float
    ambient: float
    tex_offset: np.ndarray = field(default_factory=lambda: np.zeros(4))


@dataclass
class Scene:
    """A full frame description.

    Attributes:
        objects: list of :class:`SceneObject` (index = id in the id buffers).
        plane: (4,) ground plane (a, b, c, d), unit normal, b < 0.
        background: :class:`Background`.
        noise_sigma: sensor noise std (grey levels of 255).
        gains: (2,) exposure gains of the left and right cameras.
        seed: entropy for the sensor noise (a tuple of ints).
        road_break, road_grade: the road is ``plane`` up to depth ``road_break``
            (metres) and beyond it bends by ``road_grade`` (rise per metre of depth,
            > 0 uphill): a vertical curve, as real roads have. The planes file still
            holds ``plane``, fitted near the car as KITTI's planes are, so a monocular
            model that reads depth from where a car meets the road is misled beyond the
            break, while disparity is not. inf / 0: a flat road.
        plane_estimate: (4,) the plane written to ``planes/``: ``plane`` as a plane fit
            would estimate it, with a height (and optionally tilt) error
            (:func:`estimate_plane`); None: ``plane`` itself (an exact plane).
        style: scene style, one of ``SCENE_STYLES``: "v1" (the original renderer) or "v2"
            (:mod:`.street`: kerbside rows, occluders, HDR lighting, a camera response).
        occluders: v2 only: :class:`SceneObject` that are rendered (and hide objects) but
            are never labelled (poles, trees, hedges, fences); their pixels have id -1.
        camera: v2 only: the photometric camera (:func:`.photo.develop`'s parameters),
            the same for both views.
    """

    objects: list
    plane: np.ndarray
    background: Background
    noise_sigma: float = 2.0
    gains: tuple = (1.0, 1.0)
    seed: tuple = (0,)
    road_break: float = float("inf")
    road_grade: float = 0.0
    plane_estimate: np.ndarray | None = None
    style: str = "v1"
    occluders: list = field(default_factory=list)
    camera: dict | None = None

    @property
    def written_plane(self) -> np.ndarray:
        """(4,) the plane a model is given (``planes/``): the estimate, else the true near road."""
        return self.plane.copy() if self.plane_estimate is None else self.plane_estimate.copy()

    @property
    def boxes(self) -> np.ndarray:
        return as_boxes([o.box for o in self.objects]) if self.objects else np.zeros((0, 7))

    @property
    def types(self) -> list:
        return [o.type for o in self.objects]

    @property
    def far_plane(self) -> np.ndarray:
        """(4,) plane of the road beyond ``road_break``: ``plane`` tilted by ``road_grade``
        about the break line (it meets ``plane`` at z = road_break)."""
        if not np.isfinite(self.road_break) or self.road_grade == 0.0:
            return self.plane.copy()
        a, b, c, d = (float(v) for v in self.plane)
        # height above the near plane of the far road: road_grade * (z - road_break)
        return normalize_plane([a, b, c - self.road_grade, d + self.road_grade * self.road_break])

    def ground_y(self, x, z):
        """y of the road surface below (x, z) (camera frame, metres)."""
        z = np.asarray(z, dtype=np.float64)
        return np.where(z <= self.road_break, plane_y(self.plane, x, z), plane_y(self.far_plane, x, z))


def sample_size(rng, typ: str) -> tuple:
    """(h, w, l) for a class: clipped normals of SIZE_STATS; Misc is uniform clutter."""
    if typ == "Misc":
        if rng.uniform() < 0.5:  # bin / barrel
            d = rng.uniform(0.5, 0.9)
            return rng.uniform(0.8, 1.3), d, d
        return rng.uniform(0.5, 2.2), rng.uniform(0.5, 2.0), rng.uniform(0.6, 3.0)
    return tuple(float(np.clip(rng.normal(m, s), lo, hi)) for m, s, lo, hi in SIZE_STATS[typ])


def sample_plane(rng, camera_height: float = 1.65) -> np.ndarray:
    """Ground plane: camera height ``camera_height`` (KITTI's 1.65 m) +- 0.04 m, pitch/roll
    within ~1.4 / 1.1 degrees."""
    height = float(camera_height) + float(np.clip(rng.normal(0.0, 0.04), -0.1, 0.1))
    pitch = float(np.clip(rng.normal(0.0, 0.01), -0.025, 0.025))
    roll = float(np.clip(rng.normal(0.0, 0.008), -0.02, 0.02))
    n = np.array([np.tan(roll), -1.0, np.tan(pitch)])
    n /= np.linalg.norm(n)
    return normalize_plane(np.append(n, height))


def _rgb(rng, base, spread):
    # mostly a brightness change, a little hue: grey stays grey-ish
    tint = rng.uniform(-spread, spread) + rng.uniform(-spread, spread, 3) * 0.3
    return np.clip(np.asarray(base) + tint, 0.0, 1.0)


_FACADES = np.array([[0.78, 0.72, 0.62], [0.62, 0.60, 0.58], [0.58, 0.32, 0.25], [0.85, 0.84, 0.80],
                     [0.45, 0.38, 0.32], [0.70, 0.66, 0.52], [0.40, 0.44, 0.48]])


def sample_background(rng) -> Background:
    """Random street: 2-4 lanes, kerbs (pavement or grass), building rows, backdrop, sky."""
    lanes = int(rng.integers(2, 5))
    lane_w = rng.uniform(3.0, 3.7)
    road_half = lanes * lane_w / 2
    road_x = rng.uniform(-road_half + 1.5, road_half - 1.5)
    far_z = rng.uniform(120.0, 200.0)
    kerb, walls = [], []
    for side in (-1, 1):
        kind = "pavement" if rng.uniform() < 0.7 else "grass"
        col = _rgb(rng, (0.62, 0.61, 0.58), 0.06) if kind == "pavement" else _rgb(rng, (0.28, 0.40, 0.16), 0.06)
        kerb.append(dict(kind=kind, colour=col))
        if rng.uniform() < 0.85:
            x = road_x + side * (road_half + rng.uniform(2.0, 7.0))
            bounds = [-10.0]
            while bounds[-1] < far_z:
                bounds.append(bounds[-1] + rng.uniform(6.0, 28.0))
            n = len(bounds) - 1
            kinds = np.where(rng.uniform(size=n) < 0.2, 1, 0)  # 1 = hedge / fence
            height = np.where(kinds == 1, rng.uniform(1.0, 2.5, n), rng.uniform(5.0, 22.0, n))
            colour = _FACADES[rng.integers(len(_FACADES), size=n)] * rng.uniform(0.8, 1.15, (n, 1))
            hedge = np.array([0.2, 0.32, 0.12]) * rng.uniform(0.7, 1.3, (n, 1))
            colour = np.where(kinds[:, None] == 1, hedge, colour)
            walls.append(dict(side=side, x=x, bounds=np.array(bounds), height=height, kind=kinds,
                              colour=np.clip(colour, 0, 1), win_dx=rng.uniform(1.2, 2.6, n),
                              win_dy=rng.uniform(2.8, 3.5, n), win_frac=rng.uniform(0.35, 0.65, n)))
    el = rng.uniform(np.radians(20), np.radians(65))
    az = rng.uniform(-np.pi, np.pi)
    overcast = rng.uniform() < 0.25
    return Background(
        road_x=road_x, road_half=road_half, lane_w=lane_w,
        asphalt=_rgb(rng, (0.33, 0.33, 0.34), 0.05),
        marking=np.array([0.9, 0.9, 0.88]) if rng.uniform() < 0.85 else np.array([0.9, 0.8, 0.3]),
        kerb=kerb, walls=walls, far_z=far_z,
        far_colour=_rgb(rng, (0.3, 0.38, 0.25), 0.08) if rng.uniform() < 0.6 else _rgb(rng, (0.5, 0.5, 0.52), 0.08),
        far_height=rng.uniform(4.0, 25.0), far_amp=rng.uniform(1.0, 10.0),
        sky_horizon=_rgb(rng, (0.82, 0.86, 0.9), 0.05) if not overcast else _rgb(rng, (0.8, 0.8, 0.8), 0.05),
        sky_zenith=_rgb(rng, (0.35, 0.55, 0.85), 0.08) if not overcast else _rgb(rng, (0.65, 0.66, 0.68), 0.05),
        clouds=rng.uniform(0.0, 0.6),
        sun=np.array([np.cos(el) * np.sin(az), -np.sin(el), np.cos(el) * np.cos(az)]),
        sun_k=rng.uniform(0.25, 0.4) if overcast else rng.uniform(0.55, 0.85),
        ambient=rng.uniform(0.55, 0.7) if overcast else rng.uniform(0.35, 0.5),
        tex_offset=rng.uniform(0, 256, 4),
    )


def default_background() -> Background:
    """A fixed, plain background for hand-built scenes (seeded, so reproducible)."""
    return sample_background(np.random.default_rng(12345))


def make_scene(types, boxes, plane=None, background=None, seed: int = 0, noise_sigma: float = 2.0,
               place_on_plane: bool = False) -> Scene:
    """A hand-built scene (tests, demos).

    Args:
        types: N KITTI type strings (Car, Van, Pedestrian, Cyclist, Misc).
        boxes: (N, 7) boxes; with ``place_on_plane`` the y column is replaced by the
            plane height under (x, z).
        plane: (4,) ground plane, default ``DEFAULT_PLANE``.
        background: a :class:`Background`, default :func:`default_background`.
        seed: seeds the part models' styles and the sensor noise.
    """
    boxes = as_boxes(boxes).copy()
    plane = DEFAULT_PLANE.copy() if plane is None else normalize_plane(plane)
    if place_on_plane and len(boxes):
        boxes[:, 1] = plane_y(plane, boxes[:, 0], boxes[:, 2])
    # one generator per object: object i looks the same whatever else is in the scene
    objects = [SceneObject(t, b, BUILDERS[t](b[3], b[4], b[5], np.random.default_rng([seed, 7, i])))
               for i, (t, b) in enumerate(zip(types, boxes))]
    return Scene(objects, plane, background or default_background(), noise_sigma=noise_sigma,
                 seed=(seed, 99))


def _walls_x(bg: Background):
    left = [w["x"] for w in bg.walls if w["side"] < 0]
    right = [w["x"] for w in bg.walls if w["side"] > 0]
    # open sides (no building row): objects stay within 8 m of the road edge
    return (left[0] if left else bg.road_x - bg.road_half - 8.0), (right[0] if right else bg.road_x + bg.road_half + 8.0)


# KITTI-like defaults, measured on the real frames of shared/data/kitti_samples (docs/synthetic.md,
# "How far KITTI's planes are from its boxes"): bottoms of labelled boxes lie 0.095 m (std) off
# the planes file within 30 m of the car, and the spread grows with depth as a vertical curve of 0.35 %
# (std of the grade change) beyond the break would make it.
KITTI_PLANE_ERROR = 0.095  # m, std of the planes file's height error
KITTI_ROAD_GRADE = 0.0035  # std of the grade change where the road bends
PLANE_ERROR_STREAM = 7  # frame_rng(seed, index) extended by this: the estimate has its own draws


def estimate_plane(plane, rng, height_error: float, tilt_error_deg: float = 0.0) -> np.ndarray:
    """``plane`` as an estimate of it: the camera height off by N(0, height_error) metres
    and, with ``tilt_error_deg``, pitch and roll off by N(0, tilt_error_deg) degrees, each
    clipped at 3 sigma. Nothing is drawn for a zero sigma."""
    a, b, c, d = (float(v) for v in normalize_plane(plane))
    if height_error > 0:
        d += float(np.clip(rng.normal(0.0, height_error), -3 * height_error, 3 * height_error))
    if tilt_error_deg > 0:
        t = np.radians(tilt_error_deg)
        # a small rotation of the normal (about x: pitch, about z: roll), b < 0 kept
        c += -b * float(np.clip(rng.normal(0.0, t), -3 * t, 3 * t))
        a += -b * float(np.clip(rng.normal(0.0, t), -3 * t, 3 * t))
    return normalize_plane([a, b, c, d])


# where the road bends when it is not flat (``sample_scene(road_grade=...)``): metres ahead
ROAD_BREAK_RANGE = (8.0, 35.0)


def sample_scene(rng, P2, width: int, height: int, road_grade: float = 0.0, counts: dict | None = None,
                 camera_height: float = 1.65) -> Scene:
    """A random scene for the left camera ``P2`` and image size.

    Objects: Poisson counts per class (``COUNT_MEAN``, any of whose means ``counts``
    replaces: {type: mean objects per frame}), sizes from ``SIZE_STATS``,
    uniform yaw, depth uniform in ``DEPTH_RANGE``, lateral position from a column
    uniform in [-0.2 W, 1.2 W] at that depth (so some are truncated), between the
    building rows, with no footprint overlap (``BEV_MARGIN``); the bottom centre is
    on the road surface. ``road_grade`` > 0: the road bends at a depth uniform in
    ``ROAD_BREAK_RANGE`` by a grade change drawn from N(0, road_grade) clipped at
    +-2.5 sigma (:class:`Scene`); 0 keeps it flat and draws nothing, so flat datasets
    are unchanged.
    """
    P2 = np.asarray(P2, dtype=np.float64)
    f, cx, tx = P2[0, 0], P2[0, 2], P2[0, 3]
    plane = sample_plane(rng, camera_height)
    bg = sample_background(rng)
    x_lo, x_hi = _walls_x(bg)
    order = []
    if rng.uniform() >= EMPTY_FRAME_P:
        means = COUNT_MEAN if counts is None else {**COUNT_MEAN, **counts}  # COUNT_MEAN's order: same draws
        for typ, mean in means.items():
            order += [typ] * int(rng.poisson(mean))
    placed_types, placed = [], np.zeros((0, 7))
    for typ in order:
        h, w, l = sample_size(rng, typ)
        for _ in range(20):
            z = rng.uniform(*DEPTH_RANGE[typ])
            ry = rng.uniform(-np.pi, np.pi)
            half_x = 0.5 * (abs(np.cos(ry)) * l + abs(np.sin(ry)) * w)
            half_z = 0.5 * (abs(np.sin(ry)) * l + abs(np.cos(ry)) * w)
            # lateral range: image columns [-0.2 W, 1.2 W] at this depth, cut to the
            # space between the building rows, so depth stays uniform
            lo = max(((-0.2 * width - cx) * z - tx) / f, x_lo + 0.3 + half_x)
            hi = min(((1.2 * width - cx) * z - tx) / f, x_hi - 0.3 - half_x)
            if hi <= lo or z - half_z < 1.5:
                continue
            box = np.array([rng.uniform(lo, hi), 0.0, z, h, w, l, ry])
            grown = box.copy()
            grown[4:6] += 2 * BEV_MARGIN
            if len(placed) and iou_bev(grown[None], placed).max() > 0:
                continue
            placed_types.append(typ)
            placed = np.concatenate([placed, grown[None]])
            break
    boxes = placed.copy()
    boxes[:, 4:6] -= 2 * BEV_MARGIN
    road_break, grade = float("inf"), 0.0
    if road_grade > 0:
        road_break = float(rng.uniform(*ROAD_BREAK_RANGE))
        grade = float(np.clip(rng.normal(0.0, road_grade), -2.5 * road_grade, 2.5 * road_grade))
    road = Scene([], plane, bg, road_break=road_break, road_grade=grade)  # the ground, to stand objects on
    if len(boxes):
        boxes[:, 1] = road.ground_y(boxes[:, 0], boxes[:, 2])
    objects = [SceneObject(t, b, BUILDERS[t](b[3], b[4], b[5], rng)) for t, b in zip(placed_types, boxes)]
    return dataclasses.replace(road, objects=objects, noise_sigma=float(rng.uniform(1.0, 3.0)),
                               gains=(float(1 + rng.normal(0, 0.02)), float(1 + rng.normal(0, 0.02))),
                               seed=tuple(int(v) for v in rng.integers(0, 2 ** 31, 2)))
