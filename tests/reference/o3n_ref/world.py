"""Procedural outdoor campus scenes in the spirit of QuadOcc (a quadruped robot on a campus),
deterministic from a seed (numpy's PCG64).

A scene is a flat ground split into road, sidewalk and terrain, and solid primitives
(oriented boxes, vertical cylinders, axis-aligned ellipsoids) making buildings, vehicles,
persons, trees and bushes, hedges, poles (street lamps), boxes and benches, plus lighting
(day, dusk or night). The voxel frame is SPEC section 1's: X forward, Y left, Z up, metres,
the camera at the origin; the ground plane sits `cam_height` below it (0.9 to 1.1 m, so it
always falls in the lowest voxel layer of the QuadOcc range z in [-1.2, 2.0]). Objects reach
30 m out, beyond the 12.8 m grid, so the panorama shows a full surrounding.

Classes (extended ids; 0..6 are QuadOcc's): see `CLASSES`. Sidewalks and plazas are paved
ground labelled `road` (QuadOcc's six classes have no sidewalk; a paved walkway is the
nearest), rendered with their own texture. `box`, `bench` and `pole` are outside QuadOcc's
six: their voxels are 255 (ignored) in the QuadOcc ground truth and keep their own ids in
the extended one, for open-vocabulary queries.

Every primitive offers `intersect(o, d) -> (t, normal)` for rays (N x 3 origins, N x 3 unit
directions; inf where missed) and `inside(p) -> mask` for points, both vectorised.
"""
import math

import numpy as np

CLASSES = ("empty", "vehicle", "person", "road", "building", "vegetation", "terrain",
           "box", "bench", "pole")
ID = {n: i for i, n in enumerate(CLASSES)}
EXTRA = ("box", "bench", "pole")
SKY = 255                         # semantic id of pixels that hit nothing
# Extended id -> QuadOcc id (SPEC section 1; 255 ignored).
TO_QUADOCC = np.array([0, 1, 2, 3, 4, 5, 6, 255, 255, 255], np.uint8)
WORLD_RADIUS = 30.0
LIGHTING = ("day", "dusk", "night")

# Ground materials (textures in render.py).
ASPHALT, PAVER, GRASS, DIRT = 0, 1, 2, 3


def _unit(v):
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


# ---------------------------------------------------------------- primitives

class Box:
    """Oriented box: footprint centre (cx, cy), half extents (hx, hy) along its yaw-rotated
    axes, z from z0 to z1."""
    kind = "box"

    def __init__(self, cls, centre, half, z0, z1, yaw, colour, tex="plain", light=None):
        self.cls, self.colour, self.tex, self.light = cls, np.asarray(colour, float), tex, light
        self.c = np.array([centre[0], centre[1]], float)
        self.half = np.array([half[0], half[1]], float)
        self.z0, self.z1, self.yaw = float(z0), float(z1), float(yaw)
        self.cs, self.sn = math.cos(yaw), math.sin(yaw)

    def bound(self):
        r = math.hypot(*self.half)
        centre = np.array([self.c[0], self.c[1], 0.5 * (self.z0 + self.z1)])
        return centre, math.hypot(r, 0.5 * (self.z1 - self.z0))

    def aabb(self):
        ex = abs(self.cs) * self.half[0] + abs(self.sn) * self.half[1]
        ey = abs(self.sn) * self.half[0] + abs(self.cs) * self.half[1]
        return (self.c[0] - ex, self.c[1] - ey, self.z0), (self.c[0] + ex, self.c[1] + ey, self.z1)

    def to_local(self, p):
        x, y = p[..., 0] - self.c[0], p[..., 1] - self.c[1]
        return np.stack([self.cs * x + self.sn * y, -self.sn * x + self.cs * y, p[..., 2]], -1)

    def inside(self, p):
        q = self.to_local(p)
        return ((np.abs(q[..., 0]) <= self.half[0]) & (np.abs(q[..., 1]) <= self.half[1])
                & (q[..., 2] >= self.z0) & (q[..., 2] <= self.z1))

    def intersect(self, o, d):
        ol = self.to_local(o)
        dl = np.stack([self.cs * d[:, 0] + self.sn * d[:, 1],
                       -self.sn * d[:, 0] + self.cs * d[:, 1], d[:, 2]], -1)
        lo = np.array([-self.half[0], -self.half[1], self.z0])
        hi = np.array([self.half[0], self.half[1], self.z1])
        with np.errstate(divide="ignore", invalid="ignore"):
            inv = 1.0 / dl
            t1 = (lo - ol) * inv
            t2 = (hi - ol) * inv
        tmin = np.nan_to_num(np.minimum(t1, t2), nan=-np.inf)
        tmax = np.nan_to_num(np.maximum(t1, t2), nan=np.inf)
        tn = tmin.max(-1)
        tf = tmax.min(-1)
        hit = (tn <= tf) & (tn > 1e-4)
        axis = tmin.argmax(-1)
        sgn = -np.sign(dl[np.arange(len(dl)), axis])
        nl = np.zeros_like(dl)
        nl[np.arange(len(dl)), axis] = sgn
        n = np.stack([self.cs * nl[:, 0] - self.sn * nl[:, 1],
                      self.sn * nl[:, 0] + self.cs * nl[:, 1], nl[:, 2]], -1)
        return np.where(hit, tn, np.inf), n


class Cylinder:
    """Vertical capped cylinder: axis at (cx, cy), radius r, z from z0 to z1."""
    kind = "cylinder"

    def __init__(self, cls, centre, r, z0, z1, colour, tex="plain", light=None):
        self.cls, self.colour, self.tex, self.light = cls, np.asarray(colour, float), tex, light
        self.c = np.array([centre[0], centre[1]], float)
        self.r, self.z0, self.z1 = float(r), float(z0), float(z1)

    def bound(self):
        centre = np.array([self.c[0], self.c[1], 0.5 * (self.z0 + self.z1)])
        return centre, math.hypot(self.r, 0.5 * (self.z1 - self.z0))

    def aabb(self):
        return ((self.c[0] - self.r, self.c[1] - self.r, self.z0),
                (self.c[0] + self.r, self.c[1] + self.r, self.z1))

    def inside(self, p):
        x, y = p[..., 0] - self.c[0], p[..., 1] - self.c[1]
        return (x * x + y * y <= self.r * self.r) & (p[..., 2] >= self.z0) & (p[..., 2] <= self.z1)

    def intersect(self, o, d):
        ox, oy = o[:, 0] - self.c[0], o[:, 1] - self.c[1]
        a = d[:, 0] ** 2 + d[:, 1] ** 2
        b = 2 * (ox * d[:, 0] + oy * d[:, 1])
        cc = ox * ox + oy * oy - self.r * self.r
        disc = b * b - 4 * a * cc
        with np.errstate(invalid="ignore", divide="ignore"):
            ts = (-b - np.sqrt(disc)) / (2 * a)
            zs = o[:, 2] + ts * d[:, 2]
            side = (disc >= 0) & (ts > 1e-4) & (zs >= self.z0) & (zs <= self.z1)
            # caps
            zc = np.where(d[:, 2] < 0, self.z1, self.z0)
            tc = (zc - o[:, 2]) / d[:, 2]
            xc, yc = ox + tc * d[:, 0], oy + tc * d[:, 1]
            cap = (tc > 1e-4) & (xc * xc + yc * yc <= self.r * self.r)
        t_side = np.where(side, ts, np.inf)
        t_cap = np.where(cap, tc, np.inf)
        t = np.minimum(t_side, t_cap)
        with np.errstate(invalid="ignore"):
            n_side = np.stack([(ox + ts * d[:, 0]) / self.r, (oy + ts * d[:, 1]) / self.r,
                               np.zeros_like(ts)], -1)
        n_cap = np.zeros_like(d)
        n_cap[:, 2] = np.where(d[:, 2] < 0, 1.0, -1.0)
        n = np.where((t_cap < t_side)[:, None], n_cap, np.nan_to_num(n_side))
        return t, n


class Ellipsoid:
    """Axis-aligned ellipsoid: centre (x, y, z), radii (rx, ry, rz)."""
    kind = "ellipsoid"

    def __init__(self, cls, centre, radii, colour, tex="plain", light=None):
        self.cls, self.colour, self.tex, self.light = cls, np.asarray(colour, float), tex, light
        self.c = np.asarray(centre, float)
        self.rad = np.asarray(radii, float)

    def bound(self):
        return self.c, float(self.rad.max())

    def aabb(self):
        return tuple(self.c - self.rad), tuple(self.c + self.rad)

    def inside(self, p):
        q = (p - self.c) / self.rad
        return (q * q).sum(-1) <= 1.0

    def intersect(self, o, d):
        oq = (o - self.c) / self.rad
        dq = d / self.rad
        a = (dq * dq).sum(-1)
        b = 2 * (oq * dq).sum(-1)
        cc = (oq * oq).sum(-1) - 1.0
        disc = b * b - 4 * a * cc
        with np.errstate(invalid="ignore"):
            t = (-b - np.sqrt(disc)) / (2 * a)
        hit = (disc >= 0) & (t > 1e-4)
        p = o + np.where(hit, t, 0)[:, None] * d
        n = _unit((p - self.c) / (self.rad ** 2) + 1e-12)
        return np.where(hit, t, np.inf), n


# ---------------------------------------------------------------- the ground

class Ground:
    """Flat ground at z = z; roads are straight strips (a point, a unit direction, a half
    width) with sidewalks of width s on their sides; plazas are paved rectangles."""

    def __init__(self, z, roads, plazas, terrain_material, colours, markings):
        self.z = float(z)
        self.roads = roads            # list of (p (2,), dir (2,), half_width, sidewalk_left, sidewalk_right)
        self.plazas = plazas          # list of Box-like footprints (centre, half, yaw)
        self.terrain_material = terrain_material
        self.colours = colours        # material -> rgb
        self.markings = markings

    def road_coords(self, xy, road):
        p, u, w = road[0], road[1], road[2]
        rel = xy - p
        along = rel @ u
        across = rel @ np.array([-u[1], u[0]])
        return along, across

    def classify(self, xy):
        """Material and extended class id of ground points (N x 2)."""
        mat = np.full(len(xy), self.terrain_material, np.int32)
        for (cx, cy, hx, hy, yaw) in self.plazas:
            cs, sn = math.cos(yaw), math.sin(yaw)
            x, y = xy[:, 0] - cx, xy[:, 1] - cy
            inside = (np.abs(cs * x + sn * y) <= hx) & (np.abs(-sn * x + cs * y) <= hy)
            mat[inside] = PAVER
        for road in self.roads:
            _, across = self.road_coords(xy, road)
            w, sl, sr = road[2], road[3], road[4]
            side = ((across > w) & (across <= w + sl)) | ((across < -w) & (across >= -w - sr))
            mat[side] = PAVER
        for road in self.roads:
            _, across = self.road_coords(xy, road)
            mat[np.abs(across) <= road[2]] = ASPHALT
        cls = np.where((mat == ASPHALT) | (mat == PAVER), ID["road"], ID["terrain"])
        return mat, cls.astype(np.uint8)


# ---------------------------------------------------------------- scene sampling

def _colour(g, base, jitter):
    return np.clip(np.asarray(base, float) + g.uniform(-jitter, jitter, 3), 0, 255)


BUILDING_COLOURS = [(200, 190, 170), (170, 80, 60), (150, 150, 155), (225, 215, 190),
                    (120, 110, 100), (190, 170, 120), (90, 100, 115), (235, 235, 230)]
CAR_COLOURS = [(200, 20, 20), (20, 40, 160), (230, 230, 230), (30, 30, 30), (150, 155, 160),
               (20, 110, 60), (230, 180, 20), (100, 50, 20), (60, 90, 140)]
CLOTHES = [(30, 30, 40), (200, 40, 40), (40, 70, 160), (230, 230, 230), (60, 120, 60),
           (160, 120, 60), (240, 180, 30), (120, 40, 120), (90, 90, 90)]
SKIN = [(235, 200, 170), (200, 150, 110), (150, 100, 70), (100, 65, 45)]
BOX_COLOURS = [(176, 132, 80), (150, 110, 60), (30, 90, 170), (200, 60, 30), (60, 140, 70),
               (210, 200, 60)]


class Scene:
    """Everything needed to render a scene and its ground truth."""

    def __init__(self, seed, ground, objects, light):
        self.seed, self.ground, self.objects, self.light = seed, ground, objects, light

    def classes_present(self):
        ids = {o.cls for o in self.objects}
        return sorted(CLASSES[i] for i in ids)


def _lighting(g, kind):
    if kind == "day":
        el, col, amb = g.uniform(25, 70), np.array([1.0, 0.97, 0.9]), g.uniform(0.35, 0.5)
        zenith, horizon = _colour(g, (70, 130, 220), 20), _colour(g, (190, 210, 235), 15)
        fog, exposure = horizon, g.uniform(0.9, 1.1)
        amb_col = np.array([0.9, 0.95, 1.05])
    elif kind == "dusk":
        el, col, amb = g.uniform(3, 12), np.array([1.0, 0.62, 0.35]), g.uniform(0.2, 0.3)
        zenith, horizon = _colour(g, (60, 60, 130), 20), _colour(g, (240, 150, 90), 20)
        fog, exposure = horizon * 0.8, g.uniform(0.9, 1.2)
        amb_col = np.array([0.95, 0.85, 1.0])
    else:
        el, col, amb = 40.0, np.array([0.0, 0.0, 0.0]), g.uniform(0.06, 0.12)
        zenith, horizon = _colour(g, (8, 10, 25), 5), _colour(g, (30, 30, 45), 8)
        fog, exposure = horizon, g.uniform(1.0, 1.4)
        amb_col = np.array([0.7, 0.8, 1.1])
    az = g.uniform(-math.pi, math.pi)
    el = math.radians(el)
    sun = np.array([math.cos(el) * math.cos(az), math.cos(el) * math.sin(az), math.sin(el)])
    return dict(kind=kind, sun=sun, sun_colour=col, ambient=amb * amb_col, zenith=zenith,
                horizon=horizon, fog=fog, fog_dist=g.uniform(60, 140) if kind != "night" else 40.0,
                exposure=exposure, noise=3.0 if kind != "night" else 6.0)


def random_scene(seed, dense=False):
    """The scene of a seed. `dense` (the training split `dense`, TRAINING.md) draws more of the
    small objects: vehicles 4 to 12 (0 to 8), persons 4 to 14 (0 to 10), boxes 3 to 8 (0 to 4)
    and benches 1 to 3 (0 to 2); the other draws are as without it."""
    g = np.random.default_rng(seed)
    kind = LIGHTING[int(g.choice(3, p=[0.5, 0.25, 0.25]))]
    light = _lighting(g, kind)
    gz = -g.uniform(0.9, 1.1)

    # --- ground layout
    roads = []
    layout = g.choice(4, p=[0.45, 0.3, 0.1, 0.15])   # one road, crossing, two parallel, none
    phi = g.uniform(0, math.pi)
    if layout in (0, 1, 2):
        n_roads = 1 if layout == 0 else 2
        for k in range(n_roads):
            a = phi if (k == 0 or layout == 2) else phi + math.pi / 2 + g.uniform(-0.3, 0.3)
            u = np.array([math.cos(a), math.sin(a)])
            nrm = np.array([-u[1], u[0]])
            off = g.uniform(-9, 9) if k == 0 else g.uniform(-12, 12)
            if layout == 2 and k == 1:
                off = roads[0][5] + g.choice([-1, 1]) * g.uniform(13, 20)
            w = g.uniform(2.5, 4.5)
            sl = g.uniform(1.5, 3.0) if g.random() < 0.85 else 0.0
            sr = g.uniform(1.5, 3.0) if g.random() < 0.85 else 0.0
            roads.append((off * nrm, u, w, sl, sr, off))
    plazas = []
    if g.random() < 0.3 or layout == 3:
        plazas.append((g.uniform(-8, 8), g.uniform(-8, 8), g.uniform(3, 8), g.uniform(3, 8),
                       g.uniform(0, math.pi)))
    terrain = GRASS if g.random() < 0.7 else DIRT
    colours = {
        ASPHALT: _colour(g, (75, 75, 80), 12),
        PAVER: _colour(g, g.choice([(170, 165, 155), (185, 160, 140), (150, 150, 150)]), 12),
        GRASS: _colour(g, (70, 125, 45), 18),
        DIRT: _colour(g, (135, 110, 80), 15),
    }
    ground = Ground(gz, [r[:5] for r in roads], plazas, terrain, colours, g.random() < 0.8)

    objects = []
    taken = [(0.0, 0.0, 1.0)]         # (x, y, radius): the robot's own footprint

    def free(x, y, r):
        return all((x - a) ** 2 + (y - b) ** 2 >= (r + c) ** 2 for a, b, c in taken)

    def ground_cls(pts):
        return ground.classify(np.asarray(pts, float).reshape(-1, 2))[1]

    def place(r, want, rmin=1.5, rmax=WORLD_RADIUS - 2, tries=30, pts=None):
        """A free spot at distance rmin..rmax whose ground class is in `want`."""
        for _ in range(tries):
            rr = math.sqrt(g.uniform(rmin ** 2, rmax ** 2))
            a = g.uniform(-math.pi, math.pi)
            x, y = rr * math.cos(a), rr * math.sin(a)
            if not free(x, y, r):
                continue
            probe = [(x, y)] if pts is None else [(x + px, y + py) for px, py in pts]
            if np.all(np.isin(ground_cls(probe), want)):
                taken.append((x, y, r))
                return x, y
        return None

    def road_yaw():
        if not roads:
            return g.uniform(0, math.pi)
        r = roads[int(g.integers(len(roads)))]
        return math.atan2(r[1][1], r[1][0])

    terrain_only = [ID["terrain"]]
    any_ground = [ID["terrain"], ID["road"]]

    # --- buildings: on terrain, footprints aligned with the roads
    for _ in range(int(g.integers(2, 8))):
        yaw = road_yaw() + (0 if g.random() < 0.8 else g.uniform(0, math.pi))
        hx, hy = g.uniform(3, 10), g.uniform(2.5, 7.5)
        cs, sn = math.cos(yaw), math.sin(yaw)
        corners = [(sx * hx * cs - sy * hy * sn, sx * hx * sn + sy * hy * cs)
                   for sx in (-1, 0, 1) for sy in (-1, 0, 1)]
        spot = place(math.hypot(hx, hy), terrain_only, rmin=2 + math.hypot(hx, hy), rmax=24,
                     pts=corners)
        if spot is None:
            continue
        h = g.uniform(4, 18)
        col = _colour(g, BUILDING_COLOURS[int(g.integers(len(BUILDING_COLOURS)))], 15)
        tex = "windows" if g.random() < 0.8 else "brick"
        objects.append(Box(ID["building"], spot, (hx, hy), gz, gz + h, yaw, col, tex,
                           light=dict(seed=int(g.integers(1 << 30)))))

    # --- vehicles: on roads, along their direction (driving or parked)
    for _ in range(int(g.integers(4, 13) if dense else g.integers(0, 9)) if roads else 0):
        yaw = road_yaw() + (math.pi if g.random() < 0.5 else 0.0)
        big = g.random() < 0.2
        L, Wd = (g.uniform(5.0, 7.5), g.uniform(2.0, 2.5)) if big else (g.uniform(3.8, 4.9), g.uniform(1.65, 1.95))
        H = g.uniform(2.2, 3.0) if big else g.uniform(1.35, 1.65)
        cs, sn = math.cos(yaw), math.sin(yaw)
        pts = [(sx * L / 2 * cs, sx * L / 2 * sn) for sx in (-1, 0, 1)]
        spot = place(L / 2, [ID["road"]], rmin=2.5, rmax=18, pts=pts)
        if spot is None:
            continue
        col = _colour(g, CAR_COLOURS[int(g.integers(len(CAR_COLOURS)))], 10)
        clear = 0.3
        # wheels band (dark), body, cabin (glass)
        objects.append(Box(ID["vehicle"], spot, (L / 2 - 0.4, Wd / 2 - 0.05), gz, gz + clear + 0.1, yaw,
                           (25, 25, 25)))
        body_top = gz + (H * 0.55 if not big else H)
        objects.append(Box(ID["vehicle"], spot, (L / 2, Wd / 2), gz + clear, body_top, yaw, col, "car"))
        if not big:
            off = g.uniform(-0.3, 0.1) * L / 2
            c2 = (spot[0] + off * cs, spot[1] + off * sn)
            objects.append(Box(ID["vehicle"], c2, (L * 0.27, Wd / 2 - 0.08), body_top, gz + H, yaw,
                               col * 0.5 + np.array([40, 50, 60]) * 0.5, "glass"))

    # --- persons
    for _ in range(int(g.integers(4, 15) if dense else g.integers(0, 11))):
        spot = place(0.4, any_ground, rmin=1.2, rmax=16)
        if spot is None:
            continue
        h = g.uniform(1.5, 1.9)
        r = g.uniform(0.17, 0.24)
        legs = _colour(g, CLOTHES[int(g.integers(len(CLOTHES)))], 15)
        top = _colour(g, CLOTHES[int(g.integers(len(CLOTHES)))], 15)
        skin = _colour(g, SKIN[int(g.integers(len(SKIN)))], 10)
        objects.append(Cylinder(ID["person"], spot, r * 0.8, gz, gz + 0.47 * h, legs))
        objects.append(Cylinder(ID["person"], spot, r, gz + 0.47 * h, gz + 0.86 * h, top))
        objects.append(Ellipsoid(ID["person"], (spot[0], spot[1], gz + 0.93 * h),
                                 (0.1, 0.1, 0.07 * h + 0.01), skin))

    # --- vegetation: trees, bushes, hedges on terrain
    leaf = lambda: _colour(g, (50 + g.uniform(-10, 30), 110 + g.uniform(-20, 30), 35), 10)
    for _ in range(int(g.integers(2, 11))):
        spot = place(1.2, terrain_only, rmin=2.0)
        if spot is None:
            continue
        th = g.uniform(1.6, 3.2)
        objects.append(Cylinder(ID["vegetation"], spot, g.uniform(0.12, 0.28), gz, gz + th + 0.5,
                                _colour(g, (95, 70, 45), 12), "bark"))
        rh, rv = g.uniform(1.2, 2.8), g.uniform(1.1, 2.4)
        objects.append(Ellipsoid(ID["vegetation"], (spot[0], spot[1], gz + th + rv * 0.8),
                                 (rh, rh * g.uniform(0.85, 1.15), rv), leaf(), "leaf"))
    for _ in range(int(g.integers(2, 13))):
        r = g.uniform(0.4, 1.2)
        spot = place(r, terrain_only, rmin=1.5)
        if spot is None:
            continue
        objects.append(Ellipsoid(ID["vegetation"], (spot[0], spot[1], gz + r * 0.6),
                                 (r, r * g.uniform(0.8, 1.3), r * g.uniform(0.6, 1.0)), leaf(), "leaf"))
    for _ in range(int(g.integers(0, 4))):
        yaw = road_yaw()
        L = g.uniform(3, 10)
        cs, sn = math.cos(yaw), math.sin(yaw)
        pts = [(s * L / 2 * cs, s * L / 2 * sn) for s in (-1, -0.5, 0, 0.5, 1)]
        spot = place(L / 2, terrain_only, rmin=2.5, pts=pts)
        if spot is None:
            continue
        objects.append(Box(ID["vegetation"], spot, (L / 2, g.uniform(0.3, 0.55)), gz,
                           gz + g.uniform(0.6, 1.3), yaw, leaf(), "leaf"))

    # --- poles (street lamps) beside the roads
    for _ in range(int(g.integers(1, 7))):
        spot = place(0.3, any_ground, rmin=1.5)
        if spot is None:
            continue
        h = g.uniform(3.5, 6.0)
        grey = _colour(g, (110, 110, 115), 20)
        objects.append(Cylinder(ID["pole"], spot, g.uniform(0.06, 0.12), gz, gz + h, grey))
        objects.append(Box(ID["pole"], spot, (0.25, 0.15), gz + h, gz + h + 0.15, g.uniform(0, math.pi),
                           grey, light=dict(lamp=True)))

    # --- boxes (open-vocabulary class): crates and cartons on the ground
    n_boxes = g.integers(3, 9) if dense else g.choice([0, 1, 2, 3, 4], p=[0.3, 0.25, 0.2, 0.15, 0.1])
    for _ in range(int(n_boxes)):
        s = g.uniform(0.45, 1.2)
        spot = place(s, any_ground, rmin=1.5, rmax=14)
        if spot is None:
            continue
        objects.append(Box(ID["box"], spot, (s / 2 * g.uniform(0.8, 1.2), s / 2 * g.uniform(0.8, 1.2)),
                           gz, gz + s * g.uniform(0.7, 1.1), g.uniform(0, math.pi),
                           _colour(g, BOX_COLOURS[int(g.integers(len(BOX_COLOURS)))], 15), "carton"))

    # --- benches (open-vocabulary class)
    for _ in range(int(g.integers(1, 4) if dense else g.choice([0, 1, 2], p=[0.5, 0.35, 0.15]))):
        L = g.uniform(1.4, 1.9)
        spot = place(L / 2 + 0.2, any_ground, rmin=1.5, rmax=14)
        if spot is None:
            continue
        yaw = g.uniform(0, math.pi)
        cs, sn = math.cos(yaw), math.sin(yaw)
        wood = _colour(g, (140, 95, 55), 20)
        metal = _colour(g, (50, 50, 55), 10)
        seat = g.uniform(0.42, 0.48)
        for s in (-1, 1):
            leg = (spot[0] + s * (L / 2 - 0.1) * cs, spot[1] + s * (L / 2 - 0.1) * sn)
            objects.append(Box(ID["bench"], leg, (0.04, 0.22), gz, gz + seat, yaw, metal))
        objects.append(Box(ID["bench"], spot, (L / 2, 0.23), gz + seat, gz + seat + 0.06, yaw, wood, "plank"))
        back = (spot[0] + 0.2 * sn, spot[1] - 0.2 * cs)
        objects.append(Box(ID["bench"], back, (L / 2, 0.03), gz + seat + 0.1, gz + seat + 0.5, yaw, wood, "plank"))
    return Scene(seed, ground, objects, light)
