"""Calibration and its lookup tables (SPEC sections 2, 5, 8), in f64 with Python's `math`
(the C library's atan2 / sin / cos / sqrt, the same the Rust host calls), element by element,
in exactly the order written in docs/ARCHITECTURE.md, so that the Rust host's tables are
bit-identical.

Tables:
- FLoSP cube (32 x 32 x 4 centres at scale 2) and FLoSP cylinder (32 x 90 x 8 centres):
  full-resolution pixel u, v (int32, 0 where out of view) and the in-view mask (uint8). At
  feature scale 1/k the pixel is (u div k, v div k).
- Polar-to-cube for l2 (16 x 16 x 2 centres on the stage-1 grid) and l3 (8 x 8 x 1 on the
  stage-2 grid): the flat polar cell `ir * P + ip` (int32, -1 where r >= 12.8 m) and the height
  slot iz (int32).
"""
import math
from dataclasses import dataclass, field

import numpy as np

from . import spec

EPS = 1e-6
TWO_PI = 2.0 * math.pi


def rad(deg):
    return deg * math.pi / 180.0


@dataclass
class Calibration:
    """Camera frame from voxel frame: q = R p + t, R from yaw/pitch/roll as nalgebra's
    `Rotation3::from_euler_angles(roll, pitch, yaw)`; azimuth range in the camera frame."""
    band_deg: tuple = spec.BAND_DEG
    fov_deg: float = 360.0                    # forward-centred azimuth range; 360 = full circle
    rotation_deg: tuple = (0.0, 0.0, 0.0)     # yaw, pitch, roll
    translation: tuple = (0.0, 0.0, 0.0)
    z_min: float = spec.QUADOCC_Z[0]
    height: int = spec.H
    width: int = spec.W

    def to_json(self):
        return {
            "band_deg": list(self.band_deg), "fov_deg": self.fov_deg,
            "rotation_deg": list(self.rotation_deg), "translation": list(self.translation),
            "z_min": self.z_min, "height": self.height, "width": self.width,
        }

    @classmethod
    def from_json(cls, d):
        return cls(tuple(d["band_deg"]), d["fov_deg"], tuple(d["rotation_deg"]),
                   tuple(d["translation"]), d["z_min"], d["height"], d["width"])

    def rotation(self):
        yaw, pitch, roll = (rad(a) for a in self.rotation_deg)
        sr, cr = math.sin(roll), math.cos(roll)
        sp, cp = math.sin(pitch), math.cos(pitch)
        sy, cy = math.sin(yaw), math.cos(yaw)
        # nalgebra's Rotation3::from_euler_angles, term by term, left to right.
        return (
            (cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr),
            (sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr),
            (-sp, cp * sr, cp * cr),
        )


def _to_camera(R, t, p):
    return tuple(R[i][0] * p[0] + R[i][1] * p[1] + R[i][2] * p[2] + t[i] for i in range(3))


def project(cal, R, p):
    """Voxel-frame point -> (u, v, in_view) on the full-resolution panorama (SPEC section 2)."""
    x, y, z = _to_camera(R, cal.translation, p)
    theta = math.atan2(y, x)
    e = math.atan2(z, math.sqrt(x * x + y * y))
    e_min, e_max = rad(cal.band_deg[0]), rad(cal.band_deg[1])
    ok = e_min <= e <= e_max
    if cal.fov_deg < 360.0:
        a_min, a_max = rad(-cal.fov_deg / 2.0), rad(cal.fov_deg / 2.0)
        ok = ok and (theta - a_min) % TWO_PI <= (a_max - a_min) % TWO_PI
    if not ok:
        return 0, 0, 0
    W, H = cal.width, cal.height
    u = math.floor(W * (math.pi - theta) / TWO_PI + EPS) % W
    v = min(H - 1, math.floor(H * (e_max - e) / (e_max - e_min) + EPS))
    return u, v, 1


def cube_centre(cal, ix, iy, iz, scale):
    s = spec.VOXEL * scale
    return (spec.XY_MIN + (ix + 0.5) * s, spec.XY_MIN + (iy + 0.5) * s, cal.z_min + (iz + 0.5) * s)


def cylinder_centre(cal, ir, ip, iz, R, P):
    r = (ir + 0.5) * spec.CYL_RANGE / R
    th = -math.pi + (ip + 0.5) * TWO_PI / P
    z = cal.z_min + (iz + 0.5) * spec.Z_EXTENT / spec.CYL_Z
    return (r * math.cos(th), r * math.sin(th), z)


def flosp_tables(cal):
    """FLoSP voxel -> pixel tables for the cube (scale 2) and the stage-1 cylinder."""
    R = cal.rotation()
    out = {}
    cx, cy, cz = spec.cube_dims(spec.CUBE_SCALE)
    u = np.zeros((cx, cy, cz), np.int32)
    v = np.zeros_like(u)
    m = np.zeros((cx, cy, cz), np.uint8)
    for ix in range(cx):
        for iy in range(cy):
            for iz in range(cz):
                u[ix, iy, iz], v[ix, iy, iz], m[ix, iy, iz] = project(
                    cal, R, cube_centre(cal, ix, iy, iz, spec.CUBE_SCALE))
    out.update(flosp_cube_u=u, flosp_cube_v=v, flosp_cube_mask=m)
    r1, p1 = spec.CYL1
    u = np.zeros((r1, p1, spec.CYL_Z), np.int32)
    v = np.zeros_like(u)
    m = np.zeros((r1, p1, spec.CYL_Z), np.uint8)
    for ir in range(r1):
        for ip in range(p1):
            for iz in range(spec.CYL_Z):
                u[ir, ip, iz], v[ir, ip, iz], m[ir, ip, iz] = project(
                    cal, R, cylinder_centre(cal, ir, ip, iz, r1, p1))
    out.update(flosp_cyl_u=u, flosp_cyl_v=v, flosp_cyl_mask=m)
    return out


def polar_to_cube(cal, level_scale, grid, z_slots):
    """Nearest polar cell of every cube centre of the level at 1/level_scale (SPEC section 5)."""
    Rn, Pn = grid
    dr = spec.CYL_RANGE / Rn
    dth = TWO_PI / Pn
    dz = spec.Z_EXTENT / z_slots
    cx, cy, cz = spec.cube_dims(level_scale)
    cell = np.full((cx, cy, cz), -1, np.int32)
    slot = np.zeros((cx, cy, cz), np.int32)
    for ix in range(cx):
        for iy in range(cy):
            for iz in range(cz):
                x, y, z = cube_centre(cal, ix, iy, iz, level_scale)
                r = math.sqrt(x * x + y * y)
                if r >= spec.CYL_RANGE:
                    continue
                th = math.atan2(y, x)
                ir = math.floor(r / dr)
                ip = math.floor((th + math.pi) / dth) % Pn
                cell[ix, iy, iz] = ir * Pn + ip
                slot[ix, iy, iz] = math.floor((z - cal.z_min) / dz)
    return cell, slot


def all_tables(cal):
    t = flosp_tables(cal)
    t["p2c_l2_cell"], t["p2c_l2_slot"] = polar_to_cube(cal, 4, spec.CYL1, 2)
    t["p2c_l3_cell"], t["p2c_l3_slot"] = polar_to_cube(cal, 8, spec.CYL2, 1)
    return t
