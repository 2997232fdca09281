"""Rendering a `world.Scene`: the equirectangular RGB panorama of the preset's band and size,
its per-pixel class and depth, and the 64 x 64 x 8 ground truth (SPEC section 1 voxel frame,
QuadOcc range by default), all vectorised numpy, deterministic from the scene's seed.

Camera: the default calibration (`o3n calib` with no arguments: identity pose, full circle,
band [-60, +30] deg, 384 x 96); pixel centres are the rays of `scenes.rays` (SPEC section 2's
u, v at the pixel centre).

Ground truth, as MonoScene's SemanticKITTI labels (`LABEL[invalid] = 255`):
- the world's label of a voxel: its 3 x 3 x 3 sub-points are tested against the solids; it is
  occupied if any sub-point is, labelled by the majority class of its solid sub-points (ground
  sub-points count half, so an object standing in the lowest layer names it);
- observation, the analogue of SemanticKITTI's invalid mask: a LiDAR at the camera and at two
  more poses 3.5 m forward and back along the robot's path (QuadOcc's labels accumulate sweeps
  along the trajectory), 45 x 360 beams over the band. A voxel is observed if some pose sees
  a part of it (its centre, its top face or its near face, within 0.1 m of the range of the
  beams around it), or a beam's hit point lies in it. Unobserved voxels (inside solids, occluded from every pose, outside
  every pose's beams) are 255, empty or not;
- range: only the grid's own extent is labelled (objects beyond it are in the image, never in
  the labels); every voxel of the grid is in range;
- QuadOcc ids: `box`, `bench` and `pole` voxels are 255 (QuadOcc has no such class; unlabelled
  points are ignored), and keep their ids in the extended labels (`world.CLASSES`).
"""
import math

import numpy as np

from . import scenes, spec, world
from .world import ID

SUB = 3                   # sub-points per voxel edge
LIDAR_ROWS, LIDAR_COLS = 45, 360
LIDAR_POSES = ((0.0, 0.0, 0.0), (3.5, 0.0, 0.0), (-3.5, 0.0, 0.0))
SURFACE_MARGIN = 0.1
MAX_RANGE = 60.0


# ---------------------------------------------------------------- ray casting

def trace(scene, o, d, objects_only=False, any_hit=False):
    """Nearest hit of rays (o: 3 or N x 3, d: N x 3 unit). Returns t (inf = miss), index of
    the object hit (-1 ground, -2 nothing) and the normal."""
    n = len(d)
    o = np.broadcast_to(np.asarray(o, float), (n, 3))
    best = np.full(n, np.inf)
    who = np.full(n, -2, np.int32)
    normal = np.zeros((n, 3))
    if not objects_only:
        with np.errstate(divide="ignore", invalid="ignore"):
            tg = (scene.ground.z - o[:, 2]) / d[:, 2]
        ok = (d[:, 2] < 0) & (o[:, 2] > scene.ground.z) & (tg < MAX_RANGE)
        best = np.where(ok, tg, np.inf)
        who[ok] = -1
        normal[ok] = (0.0, 0.0, 1.0)
    # Bounding-sphere culling with matrix-vector products only: for the sphere (c, r),
    # tca = (c - o).d and |c - o|^2 = |c|^2 - 2 o.c + |o|^2.
    od = np.einsum("ij,ij->i", o, d)
    oo = np.einsum("ij,ij->i", o, o)
    for i, ob in enumerate(scene.objects):
        c, r = ob.bound()
        oc_c = o @ c
        tca = d @ c - od
        d2 = (c @ c) - 2 * oc_c + oo - tca * tca
        cand = np.nonzero((d2 <= r * r) & (tca + r > 0) & (tca - r < best))[0]
        if len(cand) == 0:
            continue
        t, nn = ob.intersect(o[cand], d[cand])
        closer = t < best[cand]
        sel = cand[closer]
        best[sel] = t[closer]
        who[sel] = i
        normal[sel] = nn[closer]
    return best, who, normal


# ---------------------------------------------------------------- textures

def _hash(i, j, k, seed):
    h = np.sin(i * 12.9898 + j * 78.233 + k * 37.719 + seed * 0.1234) * 43758.5453
    return h - np.floor(h)


def vnoise(p, freq, seed=0.0):
    """Value noise in [0, 1] at points p (N x 3), trilinear over a lattice of 1 / freq."""
    q = p * freq
    f = np.floor(q)
    t = q - f
    t = t * t * (3 - 2 * t)
    i, j, k = f[:, 0], f[:, 1], f[:, 2]
    out = 0.0
    for di in (0, 1):
        for dj in (0, 1):
            for dk in (0, 1):
                w = ((t[:, 0] if di else 1 - t[:, 0]) * (t[:, 1] if dj else 1 - t[:, 1])
                     * (t[:, 2] if dk else 1 - t[:, 2]))
                out = out + w * _hash(i + di, j + dj, k + dk, seed)
    return out


def _ground_albedo(scene, p):
    gr = scene.ground
    mat, cls = gr.classify(p[:, :2])
    col = np.zeros((len(p), 3))
    fine = vnoise(p, 6.0, 1.0)
    coarse = vnoise(p, 0.4, 2.0)
    for m, base in gr.colours.items():
        sel = mat == m
        if not sel.any():
            continue
        q = p[sel]
        if m == world.ASPHALT:
            k = 0.88 + 0.24 * fine[sel] * (0.7 + 0.3 * coarse[sel])
        elif m == world.PAVER:
            tile = 0.5
            line = ((q[:, 0] % tile) < 0.03) | ((q[:, 1] % tile) < 0.03)
            k = (0.9 + 0.2 * _hash(np.floor(q[:, 0] / tile), np.floor(q[:, 1] / tile), 0, 3.0)) \
                * np.where(line, 0.75, 1.0)
        elif m == world.GRASS:
            k = 0.7 + 0.45 * vnoise(q, 1.5, 4.0) + 0.15 * fine[sel]
        else:
            k = 0.75 + 0.4 * vnoise(q, 1.0, 5.0) + 0.1 * fine[sel]
        col[sel] = base * k[:, None]
    if gr.terrain_material == world.GRASS:       # dirt patches in grass
        patch = (mat == world.GRASS) & (coarse > 0.72)
        col[patch] = gr.colours[world.DIRT] * (0.8 + 0.3 * fine[patch])[:, None]
    if gr.markings:
        for (pt, u, w, _, _) in gr.roads:
            along, across = gr.road_coords(p[:, :2], (pt, u, w))
            centre = (np.abs(across) < 0.08) & ((along % 6.0) < 3.0)
            edge = np.abs(np.abs(across) - (w - 0.3)) < 0.06
            paint = (centre | edge) & (mat == world.ASPHALT)
            col[paint] = (215, 215, 200)
    return col, cls


def _object_albedo(scene, ob, p, n, light):
    base = np.broadcast_to(ob.colour, (len(p), 3)).astype(float)
    tex = ob.tex
    emit = np.zeros((len(p), 3))
    if tex == "plain":
        k = 0.95 + 0.1 * vnoise(p, 3.0, 7.0)
    elif tex in ("windows", "brick"):
        q = ob.to_local(p)
        nl = ob.to_local(np.c_[n[:, :2] + ob.c, n[:, 2]])      # rotate the normal
        s = np.where(np.abs(nl[:, 0]) > 0.5, q[:, 1], q[:, 0])
        z = p[:, 2] - ob.z0
        vertical = np.abs(n[:, 2]) < 0.5
        k = 0.92 + 0.16 * vnoise(p, 0.8, 8.0)
        if tex == "brick":
            mortar = ((z % 0.25) < 0.03) & vertical
            k = k * np.where(mortar, 0.7, 1.0)
        else:
            fz, fs = z % 3.2, (s + 100.0) % 2.6
            win = vertical & (fz > 0.9) & (fz < 2.3) & (fs > 0.5) & (fs < 1.9) & (z < ob.z1 - ob.z0 - 0.5)
            wid = _hash(np.floor(z / 3.2), np.floor((s + 100.0) / 2.6), np.sign(nl[:, 0] + 2 * nl[:, 1]),
                        float(ob.light["seed"] % 1000))
            glass = np.array([55, 70, 90]) * (0.8 + 0.4 * wid[:, None])
            base = np.where(win[:, None], glass, base)
            if light["kind"] == "night":
                lit = win & (wid > 0.6)
                emit[lit] = np.array([255, 215, 150]) * (0.55 + 0.3 * wid[lit, None])
            elif light["kind"] == "dusk":
                lit = win & (wid > 0.85)
                emit[lit] = np.array([255, 215, 150]) * 0.35
    elif tex == "car":
        z = p[:, 2] - ob.z0
        k = np.where(np.abs(z - 0.35 * (ob.z1 - ob.z0)) < 0.03, 0.6, 1.0) * (0.97 + 0.06 * vnoise(p, 4.0, 9.0))
    elif tex == "glass":
        k = 0.8 + 0.3 * vnoise(p, 2.0, 10.0)
    elif tex == "bark":
        k = 0.7 + 0.5 * vnoise(p * np.array([6.0, 6.0, 0.7]), 1.0, 11.0)
    elif tex == "leaf":
        k = 0.55 + 0.6 * vnoise(p, 2.5, 12.0) + 0.2 * vnoise(p, 9.0, 13.0)
    elif tex == "carton":
        q = ob.to_local(p)
        tape = (np.abs(q[:, 0]) < 0.05) & (n[:, 2] > 0.5)
        k = (0.9 + 0.15 * vnoise(p, 5.0, 14.0)) * np.where(tape, 1.25, 1.0)
    elif tex == "plank":
        q = ob.to_local(p)
        k = 0.85 + 0.25 * vnoise(q * np.array([0.5, 12.0, 12.0]), 1.0, 15.0)
    else:
        raise ValueError(tex)
    return base * k[:, None], emit


def _lamps(scene):
    out = []
    for ob in scene.objects:
        if ob.light and ob.light.get("lamp"):
            out.append(np.array([ob.c[0], ob.c[1], ob.z0 - 0.1]))
    return out


def shade(scene, o, d, t, who, normal):
    """RGB (float, 0..255 scale) of every ray."""
    L = scene.light
    n = len(d)
    hit = np.isfinite(t)
    p = o + np.where(hit, t, 0.0)[:, None] * d
    albedo = np.zeros((n, 3))
    emit = np.zeros((n, 3))
    cls = np.full(n, world.SKY, np.uint8)
    g = who == -1
    if g.any():
        albedo[g], cls[g] = _ground_albedo(scene, p[g])
    for i, ob in enumerate(scene.objects):
        sel = who == i
        if sel.any():
            albedo[sel], emit[sel] = _object_albedo(scene, ob, p[sel], normal[sel], L)
            cls[sel] = ob.cls
    # direct light: sun (with shadows) and, at night, street lamps
    light = np.broadcast_to(L["ambient"], (n, 3)).copy()
    ndl = (normal * L["sun"]).sum(-1)
    if L["kind"] != "night":
        lit = hit & (ndl > 0)
        idx = np.nonzero(lit)[0]
        if len(idx):
            ts, _, _ = trace(scene, p[idx] + 1e-3 * normal[idx], np.broadcast_to(L["sun"], (len(idx), 3)),
                             objects_only=True)
            vis = ~np.isfinite(ts)
            light[idx] += (ndl[idx] * vis)[:, None] * L["sun_colour"]
    else:
        for lp in _lamps(scene):
            v = lp - p
            dist2 = (v * v).sum(-1)
            l = v / np.sqrt(dist2)[:, None]
            c = np.clip((normal * l).sum(-1), 0, 1) * 2.2 / (1.0 + dist2 / 9.0)
            light += (c * hit)[:, None] * np.array([1.0, 0.82, 0.55])
        # the lamp heads glow
        for i, ob in enumerate(scene.objects):
            if ob.light and ob.light.get("lamp"):
                emit[who == i] = (255, 230, 170)
    col = albedo * light + emit
    # sky: horizon to zenith, a glow around the sun
    el = np.clip(d[:, 2], 0, 1)
    sky = L["horizon"] * (1 - el[:, None] ** 0.6) + L["zenith"] * el[:, None] ** 0.6
    if L["kind"] != "night":
        glow = np.clip((d * L["sun"]).sum(-1), 0, 1) ** 32
        sky = sky + glow[:, None] * np.array([255, 230, 190]) * 0.6
    col = np.where(hit[:, None], col, sky)
    fog = 1.0 - np.exp(-np.where(hit, t, MAX_RANGE) / L["fog_dist"])
    col = np.where(hit[:, None], col * (1 - fog[:, None]) + L["fog"] * fog[:, None], col)
    return col * L["exposure"], cls


def render(scene, h=spec.H, w=spec.W, band=spec.BAND_DEG):
    """(image u8 H x W x 3, class H x W u8 (extended ids, 255 sky), depth H x W f32 (metres
    along the ray, inf for sky)) of the scene from the camera at the origin."""
    d = scenes.rays(h, w, band).reshape(-1, 3)
    o = np.zeros((len(d), 3))
    t, who, normal = trace(scene, o, d)
    col, cls = shade(scene, o, d, t, who, normal)
    img = col.reshape(h, w, 3)
    # lens: a light [1 2 1] / 4 blur both ways (circular along W); sensor noise
    img = 0.25 * (np.roll(img, 1, 1) + np.roll(img, -1, 1)) + 0.5 * img
    img = np.concatenate([img[:1], img, img[-1:]], 0)
    img = 0.25 * (img[:-2] + img[2:]) + 0.5 * img[1:-1]
    g = np.random.default_rng([scene.seed, 1])
    img = img + g.normal(0, scene.light["noise"], img.shape)
    return (np.clip(np.round(img), 0, 255).astype(np.uint8), cls.reshape(h, w),
            t.reshape(h, w).astype(np.float32))


# ---------------------------------------------------------------- ground truth

def voxel_axes(z_min, scale=1):
    """Voxel-centre coordinates along x, y, z of the grid at 1/scale."""
    nx, ny, nz = spec.NX // scale, spec.NY // scale, spec.NZ // scale
    s = spec.VOXEL * scale
    return (spec.XY_MIN + (np.arange(nx) + 0.5) * s, spec.XY_MIN + (np.arange(ny) + 0.5) * s,
            z_min + (np.arange(nz) + 0.5) * s)


def world_labels(scene, z_min=spec.QUADOCC_Z[0]):
    """Extended class of every voxel (64 x 64 x 8) from the world's solids, before
    observation (see the module doc)."""
    nx, ny, nz, s = spec.NX, spec.NY, spec.NZ, spec.VOXEL
    off = (np.arange(SUB) + 0.5) / SUB
    xs = spec.XY_MIN + (np.arange(nx)[:, None] + off[None]).reshape(-1) * s
    ys = spec.XY_MIN + (np.arange(ny)[:, None] + off[None]).reshape(-1) * s
    zs = z_min + (np.arange(nz)[:, None] + off[None]).reshape(-1) * s
    nc = len(world.CLASSES)
    counts = np.zeros((nx, ny, nz, nc), np.float32)
    # ground: the sub-points below the plane, by the class of their (x, y)
    gx, gy = np.meshgrid(xs, ys, indexing="ij")
    _, gcls = scene.ground.classify(np.c_[gx.reshape(-1), gy.reshape(-1)])
    onehot = np.eye(nc, dtype=np.float32)[gcls].reshape(nx, SUB, ny, SUB, nc).sum((1, 3))
    below = (zs < scene.ground.z).reshape(nz, SUB).sum(1).astype(np.float32)
    counts += 0.5 * onehot[:, :, None, :] * below[None, None, :, None]
    for ob in scene.objects:
        lo, hi = ob.aabb()
        i0 = max(0, int(math.floor((lo[0] - spec.XY_MIN) / s)))
        i1 = min(nx, int(math.floor((hi[0] - spec.XY_MIN) / s)) + 1)
        j0 = max(0, int(math.floor((lo[1] - spec.XY_MIN) / s)))
        j1 = min(ny, int(math.floor((hi[1] - spec.XY_MIN) / s)) + 1)
        k0 = max(0, int(math.floor((lo[2] - z_min) / s)))
        k1 = min(nz, int(math.floor((hi[2] - z_min) / s)) + 1)
        if i0 >= i1 or j0 >= j1 or k0 >= k1:
            continue
        X, Y, Z = np.meshgrid(xs[i0 * SUB:i1 * SUB], ys[j0 * SUB:j1 * SUB], zs[k0 * SUB:k1 * SUB],
                              indexing="ij")
        inside = ob.inside(np.stack([X, Y, Z], -1)).astype(np.float32)
        inside = inside.reshape(i1 - i0, SUB, j1 - j0, SUB, k1 - k0, SUB).sum((1, 3, 5))
        counts[i0:i1, j0:j1, k0:k1, ob.cls] += inside
    occupied = counts.sum(-1) > 0
    return np.where(occupied, counts.argmax(-1), 0).astype(np.uint8)


def lidar_rays(rows=LIDAR_ROWS, cols=LIDAR_COLS, band=spec.BAND_DEG):
    return scenes.rays(rows, cols, band).reshape(-1, 3)


def observed(scene, z_min=spec.QUADOCC_Z[0], poses=LIDAR_POSES):
    """Which voxels the simulated LiDAR sweeps observe (64 x 64 x 8 bool): see the module
    doc. A voxel's test points are its centre, its top-face centre and its face centre towards
    the pose; one is seen when it lies before the range of the beams around it (the larger of
    the two rows straddling its elevation, in its column) plus SURFACE_MARGIN."""
    xs, ys, zs = voxel_axes(z_min)
    C = np.stack(np.meshgrid(xs, ys, zs, indexing="ij"), -1).reshape(-1, 3)
    obs = np.zeros(len(C), bool)
    d = lidar_rays()
    e_min, e_max = (math.radians(b) for b in spec.BAND_DEG)
    half = 0.49 * spec.VOXEL
    for pose in poses:
        pose = np.asarray(pose, float)
        if any(ob.inside(pose[None])[0] for ob in scene.objects):
            continue
        t, _, _ = trace(scene, pose, d)
        rng = t.reshape(LIDAR_ROWS, LIDAR_COLS)
        v = C - pose
        toward = -v[:, :2] / np.maximum(np.linalg.norm(v[:, :2], axis=1, keepdims=True), 1e-9)
        for off in (np.zeros_like(C), np.broadcast_to([0.0, 0.0, half], C.shape),
                    np.c_[half * toward, np.zeros(len(C))]):
            q = v + off
            dist = np.linalg.norm(q, axis=1)
            el = np.arcsin(np.clip(q[:, 2] / dist, -1, 1))
            az = np.arctan2(q[:, 1], q[:, 0])
            rowf = LIDAR_ROWS * (e_max - el) / (e_max - e_min) - 0.5   # row centres at integers
            col = np.floor(LIDAR_COLS * (math.pi - az) / (2 * math.pi)).astype(int) % LIDAR_COLS
            r0 = np.floor(rowf).astype(int)
            in_fov = (rowf >= -0.5) & (rowf <= LIDAR_ROWS - 0.5)
            ra = rng[np.clip(r0, 0, LIDAR_ROWS - 1), col]
            rb = rng[np.clip(r0 + 1, 0, LIDAR_ROWS - 1), col]
            obs |= in_fov & (dist < np.maximum(ra, rb) + SURFACE_MARGIN)
        # hit points, nudged into the surface they lie on
        fin = np.isfinite(t)
        pts = pose + (t[fin] + 0.05)[:, None] * d[fin]
        idx = voxel_index(pts, z_min)
        obs[idx[idx >= 0]] = True
    return obs.reshape(spec.NX, spec.NY, spec.NZ)


def voxel_index(p, z_min, scale=1):
    """Flat index (SPEC's x-major order) of the voxel holding each point, -1 outside."""
    s = spec.VOXEL * scale
    n = (spec.NX // scale, spec.NY // scale, spec.NZ // scale)
    i = np.floor((p[:, 0] - spec.XY_MIN) / s).astype(int)
    j = np.floor((p[:, 1] - spec.XY_MIN) / s).astype(int)
    k = np.floor((p[:, 2] - z_min) / s).astype(int)
    ok = (i >= 0) & (i < n[0]) & (j >= 0) & (j < n[1]) & (k >= 0) & (k < n[2])
    return np.where(ok, (i * n[1] + j) * n[2] + k, -1)


def ground_truth(scene, z_min=spec.QUADOCC_Z[0]):
    """(labels in QuadOcc ids, labels in extended ids): 64 x 64 x 8 u8, 255 = unobserved."""
    ext = world_labels(scene, z_min)
    ext = np.where(observed(scene, z_min), ext, 255).astype(np.uint8)
    lut = np.append(world.TO_QUADOCC, np.zeros(255 - len(world.TO_QUADOCC), np.uint8) + 255)
    lut = np.append(lut, 255).astype(np.uint8)
    return lut[ext], ext


def downsample(labels, k=2):
    """MonoScene's majority pooling by k: the majority of a block's labels other than 0 and
    255; else 0 if the block holds an empty voxel; else 255."""
    X, Y, Z = labels.shape
    b = labels.reshape(X // k, k, Y // k, k, Z // k, k).transpose(0, 2, 4, 1, 3, 5).reshape(
        X // k, Y // k, Z // k, -1)
    out = np.full(b.shape[:3], 255, np.uint8)
    has_empty = (b == 0).any(-1)
    out[has_empty] = 0
    sem = np.where((b != 0) & (b != 255), b, 0)
    nsem = (sem > 0).sum(-1)
    best = np.zeros(b.shape[:3], np.int32)
    bestc = np.zeros(b.shape[:3], np.int32)
    for c in np.unique(sem[sem > 0]):           # ascending: ties go to the smaller id
        cnt = (sem == c).sum(-1)
        better = cnt > bestc
        best[better] = c
        bestc[better] = cnt[better]
    out[nsem > 0] = best[nsem > 0]
    return out


def render_frame(seed, z_min=spec.QUADOCC_Z[0], dense=False):
    """One frame by seed: dict(image, cls, depth, labels, labels_ext, scene)."""
    scene = world.random_scene(seed, dense)
    img, cls, depth = render(scene)
    labels, ext = ground_truth(scene, z_min)
    return dict(image=img, cls=cls, depth=depth, labels=labels, labels_ext=ext, scene=scene)
