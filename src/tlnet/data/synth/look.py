"""The v2 look: how a v2 scene (:mod:`.street`) is lit, textured and photographed.

It reuses the v1 ray casting (:mod:`.render`: the road, facade and backdrop hits, the
objects' slab tests) and changes what the pixels receive:

* radiance, not display values: an HDR sky (``Street.sky_gain``), a strong sun against a
  weak ambient term; :mod:`.photo` turns it into 8 bits (exposure, clipping, response);
* surfaces with more fine detail: asphalt grain and aggregate, sealed joints, cracks, gutters,
  kerbstones, pavers, lawns and driveways; facades with bricks, framed and reflecting
  windows, shop fronts, roofs; a dark, textured tree line;
* shadows: of objects and occluders on the road (crowns dappled, fences half), and of the
  buildings on everything (a sun ray from each pixel's 3D point tested against the
  facades). Shadows take away a pixel's *sun share* (``sunf``: sun light over all light,
  kept per pixel), so faces turned from the sun are not darkened twice;
* glossy paint and glass: a Fresnel-weighted reflection of the sky (or the road) and a
  sun glint (``gloss`` in a part's params, :func:`_surface`).

Everything is computed from world points and surface coordinates, never from pixel
positions, so the two views see the same surfaces, lights and shadows.
"""

from __future__ import annotations

import numpy as np

from ...geometry import project_box3d_to_2d
from .camera import camera_center
from . import render
from .photo import develop
from .render import (View, _hit_walls, _lambert, _py_floats, _rays, _render_objects, _road_hit, _sensor_noise,
                     _skyline)
from .scene import Scene
from .textures import MIP_LEVELS, sample, sample_mip, textures


def render_view_v2(scene: Scene, P, width: int, height: int, view: int = 0) -> View:
    """:func:`.render.render_view` for a v2 scene (module docstring); same outputs."""
    P = np.asarray(P, dtype=np.float64)
    C = camera_center(P)
    d32, _ = _rays(P, width, height)
    bg = scene.background
    dx, dy, dz = (arr.ravel() for arr in d32)
    n = dx.size
    nd, t = _road_hit(scene, C, dx, dy, dz)
    which = np.zeros(n, dtype=np.int8)  # -1 sky, 0 ground, k facade k, far_k the backdrop
    which[~np.isfinite(t)] = -1
    _hit_walls(scene, C, dx, dy, dz, t, which)
    far_k = len(bg.walls) + 1
    _hit_tree_line(scene, C, dx, dy, dz, t, which, far_k)
    colour = np.empty((n, 3), dtype=np.float32)
    sunf = np.zeros(n, dtype=np.float32)
    gx = np.full(n, np.nan, dtype=np.float32)
    gz = np.full(n, np.nan, dtype=np.float32)
    _shade_sky(bg, dx, dy, dz, which, colour)
    _shade_ground(scene, C, d32, dx, dy, dz, t, nd, which, colour, sunf, gx, gz)
    _shade_walls(scene, C, dy, dz, t, which, colour, sunf)
    _shade_backdrop(scene, C, dx, dy, t, which, far_k, colour)
    t_bg = t.copy()
    depth = t
    ids = np.full(n, -1, dtype=np.int16)
    surface = _surface(bg, sunf)
    coverage = _render_objects(scene, P, C, d32, colour, depth, ids, width, height, surface=surface)
    _render_objects(scene, P, C, d32, colour, depth, ids, width, height, objects=scene.occluders, labelled=False,
                    surface=surface)
    vis = _building_shadows(scene, C, dx, dy, dz, depth, sunf)
    ao = np.ones(n, dtype=np.float32)
    open_ground = (which == 0) & (depth == t_bg)  # road nothing stands in front of
    _ground_shadows(scene, P, vis.reshape(height, width), ao.reshape(height, width),
                    open_ground.reshape(height, width), gx.reshape(height, width), gz.reshape(height, width),
                    width, height)
    colour *= (ao * (np.float32(1.0) - (np.float32(1.0) - vis) * sunf))[:, None]
    rng = np.random.default_rng([*scene.seed, view])
    image = develop(colour, scene.camera, scene.gains[view], _sensor_noise(rng, 3 * n), height, width)
    z = (depth * d32[2].ravel()).reshape(height, width)
    return View(image=image, ids=ids.reshape(height, width), depth=z, coverage=coverage)


# ---------------------------------------------------------------------- background

def _hit_tree_line(scene: Scene, C, dx, dy, dz, t, which, far_k: int) -> None:
    """``render._hit_backdrop`` with a ragged top: v1's skyline plus crowns of 1-3 m, and
    gaps in the top 3 m where the sky shows between them (a tree line against a bright sky
    is most of the fine detail in the top of a KITTI frame)."""
    bg = scene.background
    a, b, c, dp = _py_floats(scene.plane)
    cx_, cy_, cz_ = _py_floats(C)
    o = _py_floats(bg.tex_offset)
    t_far = np.float32(bg.far_z - cz_)  # d_z = 1 for every pixel of KITTI-like cameras
    cand = np.nonzero(t > t_far / dz)[0]
    tf = t_far / dz[cand]
    xf, yf = cx_ + tf * dx[cand], cy_ + tf * dy[cand]
    hf = a * xf + b * yf + c * bg.far_z + dp  # height above the road
    mid = textures()["mid"]
    sil = _skyline(bg, xf) + 2.0 * sample(mid, xf * 0.8 + o[1], np.float32(o[2]))
    ok = hf < sil
    top = ok & (hf > sil - 3.0)
    ok[top] = sample(mid, xf[top] * 3.0 + o[3], hf[top] * 3.0 + o[0]) < 0.3
    cand = cand[ok]
    t[cand] = tf[ok]
    which[cand] = far_k


def _sun_share(normal, bg) -> float:
    """Sun light over all light (:func:`.render._lambert`) of one surface normal (3,)."""
    n = np.asarray(normal, dtype=np.float64)[None]
    total = float(_lambert(n, bg)[0])
    sun = bg.sun_k * max(float(n[0] @ bg.sun), 0.0)
    return sun / max(total, 1e-6)


def _shade_sky(bg, dx, dy, dz, which, colour) -> None:
    """Sky pixels: the v1 gradient and clouds, brighter towards the sun, times ``sky_gain``
    (radiance well above a lit wall's: the camera clips it as real ones do)."""
    m = np.nonzero(which == -1)[0]
    if not len(m):
        return
    off = _py_floats(bg.tex_offset)
    sx, sy, sz = _py_floats(bg.sun)
    inv = 1.0 / np.sqrt(dx[m] ** 2 + dy[m] ** 2 + dz[m] ** 2)
    elev = np.clip(-dy[m] * inv, 0.0, 1.0)
    k = np.clip(elev * 2.5, 0.0, 1.0)[:, None]
    sky = bg.sky_horizon.astype(np.float32) * (1 - k) + bg.sky_zenith.astype(np.float32) * k
    glow = np.maximum((dx[m] * sx + dy[m] * sy + dz[m] * sz) * inv, 0.0) ** 4 * np.float32(0.5)
    u, v = dx[m] / dz[m], dy[m] / dz[m]
    cl = sample(textures()["smooth"], u * 60.0 + off[3], v * 120.0) * 1.8 - 0.1
    cl = cl + 0.3 * sample(textures()["mid"], u * 300.0 + off[0], v * 500.0)
    cl = np.clip(cl, 0.0, 1.0)[:, None] * np.float32(bg.clouds)
    colour[m] = (sky * (1 - cl) + 0.97 * cl + glow[:, None]) * np.float32(bg.sky_gain)


def _shade_ground(scene: Scene, C, d, dx, dy, dz, t, nd, which, colour, sunf, gx, gz) -> None:
    """Ground pixels (``which`` 0): v1's shading (:func:`render._shade_ground`) with the v2
    albedo (:func:`ground_albedo`); also fills the sun share."""
    m = render._shade_ground(scene, C, d, dx, dy, dz, t, nd, which, colour, gx, gz, albedo=ground_albedo)
    if m is not None:
        sunf[m] = _sun_share(list(_py_floats(scene.plane)[:3]), scene.background)


def ground_albedo(gx, gz, lod, bg) -> np.ndarray:
    """Albedo (P, 3) float32 of ground points (gx, gz) (P,) at mip levels ``lod`` (P,).

    Road: asphalt grain (5 cm) and aggregate (2 cm), blotches, sealed joints and cracks, lane markings
    (dashed dividers, the centre line, edge lines, a zebra), a gutter at each kerb. Beyond
    the kerbs: kerbstones, pavers with joints (or a grass verge), then lawns and paved
    driveways in front of the houses.
    """
    tex = textures()
    o = [float(v) for v in bg.tex_offset]
    fine = sample_mip(tex["fine"], gx * 20.0 + o[0], gz * 20.0 + o[1], lod)
    grit = sample_mip(tex["fine"], gx * 50.0 + o[2], gz * 50.0 + o[3], np.minimum(lod + 1, MIP_LEVELS - 1))
    fine += np.float32(0.8) * grit  # 5 cm grain and 2 cm aggregate: real asphalt and stone are rough
    blotch = sample(tex["smooth"], gx * 1.5 + o[2], gz * 1.5 + o[3])
    near_lod = lod <= 2  # thin details alias further away: they give way to their mean there
    col = np.empty(gx.shape + (3,), dtype=np.float32)
    shade = np.empty(gx.shape, dtype=np.float32)
    dx = gx - np.float32(bg.road_x)
    half = np.float32(bg.road_half)
    adx = np.abs(dx)
    road = np.nonzero(adx < half)[0]
    if len(road):
        shade[road] = _asphalt(bg, gx[road], gz[road], lod[road], fine[road], blotch[road], near_lod[road], o,
                               col, road, adx[road] > half - 0.3)
    for i, side in enumerate((-1, 1)):
        m = np.nonzero((adx >= half) & ((dx < 0) if side < 0 else (dx > 0)))[0]
        if len(m):
            shade[m] = _kerbside(bg, i, side, adx[m] - half, gx[m], gz[m], fine[m], blotch[m], near_lod[m], o, col, m)
    return col * np.maximum(shade, 0.05)[:, None]


def _asphalt(bg, gx, gz, lod, fine, blotch, near_lod, o, col, idx, gutter):
    """Shade (P,) of road points, their albedo written to ``col[idx]``: asphalt grain,
    aggregate, sealed joints, markings (see :func:`ground_albedo`), gutters."""
    shade = 1.0 + 0.6 * fine + 0.2 * blotch
    c = np.empty((len(gx), 3), dtype=np.float32)
    c[:] = bg.asphalt
    # markings, in the driving lanes' frame
    lw = np.float32(bg.lane_w)
    xd = gx - np.float32(bg.drive[0])
    j = np.round(xd / lw)
    across = np.abs(xd - j * lw)  # distance to the nearest lane boundary
    near = across < 0.07
    # sealed joints of the paving passes beside the boundaries, on older roads
    if bg.seams > 0.5:
        seam = near_lod & (np.abs(across - 0.45) < 0.02 * (1 + lod))
        shade[seam] *= np.float32(1.1 - 0.4 * bg.seams)
        # and cracks near the camera where the surface is worn: thin curves along the zero
        # crossings of a smoothly interpolated noise (nearest texels would draw staircases)
        r = np.nonzero((lod <= 1) & (blotch > 0.9 - bg.seams))[0]
        if len(r):
            cn = _bilinear(tex_mid(), gx[r] * 3.0 + o[3], gz[r] * 3.0 + o[2])
            shade[r[np.abs(cn) < 0.006]] *= np.float32(0.5)
    span = np.float32(bg.lanes * bg.lane_w)
    maybe = near.copy()  # the few points a marking can cover: test those only
    if bg.edge_lines:
        edge = (np.abs(xd - 0.2) < 0.07) | (np.abs(xd - (span - 0.2)) < 0.07)
        maybe |= edge
    if np.isfinite(bg.zebra):
        maybe |= (gz > bg.zebra) & (gz < bg.zebra + 4.0)
    cand = np.nonzero(maybe)[0]
    if len(cand):
        xc, zc, jc, nc = xd[cand], gz[cand], j[cand], near[cand]
        inner = nc & (jc >= 1) & (jc <= bg.lanes - 1)
        centre = inner & (jc == bg.lanes // 2) if bg.lanes >= 2 else np.zeros(len(cand), dtype=bool)
        mark = inner & ~centre & (((zc + o[0]) % 12.0) < 4.5)
        if bg.centre_line != "none":
            mark |= centre & ((bg.centre_line == "solid") | (((zc + o[1]) % 9.0) < 3.0))
        if bg.edge_lines:
            mark |= edge[cand]
        if np.isfinite(bg.zebra):
            mark |= (zc > bg.zebra) & (zc < bg.zebra + 4.0) & (xc > 0) & (xc < span) & ((xc % 1.0) < 0.5)
        mark &= ~gutter[cand] & (blotch[cand] > -0.6)  # worn away in places
        mk = cand[mark]
        c[mk] = bg.marking
        shade[mk] = 1.0 + 0.12 * fine[mk]
    g = np.nonzero(gutter)[0]
    if len(g):
        c[g] = (0.36, 0.36, 0.35)
        joint = near_lod[g] & (((gz[g] + o[2]) % 0.3) < 0.02)
        shade[g[joint]] *= 0.6
    col[idx] = c
    return shade


def tex_mid() -> np.ndarray:
    """The shared mid-frequency texture (TEX, TEX)."""
    return textures()["mid"]


def _bilinear(tex, u, v) -> np.ndarray:
    """Bilinear lookup (P,) of a (TEX, TEX) texture at texel coordinates (u, v), wrapping."""
    fu, fv = np.floor(u), np.floor(v)
    a, b = u - fu, v - fv
    s00, s10 = sample(tex, fu, fv), sample(tex, fu + 1.0, fv)
    s01, s11 = sample(tex, fu, fv + 1.0), sample(tex, fu + 1.0, fv + 1.0)
    return (s00 * (1 - a) + s10 * a) * (1 - b) + (s01 * (1 - a) + s11 * a) * b


def _kerbside(bg, i, side, e, gx, gz, fine, blotch, near_lod, o, col, idx):
    """Shade (P,) of ground beyond a kerb (``e``: metres beyond it), albedo written to
    ``col[idx]``: kerbstones, pavers (or a grass verge), lawns and driveways."""
    tex = textures()
    c = np.empty((len(e), 3), dtype=np.float32)
    shade = 1.0 + 0.45 * fine + 0.15 * blotch
    kerb = e < 0.2
    c[kerb] = (0.62, 0.62, 0.6)
    shade[kerb & near_lod & (((gz + o[3]) % 1.0) < 0.02)] *= 0.55
    walk = ~kerb & (e < bg.pave[i])
    c[walk] = bg.kerb[i]["colour"]
    w = np.nonzero(walk)[0]
    if bg.kerb[i]["kind"] == "pavement" and len(w):
        p = np.float32(bg.paver)
        v = (gz[w] + o[0]) / p
        row = np.floor(v)
        u = (gx[w] + o[1]) / (2 * p) + 0.5 * (row % 2)  # a running bond of 2:1 pavers
        tint = 1.0 + 0.2 * sample(tex["mid"], np.floor(u) * 7.3, row * 13.1)
        joint = near_lod[w] & (((v % 1.0) < 0.07) | ((u % 1.0) < 0.035))
        shade[w] *= tint * np.where(joint, np.float32(0.6), np.where(near_lod[w], np.float32(1.0), np.float32(0.94)))
    elif len(w):
        shade[w] = 1.0 + 0.7 * fine[w] + 0.35 * blotch[w]
    y = np.nonzero(~kerb & ~walk)[0]
    if len(y):
        # lawns and paved driveways, alternating by plot along the street
        plot = np.floor((gz[y] + o[3]) / 6.5)
        lawn = sample(tex["mid"], plot * 17.0 + 5.0 * side, np.float32(3.0)) > -0.25
        c[y] = np.where(lawn[:, None], np.array([0.11, 0.19, 0.05], dtype=np.float32),
                        np.array([0.42, 0.41, 0.39], dtype=np.float32))
        shade[y] = np.where(lawn, 1.0 + 0.7 * fine[y] + 0.4 * blotch[y], shade[y])
    col[idx] = c
    return shade


def _shade_walls(scene: Scene, C, dy, dz, t, which, colour, sunf) -> None:
    """Facade pixels (``which`` k = 1, 2, ...): v1's shading (:func:`render._shade_walls`) with
    :func:`wall_albedo`, and each facade's sun share into ``sunf``."""
    for m, normal in render._shade_walls(scene, C, dy, dz, t, which, colour, albedo=wall_albedo):
        sunf[m] = _sun_share(normal, scene.background)


def wall_albedo(wall: dict, y_h, z, bg) -> np.ndarray:
    """Albedo (P, 3) float32 of facade points at height ``y_h`` above the road and depth ``z``.

    Per segment (``street._walls``): plaster or brick (running bond, mortar, per-brick tint)
    with framed windows (mullions; some panes reflect the bright sky), shop fronts at street
    level, a plinth, a roof band at the top; hedges are dense foliage.
    """
    tex = textures()
    o = [float(v) for v in bg.tex_offset]
    wall = {k: (v.astype(np.float32) if isinstance(v, np.ndarray) and v.dtype == np.float64 else v)
            for k, v in wall.items()}
    seg = np.clip(np.searchsorted(wall["bounds"], z) - 1, 0, len(wall["height"]) - 1)
    kind = wall["kind"][seg]
    col = wall["colour"][seg]
    g = sample(tex["mid"], z * 5.0 + o[1], y_h * 5.0 + o[2])
    f = sample(tex["mid"], z * 16.0 + o[0], y_h * 16.0 + o[3])
    hedge = kind == 1
    shade = 1.0 + np.where(hedge, 0.5 * g + 0.7 * f, 0.15 * g + 0.15 * f)
    top = wall["height"][seg] - wall["roof"][seg]  # the eaves
    roof = np.nonzero(~hedge & (y_h > top))[0]
    bk = np.nonzero((kind == 3) & (y_h <= top))[0]
    if len(bk):
        row = np.floor(y_h[bk] / 0.075)
        bu = (z[bk] - wall["bounds"][seg[bk]]) / 0.24 + 0.5 * (row % 2)
        mortar = ((y_h[bk] / 0.075) % 1.0 < 0.15) | (bu % 1.0 < 0.06)
        tint = 1.0 + 0.22 * sample(tex["mid"], np.floor(bu) * 17.0, row * 29.0)
        shade[bk] = np.where(mortar, np.float32(1.3), shade[bk] * tint)
    # windows: only where a storey can have them (above the ground floor, below the eaves)
    zi = np.nonzero(~hedge & (y_h > wall["win_dy"][seg]) & (y_h < top - 0.6))[0]
    if len(zi):
        sz = seg[zi]
        wdx, wdy = wall["win_dx"][sz], wall["win_dy"][sz]
        u = (z[zi] - wall["bounds"][sz]) / wdx
        v = y_h[zi] / wdy
        fu, fv = u % 1.0, v % 1.0
        half = wall["win_frac"][sz] / 2
        off = np.abs(fu - 0.5)
        fw, fh = 0.07 / wdx, 0.07 / wdy
        opening = (off < half + fw) & (fv > 0.35 - fh) & (fv < 0.8 + fh)
        glass = opening & (off < half) & (fv > 0.35) & (fv < 0.8)
        glass &= (off >= 0.25 * fw) & (np.abs(fv - 0.6) >= 0.25 * fh)  # mullion and transom
        frame = zi[opening & ~glass]
        col[frame] = wall["frame"][seg[frame]]
        shade[frame] = 1.0
        gi = np.nonzero(glass)[0]
        # a dark pane, lighter towards its top; about one in four mirrors the sky
        mirror = sample(tex["mid"], np.floor(u[gi]) * 7.7 + sz[gi] * 3.0, np.floor(v[gi]) * 13.3) > 0.3
        lift = np.clip((0.8 - fv[gi]) / 0.45, 0.0, 1.0)[:, None]
        pane = np.array([0.04, 0.05, 0.06], dtype=np.float32) * (1.0 + 2.0 * lift)
        sky = bg.sky_horizon.astype(np.float32) * np.float32(0.35 * bg.sky_gain) * (0.6 + 0.4 * lift)
        col[zi[gi]] = np.where(mirror[:, None], sky, pane)
        shade[zi[gi]] = 1.0
    si = np.nonzero(wall["shop"][seg] & ~hedge & (y_h > 0.4) & (y_h < 2.7))[0]
    if len(si):
        si = si[np.abs(((z[si] - wall["bounds"][seg[si]]) / wall["win_dx"][seg[si]]) % 1.0 - 0.5) < 0.42]
        col[si] = bg.sky_horizon.astype(np.float32) * np.float32(0.12 * bg.sky_gain) + np.float32(0.03)
        shade[si] = 1.0
    if len(roof):
        col[roof] = wall["roof_colour"][seg[roof]]
        shade[roof] = 1.0 + 0.12 * g[roof] - 0.3 * (((y_h[roof] * 7.0) % 1.0) < 0.2)
    shade[~hedge & (y_h < 0.35)] *= 0.6  # plinth
    return col * shade[:, None]


def _shade_backdrop(scene: Scene, C, dx, dy, t, which, far_k: int, colour) -> None:
    """Backdrop pixels: a dark tree line (or hills) with strong leaf texture, hazed."""
    m = np.nonzero(which == far_k)[0]
    if not len(m):
        return
    bg = scene.background
    o = _py_floats(bg.tex_offset)
    cx_, cy_, _ = _py_floats(C)
    tm = t[m]
    xf, yf = cx_ + tm * dx[m], cy_ + tm * dy[m]
    # crowns of ~0.5-2 m: a few pixels each at the backdrop's 80-200 m (finer would only alias)
    g = sample(textures()["mid"], xf * 0.7 + o[2], yf * 0.7 + o[3])
    f = sample(textures()["mid"], xf * 2.5 + o[0], yf * 2.5 + o[1])
    alb = bg.far_colour.astype(np.float32) * np.clip(0.75 + 0.5 * g + 0.9 * f, 0.1, 2.2)[:, None]
    lit = np.float32(_lambert(np.array([[0.0, -0.5, -0.866]]), bg)[0])
    haze = np.float32(bg.haze)
    colour[m] = alb * lit * (1 - haze) + haze * np.float32(0.6 * bg.sky_gain) * bg.sky_horizon.astype(np.float32)


# ------------------------------------------------------------------------ objects

def _surface(bg, sunf):
    """The v2 ``surface`` of :func:`.render._render_objects`: records each pixel's sun share
    in ``sunf`` and adds, for glossy parts, a Fresnel-weighted reflection of the sky (or the
    road below the horizon) and a sun glint."""
    sx, sy, sz = _py_floats(bg.sun)
    sun_k, ambient = float(bg.sun_k), float(bg.ambient)
    gain = float(bg.sky_gain)
    hor = [float(v) * gain for v in bg.sky_horizon]
    zen = [float(v) * gain for v in bg.sky_zenith]
    road = [float(v) * (bg.ambient + sun_k * max(-sy, 0.0)) for v in bg.asphalt]
    # what a mirror sees just above the horizon: facades and trees, a mid grey
    street = [0.35 * float(v) * (bg.ambient + 0.5 * sun_k) for v in (1.0, 1.0, 1.0)]

    def surface(albedo, n_local, rot, dirs, part, dst):
        cr, sr = rot
        nl = n_local.astype(np.float32)
        # object -> world normals (R_y(ry) @ n), then render._lambert's light, in float32
        nx, ny, nz = cr * nl[:, 0] + sr * nl[:, 2], nl[:, 1], cr * nl[:, 2] - sr * nl[:, 0]
        sun = np.maximum(nx * sx + ny * sy + nz * sz, 0.0) * sun_k
        light = np.clip(ny, -1.0, 1.0) * (-0.25 * ambient) + 0.75 * ambient + sun
        sunf[dst] = sun / light
        col = albedo.astype(np.float32) * light[:, None]
        g = float(part.params.get("gloss", 0.0))
        if g <= 0:
            return col
        d0, d1, d2 = dirs
        inv = 1.0 / np.sqrt(d0 * d0 + d1 * d1 + d2 * d2)
        v0, v1, v2 = d0 * inv, d1 * inv, d2 * inv
        cos = np.clip(-(v0 * nx + v1 * ny + v2 * nz), 0.0, 1.0)
        m = 1.0 - cos
        fres = g * (0.04 + 0.96 * (m * m) * (m * m) * m)  # Schlick's Fresnel term
        c2 = 2.0 * cos  # mirror direction r = v + 2 cos n
        r0, r1, r2 = v0 + c2 * nx, v1 + c2 * ny, v2 + c2 * nz
        # the environment by the mirror ray's elevation (y points down): road below the
        # horizon, street up to ~20 degrees, then sky; blended, so no seam runs across a face
        up = -r1
        k_road = np.clip(0.5 - up * 10.0, 0.0, 1.0)
        k_sky = np.clip((up - 0.05) * 3.0, 0.0, 1.0)
        k_zen = np.clip((up - 0.3) * 1.5, 0.0, 1.0)
        s = np.maximum(r0 * sx + r1 * sy + r2 * sz, 0.0)
        for _ in range(8):  # s ** 256: a tight highlight, by squaring (no pow)
            s = s * s
        glint = s * (30.0 * sun_k * g)
        col *= (1.0 - fres)[:, None]
        for c in range(3):
            above = street[c] + (hor[c] - street[c]) * k_sky + (zen[c] - hor[c]) * k_zen
            col[:, c] += fres * (above + (road[c] - above) * k_road) + glint
        return col

    return surface


# ------------------------------------------------------------------------ shadows

def _building_shadows(scene: Scene, C, dx, dy, dz, depth, sunf) -> np.ndarray:
    """(P,) float32 sun visibility of every pixel's 3D point: 0 where the ray from it to the
    sun passes below the top of a facade (or hedge) segment, else 1. Only points that the
    sun lights at all (``sunf`` > 0) are tested."""
    vis = np.ones(dx.size, dtype=np.float32)
    bg = scene.background
    sx, sy, sz = _py_floats(bg.sun)
    if not bg.walls or abs(sx) < 1e-6:
        return vis
    a, b, c, dp = _py_floats(scene.plane)
    cx_, cy_, cz_ = _py_floats(C)
    m = np.nonzero(sunf > 0)[0]
    tm = depth[m]
    px, pz = cx_ + tm * dx[m], cz_ + tm * dz[m]
    hp = a * px + b * (cy_ + tm * dy[m]) + c * pz + dp  # height above the road
    rise = a * sx + b * sy + c * sz  # height gained per unit along the sun ray
    for wall in bg.walls:
        tw = (np.float32(wall["x"]) - px) / np.float32(sx)
        ok = np.nonzero(tw > 0.05)[0]  # the facade lies sunwards of the point
        tw = tw[ok]
        zw = pz[ok] + tw * np.float32(sz)
        hz = hp[ok] + tw * np.float32(rise)
        bounds = wall["bounds"].astype(np.float32)
        seg = np.clip(np.searchsorted(bounds, zw) - 1, 0, len(wall["height"]) - 1)
        hit = (hz < wall["height"][seg]) & (zw > bounds[0]) & (zw < bounds[-1])
        vis[m[ok[hit]]] = 0.0
    return vis


def _casters(scene: Scene) -> list:
    """Shadow casters: (x, y, z, ry, half_a, half_b, h_lo, h_hi, kind) footprints (world
    centre, heading, half extents) lifted between two heights above the road. Objects cast
    as v1 (0.9 of the footprint, up to 0.85 h, kind 0: with a contact shadow); each part of
    an occluder casts its own (kind 1 solid, 2 foliage with holes: dappled, 3 slats: half)."""
    out = []
    for obj in scene.objects:
        x, y, z, h, w, l, ry = (float(v) for v in obj.box)
        out.append((x, y, z, ry, 0.45 * l, 0.45 * w, 0.0, 0.85 * h, 0))
    for obj in scene.occluders:
        x, y, z, _, _, _, ry = (float(v) for v in obj.box)
        cr, sr = np.cos(ry), np.sin(ry)
        for part in obj.parts:
            lo, hi = part.lo, part.hi
            ac, bc = (lo[0] + hi[0]) / 2, (lo[2] + hi[2]) / 2
            kind = 2 if part.cutout == "leaves" and part.params.get("holes", 0) > 0 else 3 if part.cutout else 1
            out.append((x + cr * ac + sr * bc, y, z - sr * ac + cr * bc, ry, 0.45 * (hi[0] - lo[0]),
                        0.45 * (hi[2] - lo[2]), -hi[1], -lo[1], kind))
    return out


def _ground_shadows(scene: Scene, P, vis, ao, open_ground, gx, gz, width, height) -> None:
    """Lower ``vis`` (H, W) where open ground lies in a caster's sun shadow, and ``ao``
    (H, W) around objects' footprints (contact shadow), in place.

    A ground point is in the shadow of a caster if the ray from it towards the sun crosses
    the caster's footprint between the caster's two heights (slab test in its frame);
    the pixels tested are those of the shadow's projected rectangle.
    """
    bg = scene.background
    casters = _casters(scene)
    if not casters:
        return
    sun = np.asarray(bg.sun, dtype=np.float64)
    up = max(-sun[1], 0.05)
    o = _py_floats(bg.tex_offset)
    # the shadow's ends on the road (footprint moved away from the sun), all in one projection
    ends = np.array([[x - sun[0] * h / up, y, z - sun[2] * h / up, 0.01, 2 * hb + 0.3, 2 * ha + 0.3, ry]
                     for x, y, z, ry, ha, hb, h_lo, h_hi, _ in casters for h in (h_lo, h_hi)])
    rects = project_box3d_to_2d(ends, P, (width, height))[0].reshape(len(casters), 2, 4)
    for (x, y, z, ry, ha, hb, h_lo, h_hi, kind), rect in zip(casters, rects):
        if not np.isfinite(rect).all():
            continue
        u0, v0 = int(np.floor(rect[:, 0].min())), int(np.floor(rect[:, 1].min()))
        u1, v1 = int(np.ceil(rect[:, 2].max())) + 1, int(np.ceil(rect[:, 3].max())) + 1
        if u1 <= u0 or v1 <= v0:
            continue
        valid = open_ground[v0:v1, u0:u1]
        if not valid.any():
            continue
        sx_, sz_ = gx[v0:v1, u0:u1], gz[v0:v1, u0:u1]
        cr, sr = np.cos(ry), np.sin(ry)
        rx, rz = sx_ - np.float32(x), sz_ - np.float32(z)
        la = np.float32(cr) * rx - np.float32(sr) * rz  # world -> caster frame (R_y transposed)
        lb = np.float32(sr) * rx + np.float32(cr) * rz
        sa = cr * sun[0] - sr * sun[2]
        sb = sr * sun[0] + cr * sun[2]
        lo = np.full(la.shape, h_lo / up, dtype=np.float32)
        hi = np.full(la.shape, h_hi / up, dtype=np.float32)
        for pos, dirc, half in ((la, sa, ha), (lb, sb, hb)):
            if abs(dirc) < 1e-9:
                lo = np.where(np.abs(pos) <= half, lo, np.float32(np.inf))
                continue
            t0, t1 = (-half - pos) / np.float32(dirc), (half - pos) / np.float32(dirc)
            lo = np.maximum(lo, np.minimum(t0, t1))
            hi = np.minimum(hi, np.maximum(t0, t1))
        rows, cols = np.nonzero(valid & (lo <= hi))
        if len(rows):
            sub = vis[v0:v1, u0:u1]
            if kind == 2:  # sun flecks through a crown
                flecks = sample(textures()["fine"][2], sx_[rows, cols] * 4.0 + o[0], sz_[rows, cols] * 4.0 + o[1])
                level = np.where(flecks > 0.3, np.float32(0.75), np.float32(0.1))
            else:
                level = np.float32(0.0 if kind < 3 else 0.5)
            sub[rows, cols] = np.minimum(sub[rows, cols], level)
        if kind == 0:
            dist = np.maximum(np.abs(la) - ha / 0.9, 0) + np.maximum(np.abs(lb) - hb / 0.9, 0)
            sub_ao = ao[v0:v1, u0:u1]
            sub_ao *= np.where(valid, 1.0 - 0.5 * np.exp(-dist / 0.25), 1.0).astype(np.float32)
