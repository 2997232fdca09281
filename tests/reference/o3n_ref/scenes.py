"""A small equirectangular ray caster for test scenes: ground, sky, boxes and vertical
cylinders with distinct colours and Lambert shading, in the preset's band and size.
Deterministic from a seed (numpy's PCG64)."""
import math

import numpy as np

from . import spec

GROUND_Z = -1.0          # the camera sits 1 m above the ground, at the voxel-frame origin
SUN = np.array([0.4, -0.3, 0.87]) / np.linalg.norm([0.4, -0.3, 0.87])
PALETTE = np.array([
    [200, 60, 50], [60, 120, 210], [230, 190, 40], [40, 160, 90], [150, 80, 170],
    [240, 120, 30], [90, 200, 210], [180, 180, 180], [120, 70, 40], [250, 110, 160],
], dtype=np.float64)


def rays(h=spec.H, w=spec.W, band=spec.BAND_DEG):
    """Unit ray per pixel centre: theta = pi - (u + .5) 2pi / W, e = e_max - (v + .5) de / H."""
    e_min, e_max = (b * math.pi / 180.0 for b in band)
    u = np.arange(w) + 0.5
    v = np.arange(h) + 0.5
    theta = math.pi - u * 2 * math.pi / w
    e = e_max - v * (e_max - e_min) / h
    th, ee = np.meshgrid(theta, e)
    return np.stack([np.cos(ee) * np.cos(th), np.cos(ee) * np.sin(th), np.sin(ee)], axis=-1)


def random_scene(seed):
    g = np.random.default_rng(seed)
    objs = []
    colours = g.permutation(len(PALETTE))
    n_box, n_cyl = int(g.integers(3, 7)), int(g.integers(2, 5))
    for i in range(n_box + n_cyl):
        r = g.uniform(2.5, 11.0)
        a = g.uniform(-math.pi, math.pi)
        c = (r * math.cos(a), r * math.sin(a))
        col = PALETTE[colours[i % len(colours)]]
        if i < n_box:
            objs.append(dict(kind="box", centre=c, half=(g.uniform(0.3, 1.5), g.uniform(0.3, 1.5)),
                             height=g.uniform(0.5, 2.8), yaw=g.uniform(0, math.pi), colour=col))
        else:
            objs.append(dict(kind="cylinder", centre=c, radius=g.uniform(0.2, 0.8),
                             height=g.uniform(0.8, 2.9), colour=col))
    ground = np.array([110, 105, 95]) + g.uniform(-20, 20, 3)
    sky = (np.array([120, 170, 235]) + g.uniform(-15, 15, 3), np.array([215, 225, 240]))
    return dict(objects=objs, ground=ground, sky=sky)


def _hit_box(o, d, ob):
    cx, cy = ob["centre"]
    c, s = math.cos(-ob["yaw"]), math.sin(-ob["yaw"])
    px, py = o[0] - cx, o[1] - cy
    dl = np.stack([c * d[..., 0] - s * d[..., 1], s * d[..., 0] + c * d[..., 1], d[..., 2]], -1)
    ol = np.array([c * px - s * py, s * px + c * py, o[2]])
    lo = np.array([-ob["half"][0], -ob["half"][1], GROUND_Z])
    hi = np.array([ob["half"][0], ob["half"][1], GROUND_Z + ob["height"]])
    with np.errstate(divide="ignore", invalid="ignore"):
        t1 = (lo - ol) / dl
        t2 = (hi - ol) / dl
    tmin = np.minimum(t1, t2)
    tmax = np.maximum(t1, t2)
    tn = np.nanmax(tmin, axis=-1)
    tf = np.nanmin(tmax, axis=-1)
    hit = (tn <= tf) & (tn > 1e-6)
    axis = np.nanargmax(tmin, axis=-1)
    nl = np.zeros(d.shape)
    np.put_along_axis(nl, axis[..., None], 1.0, axis=-1)
    sign = -np.sign(np.take_along_axis(dl, axis[..., None], axis=-1))
    nl = nl * sign
    # back to the world frame (rotate by +yaw)
    cw, sw = math.cos(ob["yaw"]), math.sin(ob["yaw"])
    n = np.stack([cw * nl[..., 0] - sw * nl[..., 1], sw * nl[..., 0] + cw * nl[..., 1], nl[..., 2]], -1)
    return np.where(hit, tn, np.inf), n


def _hit_cylinder(o, d, ob):
    cx, cy = ob["centre"]
    r, top = ob["radius"], GROUND_Z + ob["height"]
    ox, oy = o[0] - cx, o[1] - cy
    a = d[..., 0] ** 2 + d[..., 1] ** 2
    b = 2 * (ox * d[..., 0] + oy * d[..., 1])
    cc = ox * ox + oy * oy - r * r
    disc = b * b - 4 * a * cc
    with np.errstate(invalid="ignore", divide="ignore"):
        t = (-b - np.sqrt(disc)) / (2 * a)
    z = o[2] + t * d[..., 2]
    side = (disc >= 0) & (t > 1e-6) & (z >= GROUND_Z) & (z <= top)
    with np.errstate(divide="ignore", invalid="ignore"):
        tc = (top - o[2]) / d[..., 2]
    xc, yc = ox + tc * d[..., 0], oy + tc * d[..., 1]
    cap = (tc > 1e-6) & (xc * xc + yc * yc <= r * r)
    t_side = np.where(side, t, np.inf)
    t_cap = np.where(cap, tc, np.inf)
    tt = np.minimum(t_side, t_cap)
    n_side = np.stack([(ox + t * d[..., 0]) / r, (oy + t * d[..., 1]) / r, np.zeros_like(t)], -1)
    n_cap = np.broadcast_to(np.array([0.0, 0.0, 1.0]), d.shape)
    n = np.where((t_cap < t_side)[..., None], n_cap, n_side)
    return tt, np.nan_to_num(n)


def render(scene, h=spec.H, w=spec.W, band=spec.BAND_DEG):
    """u8 H x W x 3 panorama of the scene, camera at the origin looking along +X."""
    d = rays(h, w, band)
    o = np.zeros(3)
    sky_t = np.clip(d[..., 2] * 2.0, 0, 1)[..., None]
    img = scene["sky"][1] * (1 - sky_t) + scene["sky"][0] * sky_t
    best = np.full(d.shape[:2], np.inf)
    with np.errstate(divide="ignore"):
        tg = np.where(d[..., 2] < 0, GROUND_Z / d[..., 2], np.inf)
    gp = np.where(np.isfinite(tg)[..., None], d * np.where(np.isfinite(tg), tg, 0)[..., None], 0)
    checker = ((np.floor(gp[..., 0]) + np.floor(gp[..., 1])) % 2 == 0)
    ground = scene["ground"] * np.where(checker, 1.0, 0.85)[..., None] * (0.35 + 0.65 * SUN[2])
    hit = np.isfinite(tg)
    img = np.where(hit[..., None], ground, img)
    best = np.where(hit, tg, best)
    for ob in scene["objects"]:
        t, n = (_hit_box if ob["kind"] == "box" else _hit_cylinder)(o, d, ob)
        closer = t < best
        shade = 0.35 + 0.65 * np.clip((n * SUN).sum(-1), 0, 1)
        img = np.where(closer[..., None], ob["colour"] * shade[..., None], img)
        best = np.where(closer, t, best)
    fog = np.clip(np.where(np.isfinite(best), best, 60.0) / 60.0, 0, 1)[..., None] * 0.3
    img = img * (1 - fog) + np.array([200, 205, 215]) * fog
    return np.clip(np.round(img), 0, 255).astype(np.uint8)


def render_seed(seed):
    return render(random_scene(seed))
