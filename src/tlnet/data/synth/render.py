"""Ray casting of a :class:`~tlnet.data.synth.scene.Scene` from one camera (numpy, CPU).

Each view is rendered from its *own* optical centre (``camera.camera_center``), so
the right image has true parallax: nothing is shifted in image space.

Cost structure (why it is fast enough for thousands of frames on 2 cores):

* the ray direction of every pixel depends only on the intrinsics, shared by both
  cameras, and is computed once per process (``_rays``);
* ground, facades and backdrop are planes, intersected analytically for the whole
  image in a few vectorised float32 passes; the nearest positive hit wins;
* every object part is a convex polyhedron, ray-cast (slab method over its
  half-spaces, float64) only for the pixels inside the 2D box of its projection,
  with a z-buffer against the background and other parts.

Outputs per view: RGB, object-id buffer (-1 = background), depth buffer and, per
object, the number of pixels it covers when rendered alone (inside the image) --
the denominator of the visible fraction used for KITTI's ``occluded`` field.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ...geometry import project_box3d_to_2d
from .camera import camera_center, pixel_rays
from .scene import Scene
from .shapes import CUTOUTS, MATERIALS
from .shapes_v2 import intersect_quadric
from .textures import MIP_LEVELS, sample, sample_mip, textures

_RAY_CACHE: dict = {}


def _rays(P, width, height):
    """(3, H, W) pixel ray directions (float32, float64) for the intrinsics of P (cached)."""
    K = np.asarray(P, dtype=np.float64)[:, :3]
    key = (K.tobytes(), width, height)
    if key not in _RAY_CACHE:
        if len(_RAY_CACHE) > 8:
            _RAY_CACHE.clear()
        d = pixel_rays(np.concatenate([K, np.zeros((3, 1))], axis=1), width, height)
        d = np.ascontiguousarray(d.transpose(2, 0, 1))
        _RAY_CACHE[key] = (d.astype(np.float32), d)
    return _RAY_CACHE[key]


@dataclass
class View:
    """One rendered camera view.

    Attributes:
        image: (H, W, 3) uint8 RGB.
        ids: (H, W) int16 index into ``scene.objects`` of the object seen at each
            pixel, -1 for background.
        depth: (H, W) float32 depth z (metres) of the surface seen (inf for sky).
        coverage: (N,) int64 pixels each object covers when rendered alone.
    """

    image: np.ndarray
    ids: np.ndarray
    depth: np.ndarray
    coverage: np.ndarray


def _rot(ry):
    c, s = np.cos(ry), np.sin(ry)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def _lambert(normals, bg):
    """Shading factor (P,) for world normals (P, 3): ambient (sky from above) + sun."""
    # explicit sums rather than BLAS: bit-identical whatever the thread count
    sx, sy, sz = (float(v) for v in bg.sun)
    sun = np.maximum(normals[:, 0] * sx + normals[:, 1] * sy + normals[:, 2] * sz, 0.0)
    sky = 0.75 + 0.25 * np.clip(-normals[:, 1], -1.0, 1.0)
    return bg.ambient * sky + bg.sun_k * sun


# ----------------------------------------------------------------------- background

def _ground_albedo(gx, gz, lod, bg):
    """Albedo (P, 3) of ground points (gx, gz): asphalt, lane markings, kerbs, grass."""
    tex = textures()
    off = [float(v) for v in bg.tex_offset]  # python floats: keep float32 arrays float32
    fine = sample_mip(tex["fine"], gx * 20.0 + off[0], gz * 20.0 + off[1], lod)
    blotch = sample(tex["smooth"], gx * 1.5 + off[2], gz * 1.5 + off[3])
    dx = gx - bg.road_x
    on_road = np.abs(dx) < bg.road_half
    col = np.empty(gx.shape + (3,), dtype=np.float32)
    shade = (1.0 + 0.22 * fine + 0.12 * blotch)[:, None]
    col[:] = bg.asphalt
    # lane boundaries: dashed inside, solid near the edges
    lane = (dx + bg.road_half) / bg.lane_w
    near = np.abs(lane - np.round(lane)) * bg.lane_w
    inner = (np.round(lane) > 0) & (np.round(lane) * bg.lane_w < 2 * bg.road_half - 0.1)
    dash = ((gz + off[0]) % 12.0) < 4.5
    mark = on_road & inner & (near < 0.07) & dash
    edge = on_road & (np.abs(np.abs(dx) - (bg.road_half - 0.3)) < 0.07)
    col[mark | edge] = bg.marking
    for side, kerb in zip((-1, 1), bg.kerb):
        m = ~on_road & (np.sign(dx) == side)
        if not m.any():
            continue
        col[m] = kerb["colour"]
        if kerb["kind"] == "pavement":
            tiles = (((gx[m] + off[1]) % 0.6) < 0.03) | (((gz[m] + off[2]) % 0.6) < 0.03)
            kerbstone = np.abs(np.abs(dx[m]) - bg.road_half) < 0.18
            c = col[m]
            c[tiles] *= 0.75
            c[kerbstone] = (0.75, 0.75, 0.73)
            col[m] = c
        else:
            shade[m] = (1.0 + 0.35 * fine[m] + 0.3 * blotch[m])[:, None]
    return col * shade


def _wall_albedo(wall, y_h, z, bg):
    """Albedo (P, 3) of facade points at height y_h above the road and depth z."""
    tex = textures()
    wall = {k: (v.astype(np.float32) if isinstance(v, np.ndarray) and v.dtype == np.float64 else v)
            for k, v in wall.items()}
    seg = np.clip(np.searchsorted(wall["bounds"], z) - 1, 0, len(wall["height"]) - 1)
    col = wall["colour"][seg]
    g = sample(tex["mid"], z * 6.0 + float(bg.tex_offset[1]), y_h * 6.0 + float(bg.tex_offset[2]))
    hedge = wall["kind"][seg] == 1
    u = (z - wall["bounds"][seg]) / wall["win_dx"][seg]
    v = y_h / wall["win_dy"][seg]
    fu, fv = u % 1.0, v % 1.0
    win = ~hedge & (np.abs(fu - 0.5) < wall["win_frac"][seg] / 2) & (fv > 0.35) & (fv < 0.8) & (v > 1.0)
    win &= y_h < wall["height"][seg] - 0.8
    shade = 1.0 + np.where(hedge, 0.45, 0.08) * g
    col = col * shade[:, None]
    glass = np.array([0.16, 0.18, 0.22], dtype=np.float32) * (1.0 + 0.5 * fv[win, None])
    col[win] = glass * (1.0 + 0.3 * g[win, None])
    # a dark band at street level (doors, shop fronts) and a cornice at the top
    col[~hedge & (y_h < 0.3)] *= 0.5
    col[~hedge & (y_h > wall["height"][seg] - 0.4)] *= 0.7
    return col


def _plane_hit(plane, C, dx, dy, dz):
    """(n . d, ray parameter t) (P,) float32 of each pixel ray from C to a ground plane
    (a, b, c, d), t = inf where the ray does not go down to it."""
    a, b, c, dp = (float(v) for v in plane)  # python floats keep float32 arrays float32
    cam_h = a * float(C[0]) + b * float(C[1]) + c * float(C[2]) + dp  # height of the camera above it
    nd = a * dx + b * dy + c * dz
    with np.errstate(divide="ignore", invalid="ignore"):
        t = np.where(nd < -1e-6, np.float32(-cam_h) / nd, np.float32(np.inf)).astype(np.float32)
    return nd, t


def _py_floats(values) -> tuple:
    """The values as python floats: in arithmetic with float32 arrays they keep the arrays float32."""
    return tuple(float(v) for v in values)


def _render_background(scene: Scene, C, d, height, width):
    """Nearest background surface per pixel.

    Surfaces are tested in turn against the nearest hit so far, each only on the
    pixels where it can still win (facades only where the ray meets them before the
    road, the backdrop only where nothing nearer was hit), which keeps the work per
    surface proportional to what it shows.

    Args:
        C: (3,) optical centre of the camera.
        d: (3, H, W) float32 pixel ray directions (``_rays``).

    Returns:
        colour (H*W, 3) float32 (lit), depth (H*W,) float32 ray parameter t (= z),
        and ground hit (gx, gz) (H*W,) arrays (NaN off the ground) for shadows.
    """
    bg = scene.background
    dx, dy, dz = (arr.ravel() for arr in d)
    n_pix = dx.size
    nd, t = _road_hit(scene, C, dx, dy, dz)
    # which surface each pixel sees: -1 sky, 0 ground, k = 1.. facade k, far_k the backdrop
    which = np.zeros(n_pix, dtype=np.int8)
    which[~np.isfinite(t)] = -1
    _hit_walls(scene, C, dx, dy, dz, t, which)
    far_k = len(bg.walls) + 1
    _hit_backdrop(scene, C, dx, dy, dz, t, which, far_k)
    colour = np.empty((n_pix, 3), dtype=np.float32)
    gx = np.full(n_pix, np.nan, dtype=np.float32)
    gz = np.full(n_pix, np.nan, dtype=np.float32)
    _shade_sky(bg, dx, dy, dz, which, colour)
    _shade_ground(scene, C, d, dx, dy, dz, t, nd, which, colour, gx, gz)
    _shade_walls(scene, C, dy, dz, t, which, colour)
    _shade_backdrop(scene, C, dx, dy, t, which, far_k, colour)
    return colour, t, gx, gz


def _road_hit(scene: Scene, C, dx, dy, dz):
    """(n . d, ray parameter t) (P,) float32 of each pixel ray (dx, dy, dz) (P,) to the
    road, t = inf where the ray does not meet it."""
    nd, t = _plane_hit(scene.plane, C, dx, dy, dz)
    if np.isfinite(scene.road_break) and scene.road_grade != 0.0:
        # a bent road: the near plane's hit counts up to the break, the far plane's beyond
        # it (the camera is before the break, so the first crossing is the one seen)
        cz_ = float(C[2])
        nd2, t2 = _plane_hit(scene.far_plane, C, dx, dy, dz)
        zb = np.float32(scene.road_break)
        beyond = ~(cz_ + t * dz <= zb)  # also where the near plane is never hit
        far_ok = beyond & (cz_ + t2 * dz > zb)
        t = np.where(beyond, np.where(far_ok, t2, np.float32(np.inf)), t).astype(np.float32)
        nd = np.where(beyond, nd2, nd).astype(np.float32)  # texel footprint below
    return nd, t


def _hit_walls(scene: Scene, C, dx, dy, dz, t, which) -> None:
    """Let each facade take the pixels whose ray meets it before their hit so far: updates
    ``t`` (P,) float32 and ``which`` (P,) int8 (facade k = 1, 2, ...) in place."""
    bg = scene.background
    a, b, c, dp = _py_floats(scene.plane)
    cx_, cy_, cz_ = _py_floats(C)
    for k, wall in enumerate(bg.walls, start=1):
        xw = float(wall["x"])
        side = dx < 0 if xw < cx_ else dx > 0
        cand = np.nonzero(side)[0]
        tw = (np.float32(xw - cx_) / dx[cand])
        keep = tw < t[cand]
        cand, tw = cand[keep], tw[keep]
        yw, zw = cy_ + tw * dy[cand], cz_ + tw * dz[cand]
        hw = a * xw + b * yw + c * zw + dp  # height above the road (unit normal, b < 0)
        seg = np.clip(np.searchsorted(wall["bounds"], zw) - 1, 0, len(wall["height"]) - 1)
        ok = (hw < wall["height"][seg]) & (zw < wall["bounds"][-1]) & (zw > wall["bounds"][0])
        cand = cand[ok]
        t[cand] = tw[ok]
        which[cand] = k


def _hit_backdrop(scene: Scene, C, dx, dy, dz, t, which, far_k: int) -> None:
    """Let the backdrop (hills, tree line at ``far_z``) take the pixels where it is nearer
    than their hit so far and below its skyline: updates ``t`` and ``which`` (P,) in place."""
    bg = scene.background
    a, b, c, dp = _py_floats(scene.plane)
    cx_, cy_, cz_ = _py_floats(C)
    t_far = np.float32(bg.far_z - cz_)  # d_z = 1 for every pixel of KITTI-like cameras
    cand = np.nonzero(t > t_far / dz)[0]
    tf = t_far / dz[cand]
    xf, yf = cx_ + tf * dx[cand], cy_ + tf * dy[cand]
    hf = a * xf + b * yf + c * bg.far_z + dp  # height above the road
    sil = _skyline(bg, xf)
    ok = hf < sil
    cand = cand[ok]
    t[cand] = tf[ok]
    which[cand] = far_k


def _shade_sky(bg, dx, dy, dz, which, colour) -> None:
    """Fill ``colour`` (P, 3) where ``which`` (P,) is -1: gradient by elevation, clouds
    by direction (no parallax: the sky is at infinity)."""
    m = np.nonzero(which == -1)[0]
    if not len(m):
        return
    off = _py_floats(bg.tex_offset)
    elev = np.clip(-dy[m] / np.sqrt(dx[m] ** 2 + dy[m] ** 2 + dz[m] ** 2), 0.0, 1.0)
    k = np.clip(elev * 2.5, 0.0, 1.0)[:, None]
    sky = bg.sky_horizon.astype(np.float32) * (1 - k) + bg.sky_zenith.astype(np.float32) * k
    cl = sample(textures()["smooth"], dx[m] / dz[m] * 60.0 + off[3], dy[m] / dz[m] * 120.0)
    cl = np.clip(cl * 1.5, 0.0, 1.0)[:, None] * np.float32(bg.clouds)
    colour[m] = sky * (1 - cl) + 0.95 * cl


def _shade_ground(scene: Scene, C, d, dx, dy, dz, t, nd, which, colour, gx, gz, albedo=None):
    """Fill ``colour`` (P, 3) and the ground hit ``gx``, ``gz`` (P,) where ``which`` is 0;
    returns those pixels' indices (None where there are none).

    Args:
        d: (3, H, W) ray grid (its spacing gives the focal length).
        t, nd: (P,) ray parameter and n . d of the road hit (``_road_hit``).
        albedo: the ground's ``(gx, gz, lod, background) -> (M, 3)`` colour; default
            :func:`_ground_albedo` (the v2 style passes its own).
    """
    m = np.nonzero(which == 0)[0]
    if not len(m):
        return None
    bg = scene.background
    a, b, c, _ = _py_floats(scene.plane)
    cx_, _, cz_ = _py_floats(C)
    tm = t[m]
    gx[m] = cx_ + tm * dx[m]
    gz[m] = cz_ + tm * dz[m]
    dn2 = dx[m] ** 2 + dy[m] ** 2 + dz[m] ** 2
    # texel footprint of a pixel on the road (grazing rays cover more) -> mip level
    foot = tm * dn2 * np.float32(20.0 / d_f(scene, d)) / np.abs(nd[m])
    lod = np.clip(np.log2(np.maximum(foot, 1.0)), 0, MIP_LEVELS - 1).astype(np.int64)
    alb = (albedo or _ground_albedo)(gx[m], gz[m], lod, bg)
    light = np.float32(_lambert(np.array([[a, b, c]]), bg)[0])
    colour[m] = alb * light
    return m


def _shade_walls(scene: Scene, C, dy, dz, t, which, colour, albedo=None) -> list:
    """Fill ``colour`` (P, 3) where ``which`` (P,) names a facade (1, 2, ...); returns each
    shaded facade's (pixel indices, normal (3,)).

    ``albedo``: the facade's ``(wall, height above the road, z, background) -> (M, 3)`` colour;
    default :func:`_wall_albedo` (the v2 style passes its own)."""
    albedo = _wall_albedo if albedo is None else albedo
    bg = scene.background
    a, b, c, dp = _py_floats(scene.plane)
    _, cy_, cz_ = _py_floats(C)
    shaded = []
    for k, wall in enumerate(bg.walls, start=1):
        m = np.nonzero(which == k)[0]
        if not len(m):
            continue
        tm = t[m]
        xw = float(wall["x"])
        yw, zw = cy_ + tm * dy[m], cz_ + tm * dz[m]
        y_h = a * xw + b * yw + c * zw + dp
        alb = albedo(wall, y_h, zw, bg)
        normal = [-float(wall["side"]), 0.0, 0.0]
        light = np.float32(_lambert(np.array([normal]), bg)[0])
        colour[m] = alb * light
        shaded.append((m, normal))
    return shaded


def _shade_backdrop(scene: Scene, C, dx, dy, t, which, far_k: int, colour) -> None:
    """Fill ``colour`` (P, 3) where ``which`` (P,) is the backdrop's ``far_k``."""
    m = np.nonzero(which == far_k)[0]
    if not len(m):
        return
    bg = scene.background
    off = _py_floats(bg.tex_offset)
    a, b, c, dp = _py_floats(scene.plane)
    cx_, cy_, _ = _py_floats(C)
    tm = t[m]
    xf, yf = cx_ + tm * dx[m], cy_ + tm * dy[m]
    g = sample(textures()["mid"], xf * 1.2 + off[2], yf * 1.2 + off[3])
    hgt = a * xf + b * yf + c * bg.far_z + dp
    fade = np.clip(hgt / (bg.far_height + bg.far_amp), 0.0, 1.0)[:, None]
    alb = bg.far_colour.astype(np.float32) * (1.0 + 0.35 * g)[:, None] * (0.7 + 0.3 * fade)
    # haze: far things take the horizon colour
    lit = np.float32(0.55 * _lambert(np.array([[0.0, 0.0, -1.0]]), bg)[0])
    colour[m] = alb * lit + (0.45 * bg.sky_horizon).astype(np.float32)


def _skyline(bg, x):
    """Height (m) of the backdrop's silhouette at x: smooth hills / tree line."""
    row = textures()["smooth"][7]
    prof = np.concatenate([row, row[:1]])
    u = (x * 0.4 + float(bg.tex_offset[0])) % len(row)
    wiggle = 0.15 * textures()["fine"][0, 3][(x * 3.0 + 1e5).astype(np.int32) & (len(row) - 1)]
    return bg.far_height + bg.far_amp * (np.interp(u, np.arange(len(prof)), prof) + wiggle)


def d_f(scene, d):
    """Focal length in pixels implied by the ray grid (1 / spacing of ray x per column)."""
    return 1.0 / float(d[0, 0, 1] - d[0, 0, 0])


def _object_shadows(scene: Scene, P, shade, gx, gz, width, height):
    """Darken ground pixels in the sun shadow and contact shadow of each object.

    The shadow of an object's box (a vertical prism) on the road is its footprint
    swept towards -sun over ``0.85 h / tan(elevation)``; a ground point is inside it
    if the segment from the point towards the sun enters the footprint (slab test
    in the object frame). Works on world points, so both views agree.
    """
    bg = scene.background
    sun = bg.sun
    up = max(-sun[1], 0.05)
    for obj in scene.objects:
        x, y, z, h, w, l, ry = obj.box
        reach = 0.85 * h / up
        sh = np.array([x - sun[0] * reach, y, z - sun[2] * reach, 0.01, w + 0.3, l + 0.3, ry])
        rect = project_box3d_to_2d(np.stack([sh, np.array([x, y, z, 0.01, w + 0.3, l + 0.3, ry])]), P,
                                   (width, height))[0]
        if not np.isfinite(rect).all():
            rect = np.array([[0, 0, width - 1, height - 1]])
        u0, v0 = int(np.floor(rect[:, 0].min())), int(np.floor(rect[:, 1].min()))
        u1, v1 = int(np.ceil(rect[:, 2].max())) + 1, int(np.ceil(rect[:, 3].max())) + 1
        if u1 <= u0 or v1 <= v0:
            continue
        sx, sz = gx[v0:v1, u0:u1], gz[v0:v1, u0:u1]
        valid = np.isfinite(sx)
        if not valid.any():
            continue
        cr, sr = np.cos(ry), np.sin(ry)
        rx, rz = sx - x, sz - z
        la = cr * rx - sr * rz  # world -> object frame (R_y transpose)
        lb = sr * rx + cr * rz
        sa = cr * sun[0] - sr * sun[2]
        sb = sr * sun[0] + cr * sun[2]
        lo, hi = np.zeros_like(la), np.full_like(la, reach)
        for pos, dirc, half in ((la, sa, 0.45 * l), (lb, sb, 0.45 * w)):
            if abs(dirc) < 1e-9:
                inside = np.abs(pos) <= half
                lo = np.where(inside, lo, np.inf)
                continue
            t0, t1 = (-half - pos) / dirc, (half - pos) / dirc
            lo = np.maximum(lo, np.minimum(t0, t1))
            hi = np.minimum(hi, np.maximum(t0, t1))
        in_shadow = valid & (lo <= hi)
        # contact shadow: ambient occlusion right under and around the body
        dist = np.maximum(np.abs(la) - l / 2, 0) + np.maximum(np.abs(lb) - w / 2, 0)
        ao = np.where(valid, 1.0 - 0.5 * np.exp(-dist / 0.25), 1.0)
        sub = shade[v0:v1, u0:u1]
        sub *= np.where(in_shadow, 1.0 - 0.55 * bg.sun_k / (bg.sun_k + bg.ambient), 1.0) * ao


# -------------------------------------------------------------------------- objects

def _part_rects(obj, P, width, height):
    """Pixel rectangles (u0, v0, u1, v1), end exclusive, of each part's projection."""
    R = _rot(obj.box[6])
    p0 = obj.box[:3]
    boxes = []
    for part in obj.parts:
        lo, hi = part.lo, part.hi
        bc = R @ np.array([(lo[0] + hi[0]) / 2, hi[1], (lo[2] + hi[2]) / 2]) + p0
        boxes.append([bc[0], bc[1], bc[2], hi[1] - lo[1], hi[2] - lo[2], hi[0] - lo[0], obj.box[6]])
    rect, trunc = project_box3d_to_2d(np.array(boxes), P, (width, height))
    out = []
    for r, tr in zip(rect, trunc):
        if not np.isfinite(r).all() or tr >= 1.0:
            out.append(None)
            continue
        u0, v0 = max(int(np.floor(r[0])), 0), max(int(np.floor(r[1])), 0)
        u1, v1 = min(int(np.ceil(r[2])) + 1, width), min(int(np.ceil(r[3])) + 1, height)
        out.append((u0, v0, u1, v1) if u1 > u0 and v1 > v0 else None)
    return out


def _intersect(part, o, dl):
    """Ray / convex-part intersection (slab method over the part's half-spaces).

    Args:
        o: (3,) ray origin in the object frame.
        dl: (3, P) ray directions in the object frame.

    Returns:
        (t (P,), face (P,), hit (P,) bool): entry parameter, index of the entry plane.
    """
    N = part.normals.astype(np.float32)
    # explicit sums, not a BLAS matmul: bit-identical results whatever the threading
    den = N[:, 0, None] * dl[0] + N[:, 1, None] * dl[1] + N[:, 2, None] * dl[2]  # (K, P)
    num = (part.offsets - part.normals @ o).astype(np.float32)[:, None]  # (K, 1): one origin
    with np.errstate(divide="ignore", invalid="ignore"):
        tk = num / den
    t_enter = np.where(den < 0, tk, np.float32(-np.inf))
    face = t_enter.argmax(axis=0)
    t_in = np.take_along_axis(t_enter, face[None], axis=0)[0]
    t_out = np.where(den > 0, tk, np.float32(np.inf)).min(axis=0)
    hit = (t_in <= t_out) & (t_in > 0)
    if (num < 0).any():  # origin outside a plane that a ray runs parallel to: no entry
        hit &= ~((den == 0) & (num < 0)).any(axis=0)
    return t_in, face, hit


def _render_objects(scene: Scene, P, C, d, colour, depth, ids, width, height, objects=None,
                    labelled: bool = True, surface=None):
    """Z-buffered ray casting of every object part into colour/depth/ids (in place).

    Args:
        d: (3, H, W) float32 ray directions; colour (H*W, 3), depth (H*W,) and ids
            (H*W,) are flat views of the frame buffers. float32 is ample: at 70 m
            it resolves 5 micrometres, far below a pixel.
        objects: the objects to cast (default ``scene.objects``; v2 passes its occluders).
        labelled: False: the pixels these objects win get id -1 (unlabelled occluders).
        surface: None (v1): colour = albedo * lambert. v2: a function
            ``(albedo (P, 3), n_local (P, 3), (cos ry, sin ry), dirs (3, P) world rays,
            part, dst (P,)) -> colour (P, 3)`` (its own lighting, reflections and
            per-pixel bookkeeping).

    Returns:
        (len(objects),) pixels each object covers when rendered alone.
    """
    bg = scene.background
    objects = scene.objects if objects is None else objects
    coverage = np.zeros(len(objects), dtype=np.int64)
    for oi, obj in enumerate(objects):
        ry = float(obj.box[6])
        cr, sr = float(np.cos(ry)), float(np.sin(ry))
        R = _rot(ry)
        o = R.T @ (C - obj.box[:3])
        o32 = o.astype(np.float32)
        rects = _part_rects(obj, P, width, height)
        live = [r for r in rects if r is not None]
        if not live:
            continue
        ou0, ov0 = min(r[0] for r in live), min(r[1] for r in live)
        ou1, ov1 = max(r[2] for r in live), max(r[3] for r in live)
        alone = np.zeros((ov1 - ov0, ou1 - ou0), dtype=bool)
        for part, rect in zip(obj.parts, rects):
            if rect is None:
                continue
            u0, v0, u1, v1 = rect
            pw = u1 - u0
            flat = (np.arange(v0, v1)[:, None] * width + np.arange(u0, u1)[None]).ravel()
            dw = d[:, v0:v1, u0:u1].reshape(3, -1)
            # world -> object frame: R_y(ry) transposed
            dl = np.stack([cr * dw[0] - sr * dw[2], dw[1], sr * dw[0] + cr * dw[2]])
            if part.quadric is None:
                t, face, hit = _intersect(part, o, dl)
            else:  # a v2 curved part: its own normals per pixel
                t, n_hit, hit = intersect_quadric(part, o, dl)
            if part.cutout is not None and hit.any():
                hi = np.nonzero(hit)[0]
                p = o32[None] + (t[hi, None] * dl[:, hi].T)
                hit[hi[~CUTOUTS[part.cutout](p, part)]] = False
            alone[v0 - ov0:v1 - ov0, u0 - ou0:u1 - ou0] |= hit.reshape(v1 - v0, pw)
            closer = np.nonzero(hit & (t < depth[flat]))[0]
            if not len(closer):
                continue
            tc = t[closer]
            p = o32[None] + tc[:, None] * dl[:, closer].T
            n_local = part.normals[face[closer]] if part.quadric is None else n_hit[closer]
            albedo = MATERIALS[part.material](p, n_local, part)
            dst = flat[closer]
            if surface is None:
                # object -> world normals: R_y(ry) @ n
                n_world = np.stack([cr * n_local[:, 0] + sr * n_local[:, 2], n_local[:, 1],
                                    -sr * n_local[:, 0] + cr * n_local[:, 2]], axis=1)
                light = _lambert(n_world, bg)
                colour[dst] = albedo * light[:, None]
            else:
                colour[dst] = surface(albedo, n_local, (cr, sr), dw[:, closer], part, dst)
            depth[dst] = tc
            ids[dst] = oi if labelled else -1
        coverage[oi] = int(alone.sum())
    return coverage


_NOISE_BANK: dict = {}


def _sensor_noise(rng, n: int) -> np.ndarray:
    """(n,) unit Gaussian noise: a random window of a fixed bank (drawing fresh
    normals for 1.4 M values per image costs more than the rest of the sky)."""
    bank = _NOISE_BANK.get("bank")
    if bank is None or len(bank) < 2 * n:
        bank = np.random.default_rng(4242).standard_normal(max(2 * n, 1 << 21), dtype=np.float32)
        _NOISE_BANK["bank"] = bank
    start = int(rng.integers(0, len(bank) - n))
    return bank[start:start + n]


def render_view(scene: Scene, P, width: int, height: int, view: int = 0) -> View:
    """Render ``scene`` from the camera ``P`` (3, 4).

    Args:
        scene: the scene; object boxes in the reference (camera 0) frame.
        P: projection matrix of this view (P2 or P3).
        view: 0 = left, 1 = right (selects the exposure gain and the noise stream).

    Returns:
        :class:`View`.
    """
    if scene.style == "v2":  # the v2 look (HDR light, occluders, a camera response): look.py
        from .look import render_view_v2

        return render_view_v2(scene, P, width, height, view)
    P = np.asarray(P, dtype=np.float64)
    C = camera_center(P)
    d32, d64 = _rays(P, width, height)
    colour, t, gx, gz = _render_background(scene, C, d32, height, width)
    shade = np.ones((height, width), dtype=np.float32)
    _object_shadows(scene, P, shade, gx.reshape(height, width), gz.reshape(height, width), width, height)
    colour *= shade.reshape(-1, 1)
    depth = t
    ids = np.full(height * width, -1, dtype=np.int16)
    coverage = _render_objects(scene, P, C, d32, colour, depth, ids, width, height)
    rng = np.random.default_rng([*scene.seed, view])
    img = colour.reshape(-1)
    img *= np.float32(scene.gains[view] * 255.0)
    img += _sensor_noise(rng, img.size) * np.float32(scene.noise_sigma)
    img += np.float32(0.5)
    np.clip(img, 0, 255, out=img)
    image = img.astype(np.uint8).reshape(height, width, 3)
    # ray parameter t is depth z because d_z = 1 for KITTI-like cameras
    z = (depth * d32[2].ravel()).reshape(height, width)
    return View(image=image, ids=ids.reshape(height, width), depth=z, coverage=coverage)
