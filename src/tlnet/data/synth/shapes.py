"""Object models: every object is a few convex parts (prisms) with a material.

Frame: an object's *local* frame is the box frame of :mod:`tlnet.geometry.boxes`
before yaw: ``a`` along the length (+a = front), ``y`` down (y = 0 is the bottom
face, y = -h the top) and ``b`` along the width. world = R_y(ry) @ (a, y, b) +
bottom centre. Every part lies inside ``[-l/2, l/2] x [-h, 0] x [-w/2, w/2]``, so
the labelled 3D box encloses every pixel the object covers (a test checks this).

A part is the intersection of half-spaces ``n . p <= d`` (``normals`` (K, 3),
``offsets`` (K,)), which a ray enters at the largest entering-plane parameter and
leaves at the smallest leaving one (see ``render.py``). Prisms -- a convex polygon
in two local axes, extruded along the third -- cover every shape needed: car body
and cabin profiles, wheels (12-gons), limbs, heads, barrels.

Materials are functions ``(points (P, 3) local, normals (P, 3) local, part) ->
albedo (P, 3)`` in [0, 1]; they paint details (windows, lights, plates, door seams,
rims) from *surface* coordinates, so both cameras see the same pattern.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .textures import sample, textures


@dataclass
class Part:
    """One convex piece of an object, in the object's local frame (metres).

    Attributes:
        normals: (K, 3) outward unit normals of the bounding planes.
        offsets: (K,) plane offsets: inside is ``normals @ p <= offsets``.
        lo, hi: (3,) local axis-aligned bounds (a, y, b) of the part (for culling).
        material: name of a function in ``MATERIALS``.
        params: material parameters (colours, geometry of details).
        cutout: optional name in ``CUTOUTS``: hit points where it returns False are
            holes (bicycle wheels with spokes).
        quadric: None (a polytope, every v1 part), or a v2 curved part that the renderer
            intersects analytically instead of by its half-spaces
            (:func:`.shapes_v2.intersect_quadric`): ("ellipsoid", centre (3,), radii (3,))
            or ("cylinder", axis (0, 1, 2), centre (2,) in the other two axes, radius,
            (lo, hi) along the axis).
    """

    normals: np.ndarray
    offsets: np.ndarray
    lo: np.ndarray
    hi: np.ndarray
    material: str
    params: dict = field(default_factory=dict)
    cutout: str | None = None
    quadric: tuple | None = None


def prism(poly, axes, extrude_axis, extent, material, params=None, cutout=None) -> Part:
    """A convex polygon in local axes ``axes`` (two of 0=a, 1=y, 2=b), extruded.

    Args:
        poly: (V, 2) convex polygon vertices (any orientation) in the two axes.
        axes: the two local axes the polygon coordinates refer to.
        extrude_axis: the remaining axis.
        extent: (lo, hi) of the extrusion along ``extrude_axis``.
    """
    poly = np.asarray(poly, dtype=np.float64)
    centre = poly.mean(axis=0)
    normals, offsets = [], []
    for k in range(len(poly)):
        p0, p1 = poly[k], poly[(k + 1) % len(poly)]
        e = p1 - p0
        n2 = np.array([e[1], -e[0]])
        n2 /= np.linalg.norm(n2)
        if n2 @ (centre - p0) > 0:  # make it point away from the polygon
            n2 = -n2
        n = np.zeros(3)
        n[axes[0]], n[axes[1]] = n2
        normals.append(n)
        offsets.append(n2 @ p0)
    for sign, bound in ((-1.0, extent[0]), (1.0, extent[1])):
        n = np.zeros(3)
        n[extrude_axis] = sign
        normals.append(n)
        offsets.append(sign * bound)
    lo, hi = np.zeros(3), np.zeros(3)
    lo[list(axes)] = poly.min(axis=0)
    hi[list(axes)] = poly.max(axis=0)
    lo[extrude_axis], hi[extrude_axis] = extent
    return Part(np.array(normals), np.array(offsets), lo, hi, material, dict(params or {}), cutout)


def box_part(a0, a1, y0, y1, b0, b1, material, params=None) -> Part:
    """An axis-aligned local box [a0, a1] x [y0, y1] x [b0, b1]."""
    return prism([(a0, y0), (a1, y0), (a1, y1), (a0, y1)], (0, 1), 2, (b0, b1), material, params)


def ngon(center, radius, sides: int, phase: float = 0.0) -> np.ndarray:
    """(sides, 2) regular polygon whose *flats* are at ``radius`` from the centre."""
    ang = phase + np.pi / sides + 2.0 * np.pi * np.arange(sides) / sides
    rv = radius / np.cos(np.pi / sides)
    return np.stack([center[0] + rv * np.cos(ang), center[1] + rv * np.sin(ang)], axis=1)


# --------------------------------------------------------------------------- styles

CAR_COLOURS = np.array([
    [0.92, 0.92, 0.90], [0.75, 0.76, 0.78], [0.45, 0.46, 0.48], [0.12, 0.12, 0.13],
    [0.62, 0.08, 0.07], [0.10, 0.20, 0.48], [0.10, 0.28, 0.18], [0.72, 0.64, 0.50],
    [0.85, 0.55, 0.10], [0.30, 0.45, 0.70], [0.55, 0.10, 0.25], [0.88, 0.82, 0.25],
])
# common colours more often, as on real roads (white, silver, grey, black first)
_CAR_COLOUR_P = np.array([0.17, 0.15, 0.14, 0.14, 0.08, 0.08, 0.05, 0.05, 0.03, 0.05, 0.03, 0.03])
SKIN = np.array([[0.93, 0.76, 0.62], [0.80, 0.60, 0.45], [0.55, 0.38, 0.26], [0.36, 0.24, 0.16]])


def _jitter_colour(rng, rgb, amount=0.06):
    return np.clip(np.asarray(rgb) * (1.0 + rng.uniform(-amount, amount)) + rng.uniform(-0.03, 0.03, 3), 0.02, 0.98)


def _cloth(rng):
    return np.clip(rng.uniform(0.05, 0.85, 3) * rng.uniform(0.4, 1.0), 0.03, 0.95)


def car_parts(h, w, l, rng) -> list[Part]:
    """A car: lower body (bevelled profile), glass cabin, four 12-gon wheels."""
    paint = _jitter_colour(rng, CAR_COLOURS[rng.choice(len(CAR_COLOURS), p=_CAR_COLOUR_P)])
    r = float(np.clip(0.21 * h, 0.27, 0.38))
    hh = h * rng.uniform(0.52, 0.62)  # beltline / hood height
    cb = 0.5 * r  # ground clearance of the body
    bev_f = l * rng.uniform(0.06, 0.14)
    bev_r = l * rng.uniform(0.02, 0.08)
    body_poly = [(-l / 2, -cb), (l / 2, -cb), (l / 2, -0.78 * hh), (l / 2 - bev_f, -hh),
                 (-l / 2 + bev_r, -hh), (-l / 2, -0.86 * hh)]
    # cabin: sedan / hatchback / estate proportions differ, which also keeps the
    # apparent-size cue to depth from being exact
    a_rb = -l / 2 + l * rng.uniform(0.04, 0.16)
    a_fb = l / 2 - l * rng.uniform(0.26, 0.36)
    a_rt = a_rb + l * rng.uniform(0.03, 0.16)
    a_ft = a_fb - l * rng.uniform(0.12, 0.20)
    a_ft = max(a_ft, a_rt + 0.5)
    cw = w * rng.uniform(0.82, 0.9)
    cabin_poly = [(a_rb, -hh + 0.02), (a_fb, -hh + 0.02), (a_ft, -h), (a_rt, -h)]
    common = dict(paint=paint, w=w, l=l, h=h, hh=hh, r=r, cb=cb, seed=rng.uniform(0, 256, 2),
                  a_wheels=(l / 2 - l * 0.2, -l / 2 + l * 0.19),
                  glass=np.array([0.10, 0.13, 0.17]) * rng.uniform(0.7, 1.4))
    parts = [prism(body_poly, (0, 1), 2, (-w / 2 + 0.025, w / 2 - 0.025), "car_body", common),
             prism(cabin_poly, (0, 1), 2, (-cw / 2, cw / 2), "car_cabin",
                   dict(common, cw=cw, poly=np.array(cabin_poly)))]
    tw = 0.21
    rim = np.array([0.6, 0.6, 0.62]) * rng.uniform(0.4, 1.2)
    for a_w in common["a_wheels"]:
        for b0, b1 in ((w / 2 - tw, w / 2), (-w / 2, -w / 2 + tw)):
            parts.append(prism(ngon((a_w, -r), r, 12), (0, 1), 2, (b0, b1), "tire",
                               dict(center=(a_w, -r), r=r, rim=rim)))
    return parts


def van_parts(h, w, l, rng) -> list[Part]:
    """A van: one tall body with a sloped windshield, window band, four wheels."""
    paint = _jitter_colour(rng, CAR_COLOURS[rng.choice(len(CAR_COLOURS), p=_CAR_COLOUR_P)])
    r = float(np.clip(0.17 * h, 0.3, 0.4))
    cb = 0.55 * r
    nose = l * rng.uniform(0.10, 0.16)
    ws = l * rng.uniform(0.12, 0.2)
    hood = h * rng.uniform(0.42, 0.5)
    poly = [(-l / 2, -cb), (l / 2, -cb), (l / 2, -0.8 * hood), (l / 2 - nose, -hood),
            (l / 2 - nose - ws, -h), (-l / 2, -h)]
    params = dict(paint=paint, w=w, l=l, h=h, hood=hood, r=r, seed=rng.uniform(0, 256, 2),
                  windows_all=bool(rng.uniform() < 0.5), nose=nose, ws=ws,
                  glass=np.array([0.1, 0.12, 0.16]) * rng.uniform(0.7, 1.4))
    parts = [prism(poly, (0, 1), 2, (-w / 2 + 0.025, w / 2 - 0.025), "van_body", params)]
    rim = np.array([0.55, 0.55, 0.57])
    for a_w in (l / 2 - max(nose, 0.8), -l / 2 + 0.2 * l):
        for b0, b1 in ((w / 2 - 0.22, w / 2), (-w / 2, -w / 2 + 0.22)):
            parts.append(prism(ngon((a_w, -r), r, 12), (0, 1), 2, (b0, b1), "tire",
                               dict(center=(a_w, -r), r=r, rim=rim)))
    return parts


def pedestrian_parts(h, w, l, rng) -> list[Part]:
    """A walking person: two swinging legs, torso, two arms, head (with hair)."""
    shirt, trousers = _cloth(rng), _cloth(rng) * 0.7
    skin = SKIN[rng.integers(len(SKIN))]
    hair = np.array([0.08, 0.06, 0.05]) * rng.uniform(0.8, 3.0)
    hip, shoulder = -0.48 * h, -0.81 * h
    stride = rng.uniform(0.0, max(l / 2 - 0.12, 0.01))
    face_a = rng.uniform(-0.02, 0.02)
    parts = []
    for sign, (b0, b1) in ((1, (0.01, 0.15)), (-1, (-0.15, -0.01))):
        foot = sign * stride
        parts.append(prism([(foot - 0.08, 0.0), (foot + 0.1, 0.0), (0.08, hip), (-0.08, hip)], (0, 1), 2,
                           (b0 * w / 0.66, b1 * w / 0.66), "cloth", dict(colour=trousers, seed=rng.uniform(0, 256, 2))))
    tb = w / 2 - 0.1
    parts.append(box_part(-0.13, 0.13, shoulder, hip + 0.02, -tb, tb, "cloth",
                          dict(colour=shirt, seed=rng.uniform(0, 256, 2))))
    for sign, (b0, b1) in ((-1, (tb + 0.005, w / 2 - 0.005)), (1, (-w / 2 + 0.005, -tb - 0.005))):
        hand = sign * stride * 0.6
        parts.append(prism([(-0.05, shoulder), (0.05, shoulder), (hand + 0.05, -0.45 * h), (hand - 0.05, -0.45 * h)],
                           (0, 1), 2, (b0, b1), "cloth", dict(colour=shirt * 0.9, seed=rng.uniform(0, 256, 2))))
    parts.append(prism(ngon((face_a, 0.0), 0.1, 8), (0, 2), 1, (-h, -0.86 * h), "head",
                       dict(skin=skin, hair=hair, top=-h)))
    return parts


def cyclist_parts(h, w, l, rng) -> list[Part]:
    """A cyclist: two spoked wheels, frame, leaning rider (torso, legs, arms, head)."""
    rw = float(np.clip(0.2 * l, 0.3, 0.36))
    frame_c = _cloth(rng)
    shirt, trousers = _cloth(rng), _cloth(rng) * 0.6
    skin = SKIN[rng.integers(len(SKIN))]
    aw = l / 2 - rw
    parts = []
    for a_c in (aw, -aw):
        parts.append(prism(ngon((a_c, -rw), rw, 12), (0, 1), 2, (-0.025, 0.025), "tire",
                           dict(center=(a_c, -rw), r=rw, rim=np.array([0.7, 0.7, 0.7])), cutout="spokes"))
    parts.append(prism([(-aw, -rw - 0.02), (aw, -rw - 0.02), (aw * 0.7, -2 * rw - 0.1), (-aw * 0.5, -2 * rw - 0.1)],
                       (0, 1), 2, (-0.03, 0.03), "cloth", dict(colour=frame_c, seed=rng.uniform(0, 256, 2))))
    hip, shoulder = -0.56 * h, -0.84 * h
    lean = rng.uniform(0.1, 0.25)
    parts.append(prism([(-aw * 0.5 - 0.12, hip), (-aw * 0.5 + 0.12, hip), (-aw * 0.5 + lean + 0.12, shoulder),
                        (-aw * 0.5 + lean - 0.12, shoulder)], (0, 1), 2, (-w / 2 + 0.12, w / 2 - 0.12), "cloth",
                       dict(colour=shirt, seed=rng.uniform(0, 256, 2))))
    for b0, b1 in ((0.03, w / 2 - 0.08), (-w / 2 + 0.08, -0.03)):
        parts.append(prism([(-aw * 0.5 - 0.08, hip), (-aw * 0.5 + 0.1, hip), (0.12, -rw - 0.05), (-0.04, -rw - 0.05)],
                           (0, 1), 2, (b0, b1), "cloth", dict(colour=trousers, seed=rng.uniform(0, 256, 2))))
    for b0, b1 in ((w / 2 - 0.12, w / 2 - 0.03), (-w / 2 + 0.03, -w / 2 + 0.12)):
        parts.append(prism([(-aw * 0.5 + lean - 0.05, shoulder), (-aw * 0.5 + lean + 0.05, shoulder),
                            (aw - 0.05, -0.62 * h), (aw - 0.15, -0.62 * h)], (0, 1), 2, (b0, b1), "cloth",
                           dict(colour=shirt * 0.9, seed=rng.uniform(0, 256, 2))))
    head_a = -aw * 0.5 + lean + 0.06
    parts.append(prism(ngon((head_a, 0.0), 0.1, 8), (0, 2), 1, (-h, -0.87 * h), "head",
                       dict(skin=skin, hair=_cloth(rng), top=-h)))
    return parts


def misc_parts(h, w, l, rng) -> list[Part]:
    """Clutter: a crate/container box or a barrel/bin, with painted stripes."""
    colour = _cloth(rng)
    params = dict(colour=colour, seed=rng.uniform(0, 256, 2), stripe=rng.uniform() < 0.5,
                  stripe_colour=_cloth(rng), h=h)
    if rng.uniform() < 0.5:
        r = min(w, l) / 2
        return [prism(ngon((0.0, 0.0), r, 10), (0, 2), 1, (-h, 0.0), "misc", params)]
    return [box_part(-l / 2, l / 2, -h, 0.0, -w / 2, w / 2, "misc", params)]


BUILDERS = {"Car": car_parts, "Van": van_parts, "Pedestrian": pedestrian_parts,
            "Cyclist": cyclist_parts, "Misc": misc_parts}


# ------------------------------------------------------------------------ materials

def _face_coords(p, n):
    """2D surface coordinates of points on faces with normals n (dominant axis)."""
    ax = np.abs(n).argmax(axis=1)
    u = np.where(ax == 2, p[:, 0], np.where(ax == 0, p[:, 2], p[:, 0]))
    v = np.where(ax == 1, p[:, 2], p[:, 1])
    return u, v


def _grain(p, n, seed, scale=24.0, tex="mid"):
    u, v = _face_coords(p, n)
    return sample(textures()[tex], u * scale + seed[0], v * scale + seed[1])


def _mat_car_body(p, n, part):
    q = part.params
    a, y, b = p[:, 0], p[:, 1], p[:, 2]
    col = np.broadcast_to(q["paint"], p.shape) * (1.0 + 0.05 * _grain(p, n, q["seed"]))[:, None]
    col = col.copy()
    w, l, hh, r = q["w"], q["l"], q["hh"], q["r"]
    side = np.abs(n[:, 2]) > 0.7
    front = n[:, 0] > 0.5
    rear = n[:, 0] < -0.5
    dark = np.zeros(len(p), dtype=bool)
    # wheel arches: the dark wells around the wheels on the sides
    for a_w in q["a_wheels"]:
        dark |= side & ((a - a_w) ** 2 + (y + r) ** 2 < (1.18 * r) ** 2)
    # door seams and the lower sill
    for a_s in (0.08 * l, -0.17 * l):
        dark |= side & (np.abs(a - a_s) < 0.012) & (y < -q["cb"] - 0.05)
    dark |= side & (y > -q["cb"] - 0.06)
    col[dark] *= 0.25
    handle = side & (np.abs(y + 0.8 * hh) < 0.02) & ((np.abs(a - 0.0 * l) < 0.07) | (np.abs(a + 0.25 * l) < 0.07))
    col[handle] *= 0.6
    # head lights, grille, plate; tail lights
    lamp_y = (y < -0.58 * hh) & (y > -0.76 * hh)
    lamps = np.abs(b) > 0.27 * w
    col[front & lamp_y & lamps & (np.abs(b) < 0.45 * w)] = (0.95, 0.95, 0.88)
    col[front & (np.abs(b) < 0.22 * w) & (y < -0.5 * hh) & (y > -0.72 * hh)] = (0.08, 0.08, 0.09)
    col[rear & lamp_y & lamps & (np.abs(b) < 0.46 * w)] = (0.75, 0.05, 0.04)
    plate = (np.abs(b) < 0.13 * w) & (y < -0.3 * hh) & (y > -0.43 * hh)
    col[(front | rear) & plate] = (0.92, 0.92, 0.9)
    col[n[:, 1] > 0.5] = (0.05, 0.05, 0.05)  # underside
    return col


def _glass(p, base, top, bottom):
    # sky reflection: lighter towards the top of the pane
    f = np.clip((p[:, 1] - bottom) / (top - bottom), 0.0, 1.0)[:, None]
    return base * (1.0 + 1.6 * f)


def _mat_car_cabin(p, n, part):
    q = part.params
    a, y, b = p[:, 0], p[:, 1], p[:, 2]
    h, hh, cw = q["h"], q["hh"], q["cw"]
    col = np.broadcast_to(q["paint"], p.shape) * (1.0 + 0.05 * _grain(p, n, q["seed"]))[:, None]
    col = col.copy()
    poly = q["poly"]  # rear-bottom, front-bottom, front-top, rear-top
    f = np.clip((y - (-h)) / (hh - h), 0.0, 1.0)  # 0 at roof, 1 at beltline
    a_front = poly[2, 0] + f * (poly[1, 0] - poly[2, 0])
    a_rear = poly[3, 0] + f * (poly[0, 0] - poly[3, 0])
    band = (y > -h + 0.06) & (y < -hh - 0.05)
    side = np.abs(n[:, 2]) > 0.7
    pillar_b = np.abs(a - 0.5 * (a_front + a_rear)) < 0.05
    glass_side = side & band & (a < a_front - 0.09) & (a > a_rear + 0.09) & ~pillar_b
    glass_end = (np.abs(n[:, 2]) < 0.7) & (n[:, 1] > -0.9) & band & (np.abs(b) < cw / 2 - 0.08)
    glass = glass_side | glass_end
    col[glass] = _glass(p[glass], q["glass"], -h, -hh)
    return col


def _mat_tire(p, n, part):
    q = part.params
    rho = np.hypot(p[:, 0] - q["center"][0], p[:, 1] - q["center"][1])
    col = np.tile(np.array([0.06, 0.06, 0.065]), (len(p), 1))
    cap = np.abs(n[:, 2]) > 0.9
    rim = cap & (rho < 0.62 * q["r"])
    ang = np.arctan2(p[:, 1] - q["center"][1], p[:, 0] - q["center"][0])
    spokes = np.cos(5 * ang) > 0.2
    col[rim] = q["rim"] * np.where(spokes[rim], 1.0, 0.45)[:, None]
    col[cap & (rho < 0.14 * q["r"])] = q["rim"] * 0.6
    return col


def _mat_van_body(p, n, part):
    q = part.params
    a, y, b = p[:, 0], p[:, 1], p[:, 2]
    w, l, h, hood = q["w"], q["l"], q["h"], q["hood"]
    col = np.broadcast_to(q["paint"], p.shape) * (1.0 + 0.05 * _grain(p, n, q["seed"]))[:, None]
    col = col.copy()
    side = np.abs(n[:, 2]) > 0.7
    band = (y < -hood - 0.12) & (y > -0.9 * h)
    front_cut = l / 2 - q["nose"] - 0.1 - q["ws"] * ((-y - hood) / (h - hood)).clip(0, 1)
    win = side & band & (a < front_cut) & (a > (-l / 2 + 0.2 if q["windows_all"] else 0.1 * l))
    win &= np.abs(((a - front_cut) % 1.1) - 0.05) > 0.06  # pillars between panes
    col[win] = _glass(p[win], q["glass"], -0.9 * h, -hood)
    slope = (n[:, 0] > 0.3) & (n[:, 1] < -0.3) & (np.abs(b) < w / 2 - 0.1) & (y < -hood - 0.08)
    col[slope] = _glass(p[slope], q["glass"], -h, -hood)
    for a_w in (l / 2 - max(q["nose"], 0.8), -l / 2 + 0.2 * l):
        col[side & ((a - a_w) ** 2 + (y + q["r"]) ** 2 < (1.15 * q["r"]) ** 2)] *= 0.25
    front, rear = n[:, 0] > 0.9, n[:, 0] < -0.9
    lamp_y = (y < -0.55 * hood) & (y > -0.75 * hood)
    col[front & lamp_y & (np.abs(b) > 0.3 * w) & (np.abs(b) < 0.45 * w)] = (0.95, 0.95, 0.88)
    col[rear & (np.abs(b) > 0.38 * w) & (y < -0.4 * hood) & (y > -0.9 * hood)] = (0.75, 0.05, 0.04)
    col[rear & (np.abs(b) < 0.01)] *= 0.3  # rear door split
    col[(front | rear) & (np.abs(b) < 0.12 * w) & (y < -0.3 * hood) & (y > -0.42 * hood)] = (0.92, 0.92, 0.9)
    return col


def _mat_cloth(p, n, part):
    q = part.params
    g = _grain(p, n, q["seed"], scale=40.0)
    return np.broadcast_to(q["colour"], p.shape) * (1.0 + 0.12 * g)[:, None]


def _mat_head(p, n, part):
    q = part.params
    col = np.tile(q["skin"], (len(p), 1))
    hair = (p[:, 1] < q["top"] + 0.05) | (n[:, 0] < -0.3)
    col[hair] = q["hair"]
    return col


def _mat_misc(p, n, part):
    q = part.params
    g = _grain(p, n, q["seed"], scale=30.0)
    col = np.broadcast_to(q["colour"], p.shape) * (1.0 + 0.15 * g)[:, None]
    col = col.copy()
    if q["stripe"]:
        s = ((-p[:, 1] / max(q["h"], 0.1)) * 4.0) % 1.0 < 0.35
        col[s] = q["stripe_colour"]
    return col


def _cut_spokes(p, part):
    q = part.params
    dx, dy = p[:, 0] - q["center"][0], p[:, 1] - q["center"][1]
    rho = np.hypot(dx, dy)
    ang = np.arctan2(dy, dx)
    spoke = np.abs(((ang * 8 / np.pi) % 1.0) - 0.5) > 0.42
    return (rho > 0.82 * q["r"]) | (rho < 0.1 * q["r"]) | spoke


MATERIALS = {"car_body": _mat_car_body, "car_cabin": _mat_car_cabin, "tire": _mat_tire,
             "van_body": _mat_van_body, "cloth": _mat_cloth, "head": _mat_head, "misc": _mat_misc}
CUTOUTS = {"spokes": _cut_spokes}
