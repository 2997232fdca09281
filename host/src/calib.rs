//! Calibration: the camera's band, field of view and pose turned into the lookup tables the
//! core gathers through (SPEC sections 2, 5 and 8), and the `O3NC` blob that carries them
//! (`docs/FORMAT.md`, "Calibration").
//!
//! The tables are computed in f64 with Rust's `f64` methods (the C library's `sin`, `cos`,
//! `atan2`; IEEE `sqrt`), every expression in the order that `docs/ARCHITECTURE.md`
//! ("Calibration tables, bit for bit") writes and that the reference
//! (`tests/reference/o3n_ref/tables.py`) evaluates, so both sides produce identical tables: many
//! voxel centres fall exactly on pixel borders, and a different summation order would move
//! them. Keep it so: no `mul_add`, no nalgebra matrix-vector products (their summation order is
//! not part of nalgebra's contract), no reassociation.

use std::f64::consts::PI;

use anyhow::{bail, ensure, Context, Result};
use nalgebra::Rotation3;
use o3n_core::blob::{Kind, Precision};
use o3n_core::calib::PARAMS;
use o3n_core::{Calibration, TINY};

use crate::blob::{Aligned, BlobWriter};

/// The tie-breaking epsilon added before every pixel `floor` (SPEC section 2).
pub const EPS: f64 = 1e-6;
/// `2 pi`, computed once as the reference does.
pub const TWO_PI: f64 = 2.0 * PI;
/// Lower x and y bound of the voxel range (metres); the range is `[-12.8, 12.8)`.
pub const XY_MIN: f64 = -12.8;
/// Output voxel size (metres); a cube at scale `s` has voxels of `VOXEL * s`.
pub const VOXEL: f64 = 0.4;
/// Radius of the cylinder (metres): polar cells cover `[0, CYL_RANGE)`.
pub const CYL_RANGE: f64 = 12.8;
/// Height of the voxel range (metres), `z_max - z_min`; the calibration chooses `z_min`.
pub const Z_EXTENT: f64 = 3.2;
/// Scale of the FLoSP cube relative to the output grid (32 x 32 x 4 for `tiny`).
pub const CUBE_SCALE: usize = 2;

/// `deg * pi / 180`, evaluated as `(deg * pi) / 180`.
pub fn rad(deg: f64) -> f64 {
    deg * PI / 180.0
}

/// What a calibration is made from (SPEC section 8). The camera frame is obtained from the
/// voxel frame (X forward, Y left, Z up) as `q = R p + t`.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct CalibParams {
    /// Elevation band `[e_min, e_max]` in degrees: the image's bottom edge looks at `e_min`, its
    /// top edge at `e_max`. Inside `[-90, 90]`, `e_min < e_max`.
    pub band_deg: [f64; 2],
    /// Horizontal field of view in degrees, centred on the camera's forward axis; 360 is the
    /// full circle (no azimuth test). In `(0, 360]`.
    pub fov_deg: f64,
    /// Rotation `[yaw, pitch, roll]` in degrees, about Z, Y and X:
    /// `R = Rz(yaw) Ry(pitch) Rx(roll)`, nalgebra's `Rotation3::from_euler_angles(roll, pitch,
    /// yaw)`. `R` maps voxel-frame coordinates to camera-frame coordinates.
    pub rotation_deg: [f64; 3],
    /// Translation `t` of `q = R p + t`, metres: the voxel-frame origin seen in the camera frame
    /// (a camera at position `c` in the voxel frame has `t = -R c`).
    pub translation: [f64; 3],
    /// Lower z bound of the voxel range, metres (QuadOcc -1.2, Human360Occ -2.4); the range is
    /// `[z_min, z_min + 3.2)`.
    pub z_min: f64,
    /// Image height in pixels (must be the preset's, 96).
    pub height: usize,
    /// Image width in pixels (must be the preset's, 384).
    pub width: usize,
}

impl Default for CalibParams {
    /// The QuadOcc default: band -60..30 degrees, full circle, identity pose, `z_min` -1.2 m,
    /// 96 x 384.
    fn default() -> Self {
        CalibParams {
            band_deg: [-60.0, 30.0],
            fov_deg: 360.0,
            rotation_deg: [0.0, 0.0, 0.0],
            translation: [0.0, 0.0, 0.0],
            z_min: -1.2,
            height: TINY.image[0],
            width: TINY.image[1],
        }
    }
}

impl CalibParams {
    /// Check the parameters.
    ///
    /// # Errors
    /// A band outside `[-90, 90]` or not increasing, a field of view outside `(0, 360]`, a
    /// non-finite angle, translation or `z_min`, or an image size that is not the preset's.
    pub fn validate(&self) -> Result<()> {
        let [e_min, e_max] = self.band_deg;
        ensure!(
            e_min.is_finite()
                && e_max.is_finite()
                && (-90.0..=90.0).contains(&e_min)
                && (-90.0..=90.0).contains(&e_max)
                && e_min < e_max,
            "band [{e_min}, {e_max}] degrees must lie inside [-90, 90] with E_MIN < E_MAX"
        );
        ensure!(
            self.fov_deg.is_finite() && self.fov_deg > 0.0 && self.fov_deg <= 360.0,
            "field of view {} degrees must be in (0, 360]",
            self.fov_deg
        );
        ensure!(
            self.rotation_deg.iter().all(|a| a.is_finite()),
            "rotation {:?} degrees must be finite",
            self.rotation_deg
        );
        ensure!(
            self.translation.iter().all(|a| a.is_finite()),
            "translation {:?} m must be finite",
            self.translation
        );
        ensure!(self.z_min.is_finite(), "z_min {} m must be finite", self.z_min);
        ensure!(
            [self.height, self.width] == TINY.image,
            "image size {} x {} is not the preset's {} x {}",
            self.height,
            self.width,
            TINY.image[0],
            TINY.image[1]
        );
        Ok(())
    }

    /// The rotation `R` (camera frame from voxel frame), nalgebra's
    /// `Rotation3::from_euler_angles(roll, pitch, yaw)` of the angles in radians. Its entries
    /// are, term by term, the formula of `docs/ARCHITECTURE.md` (the golden suite checks it).
    pub fn rotation(&self) -> Rotation3<f64> {
        let [yaw, pitch, roll] = self.rotation_deg;
        Rotation3::from_euler_angles(rad(roll), rad(pitch), rad(yaw))
    }

    /// The `params` tensor of the blob: e_min, e_max, fov, yaw, pitch, roll (degrees), tx, ty,
    /// tz, z_min (metres), rounded to f32 (informational; the core uses the tables).
    pub fn to_f32(&self) -> [f32; PARAMS] {
        let [e_min, e_max] = self.band_deg;
        let [yaw, pitch, roll] = self.rotation_deg;
        let [tx, ty, tz] = self.translation;
        [e_min, e_max, self.fov_deg, yaw, pitch, roll, tx, ty, tz, self.z_min].map(|x| x as f32)
    }
}

/// A voxel -> full-resolution pixel table with its in-view mask (FLoSP, SPEC section 2).
/// Entries are flat `(a * B + b) * C + c` over `dims = [A, B, C]`; out-of-view entries hold
/// `u = v = 0`, mask 0.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct PixelTable {
    /// Grid dimensions (`X x Y x Z` for the cube, `R x P x Z` for the cylinder).
    pub dims: [usize; 3],
    /// Pixel column, `0 .. W`.
    pub u: Vec<u16>,
    /// Pixel row, `0 .. H`.
    pub v: Vec<u16>,
    /// 1 where the point is in view, else 0.
    pub mask: Vec<u8>,
}

impl PixelTable {
    /// Number of entries in view.
    pub fn in_view(&self) -> usize {
        self.mask.iter().filter(|&&m| m == 1).count()
    }

    /// Fraction of the entries in view.
    pub fn in_view_fraction(&self) -> f64 {
        self.in_view() as f64 / self.mask.len().max(1) as f64
    }
}

/// A cube level -> polar cell table (SPEC section 5), flat `(x * Y + y) * Z + z`.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct PolarTable {
    /// The cube level's dimensions `X x Y x Z`.
    pub dims: [usize; 3],
    /// Polar cell `ir * P + ip` of the stage's grid, or -1 where the centre is at
    /// `r >= 12.8 m` (zeros).
    pub cell: Vec<i16>,
    /// Height slot `0 .. Z_l` (0 where the cell is -1).
    pub slot: Vec<u8>,
}

/// Every table of a calibration, in the blob's order.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Tables {
    /// FLoSP cube at scale 2 (32 x 32 x 4).
    pub cube: PixelTable,
    /// FLoSP cylinder of stage 1 (32 x 90 x 8).
    pub cyl: PixelTable,
    /// Level-2 cube (scale 4, 16 x 16 x 2) -> stage-1 polar grid (32 x 90), 2 slots.
    pub p2c_l2: PolarTable,
    /// Level-3 cube (scale 8, 8 x 8 x 1) -> stage-2 polar grid (16 x 45), 1 slot.
    pub p2c_l3: PolarTable,
}

/// The voxel-frame point `p` in the camera frame: `q_i = R_i0 p_0 + R_i1 p_1 + R_i2 p_2 + t_i`,
/// summed left to right from the matrix entries.
fn to_camera(r: &Rotation3<f64>, t: &[f64; 3], p: [f64; 3]) -> [f64; 3] {
    let m = r.matrix();
    [0, 1, 2].map(|i| m[(i, 0)] * p[0] + m[(i, 1)] * p[1] + m[(i, 2)] * p[2] + t[i])
}

/// Pixel `(u, v)` of a voxel-frame point on the full-resolution panorama, or `None` when it is
/// out of view (SPEC section 2). `params` must be valid.
fn project(params: &CalibParams, r: &Rotation3<f64>, p: [f64; 3]) -> Option<(i64, i64)> {
    let [x, y, z] = to_camera(r, &params.translation, p);
    let theta = y.atan2(x);
    let e = z.atan2((x * x + y * y).sqrt());
    let (e_min, e_max) = (rad(params.band_deg[0]), rad(params.band_deg[1]));
    let mut ok = e_min <= e && e <= e_max;
    if params.fov_deg < 360.0 {
        let (a_min, a_max) = (rad(-params.fov_deg / 2.0), rad(params.fov_deg / 2.0));
        // Python's float `%` with a positive divisor is `rem_euclid` (floor-mod).
        ok = ok && (theta - a_min).rem_euclid(TWO_PI) <= (a_max - a_min).rem_euclid(TWO_PI);
    }
    if !ok {
        return None;
    }
    let (w, h) = (params.width as f64, params.height as f64);
    let u = (w * (PI - theta) / TWO_PI + EPS).floor() as i64;
    let u = u.rem_euclid(params.width as i64);
    let v = (h * (e_max - e) / (e_max - e_min) + EPS).floor() as i64;
    let v = v.min(params.height as i64 - 1);
    Some((u, v))
}

/// Centre of cube voxel `(ix, iy, iz)` at `scale` (voxel `0.4 * scale`).
fn cube_centre(params: &CalibParams, ix: usize, iy: usize, iz: usize, scale: usize) -> [f64; 3] {
    let s = VOXEL * scale as f64;
    [
        XY_MIN + (ix as f64 + 0.5) * s,
        XY_MIN + (iy as f64 + 0.5) * s,
        params.z_min + (iz as f64 + 0.5) * s,
    ]
}

/// Centre of cylinder cell `(ir, ip, iz)` on the `[R, P]` grid with `nz` heights, as a
/// voxel-frame point.
fn cylinder_centre(
    params: &CalibParams,
    [ir, ip, iz]: [usize; 3],
    [rn, pn]: [usize; 2],
    nz: usize,
) -> [f64; 3] {
    let r = (ir as f64 + 0.5) * CYL_RANGE / rn as f64;
    let th = -PI + (ip as f64 + 0.5) * TWO_PI / pn as f64;
    let z = params.z_min + (iz as f64 + 0.5) * Z_EXTENT / nz as f64;
    [r * th.cos(), r * th.sin(), z]
}

/// Fill a pixel table over `dims` from the point of each entry.
fn pixel_table(
    params: &CalibParams,
    dims: [usize; 3],
    point: impl Fn([usize; 3]) -> [f64; 3],
) -> Result<PixelTable> {
    let r = params.rotation();
    let n = dims[0] * dims[1] * dims[2];
    let mut t = PixelTable { dims, u: vec![0; n], v: vec![0; n], mask: vec![0; n] };
    let mut i = 0;
    for a in 0..dims[0] {
        for b in 0..dims[1] {
            for c in 0..dims[2] {
                if let Some((u, v)) = project(params, &r, point([a, b, c])) {
                    // In range by construction: u = floor-mod W, 0 <= v <= H - 1.
                    t.u[i] = u16::try_from(u).context("pixel column outside u16")?;
                    t.v[i] = u16::try_from(v).context("pixel row outside u16")?;
                    t.mask[i] = 1;
                }
                i += 1;
            }
        }
    }
    Ok(t)
}

/// The FLoSP cube table: the 32 x 32 x 4 voxel centres at scale 2.
fn flosp_cube(params: &CalibParams) -> Result<PixelTable> {
    pixel_table(params, TINY.cube(CUBE_SCALE), |[ix, iy, iz]| {
        cube_centre(params, ix, iy, iz, CUBE_SCALE)
    })
}

/// The FLoSP cylinder table: the 32 x 90 x 8 cell centres of stage 1.
fn flosp_cylinder(params: &CalibParams) -> Result<PixelTable> {
    let dims = [TINY.cyl1[0], TINY.cyl1[1], TINY.cyl_z];
    pixel_table(params, dims, |c| cylinder_centre(params, c, TINY.cyl1, TINY.cyl_z))
}

/// Nearest polar cell of every centre of the cube level at 1/`level_scale` on the `[R, P]`
/// grid, with `z_slots` height slots (SPEC section 5).
fn polar_to_cube(
    params: &CalibParams,
    level_scale: usize,
    [rn, pn]: [usize; 2],
    z_slots: usize,
) -> Result<PolarTable> {
    let dr = CYL_RANGE / rn as f64;
    let dth = TWO_PI / pn as f64;
    let dz = Z_EXTENT / z_slots as f64;
    let dims = TINY.cube(level_scale);
    let n = dims[0] * dims[1] * dims[2];
    let mut t = PolarTable { dims, cell: vec![-1; n], slot: vec![0; n] };
    let mut i = 0;
    for ix in 0..dims[0] {
        for iy in 0..dims[1] {
            for iz in 0..dims[2] {
                let [x, y, z] = cube_centre(params, ix, iy, iz, level_scale);
                let r = (x * x + y * y).sqrt();
                if r < CYL_RANGE {
                    let th = y.atan2(x);
                    let ir = (r / dr).floor() as i64;
                    let ip = ((th + PI) / dth).floor() as i64;
                    let ip = ip.rem_euclid(pn as i64);
                    let cell = ir * pn as i64 + ip;
                    let slot = ((z - params.z_min) / dz).floor() as i64;
                    t.cell[i] = i16::try_from(cell).context("polar cell outside i16")?;
                    t.slot[i] = u8::try_from(slot).context("height slot outside u8")?;
                }
                i += 1;
            }
        }
    }
    Ok(t)
}

/// Every table of the calibration `params`, computed as `tests/reference/o3n_ref/tables.py`
/// does, bit for bit.
///
/// # Shapes
/// `cube`: 32 x 32 x 4; `cyl`: 32 x 90 x 8; `p2c_l2`: 16 x 16 x 2 (cells of the 32 x 90 grid,
/// slots 0..2); `p2c_l3`: 8 x 8 x 1 (cells of the 16 x 45 grid, slot 0).
///
/// # Errors
/// Invalid parameters ([`CalibParams::validate`]).
pub fn tables(params: &CalibParams) -> Result<Tables> {
    params.validate()?;
    Ok(Tables {
        cube: flosp_cube(params)?,
        cyl: flosp_cylinder(params)?,
        p2c_l2: polar_to_cube(params, 4, TINY.cyl1, 2)?,
        p2c_l3: polar_to_cube(params, 8, TINY.cyl2, 1)?,
    })
}

/// The calibration blob (`O3NC`, f32, preset `tiny`) of `params`, with the tensors in the
/// order of `docs/FORMAT.md`. The blob is parsed back with `o3n_core::Calibration::parse`
/// before it is returned, so a blob the device would refuse is never produced.
///
/// # Errors
/// Invalid parameters ([`CalibParams::validate`]), or a blob the core refuses (a bug).
pub fn to_blob(params: &CalibParams) -> Result<Vec<u8>> {
    let t = tables(params)?;
    let h = u16::try_from(params.height).context("image height above u16")?;
    let w = u16::try_from(params.width).context("image width above u16")?;
    let mut b = BlobWriter::new(Kind::Calibration, Precision::F32, TINY);
    b.add_f32("params", &[PARAMS], &params.to_f32())?;
    b.add_u16("image_size", &[2], &[h, w])?;
    for (prefix, p) in [("cube", &t.cube), ("cyl", &t.cyl)] {
        b.add_u16(&format!("{prefix}.u"), &p.dims, &p.u)?;
        b.add_u16(&format!("{prefix}.v"), &p.dims, &p.v)?;
        b.add_u8(&format!("{prefix}.mask"), &p.dims, &p.mask)?;
    }
    for (prefix, p) in [("p2c_l2", &t.p2c_l2), ("p2c_l3", &t.p2c_l3)] {
        b.add_i16(&format!("{prefix}.cell"), &p.dims, &p.cell)?;
        b.add_u8(&format!("{prefix}.slot"), &p.dims, &p.slot)?;
    }
    let bytes = b.finish()?;
    let aligned = Aligned::from_bytes(&bytes);
    if let Err(e) = Calibration::parse(aligned.bytes(), &TINY) {
        bail!("the core refuses the calibration blob just written: {e}");
    }
    Ok(bytes)
}

/// The blob of the default calibration ([`CalibParams::default`]).
///
/// # Errors
/// None in practice (the default parameters are valid); see [`to_blob`].
pub fn default_blob() -> Result<Vec<u8>> {
    to_blob(&CalibParams::default())
}

// Projection helpers for the pictures (`o3n run`'s overlay) and the evaluation (`o3n eval
// --fov`). They reuse the table code above unchanged, so what they say is in view is what the
// tables say.

impl CalibParams {
    /// The parameters recorded in a calibration blob's `params` tensor (e_min, e_max, fov, yaw,
    /// pitch, roll, tx, ty, tz, z_min; see [`CalibParams::to_f32`]), widened back to f64, for
    /// the preset's image size. They are the blob's f32 roundings: tables recomputed from them
    /// can differ from the blob's own at a voxel centre lying exactly on a pixel border, so use
    /// them for pictures and masks, and the blob's tables for inference.
    ///
    /// # Errors
    /// Fewer than [`PARAMS`] values, or parameters that fail [`CalibParams::validate`].
    pub fn from_recorded(params: &[f32]) -> Result<Self> {
        ensure!(params.len() >= PARAMS, "{} calibration parameters, {PARAMS} needed", params.len());
        let p: Vec<f64> = params.iter().map(|&x| f64::from(x)).collect();
        let c = CalibParams {
            band_deg: [p[0], p[1]],
            fov_deg: p[2],
            rotation_deg: [p[3], p[4], p[5]],
            translation: [p[6], p[7], p[8]],
            z_min: p[9],
            ..CalibParams::default()
        };
        c.validate()?;
        Ok(c)
    }

    /// Whether a camera-frame azimuth `theta` (radians) lies inside the field of view: the
    /// tables' test, `(theta - a_min) mod 2 pi <= (a_max - a_min) mod 2 pi`, and always true at
    /// 360 degrees.
    pub fn azimuth_in_view(&self, theta: f64) -> bool {
        if self.fov_deg >= 360.0 {
            return true;
        }
        let (a_min, a_max) = (rad(-self.fov_deg / 2.0), rad(self.fov_deg / 2.0));
        (theta - a_min).rem_euclid(TWO_PI) <= (a_max - a_min).rem_euclid(TWO_PI)
    }

    /// The camera-frame azimuth (radians) at the centre of image column `u`:
    /// `pi - (u + 0.5) 2 pi / W` (the inverse of the tables' column formula).
    pub fn column_azimuth(&self, u: usize) -> f64 {
        PI - (u as f64 + 0.5) * TWO_PI / self.width as f64
    }
}

/// Camera-frame coordinates `q = R p + t` of the voxel-frame point `p`, summed as the tables
/// do. `r` is [`CalibParams::rotation`].
pub fn camera_point(params: &CalibParams, r: &Rotation3<f64>, p: [f64; 3]) -> [f64; 3] {
    to_camera(r, &params.translation, p)
}

/// The table pixel `(u, v)` of a voxel-frame point (SPEC section 2: `floor` with the `1e-6`
/// tie rule), or `None` when it is out of view. `params` must be valid; `r` is
/// [`CalibParams::rotation`].
pub fn project_pixel(params: &CalibParams, r: &Rotation3<f64>, p: [f64; 3]) -> Option<[usize; 2]> {
    // `project` returns u in 0..W and v in 0..H.
    project(params, r, p).map(|(u, v)| [u as usize, v as usize])
}

/// Continuous image coordinates `[u, v]` of a voxel-frame point, in pixels of the
/// `W x H` panorama (`u` in `[0, W)`, left edge 0; `v` in `[0, H]`, top edge 0), or `None` when
/// it is out of view (the same test as the tables). The table's pixel is `floor(u + 1e-6)
/// mod W`, `min(H - 1, floor(v + 1e-6))`. `params` must be valid; `r` is
/// [`CalibParams::rotation`].
pub fn project_point(params: &CalibParams, r: &Rotation3<f64>, p: [f64; 3]) -> Option<[f64; 2]> {
    project(params, r, p)?;
    let [x, y, z] = to_camera(r, &params.translation, p);
    let theta = y.atan2(x);
    let e = z.atan2((x * x + y * y).sqrt());
    let (e_min, e_max) = (rad(params.band_deg[0]), rad(params.band_deg[1]));
    let (w, h) = (params.width as f64, params.height as f64);
    let u = (w * (PI - theta) / TWO_PI).rem_euclid(w);
    let v = h * (e_max - e) / (e_max - e_min);
    Some([u, v])
}

/// Centre of voxel `(ix, iy, iz)` of the output grid (64 x 64 x 8, voxel 0.4 m), voxel frame.
pub fn grid_centre(params: &CalibParams, [ix, iy, iz]: [usize; 3]) -> [f64; 3] {
    cube_centre(params, ix, iy, iz, 1)
}

/// In-view mask (1 in view, else 0) of the cube at `scale` (1: the 64 x 64 x 8 output grid;
/// 2: the FLoSP cube, equal to [`Tables`]' `cube.mask`), flat `(x * Y + y) * Z + z`.
///
/// # Errors
/// Invalid parameters ([`CalibParams::validate`]).
pub fn in_view_mask(params: &CalibParams, scale: usize) -> Result<Vec<u8>> {
    params.validate()?;
    ensure!(scale > 0 && TINY.grid[2] % scale == 0, "cube scale {scale} does not divide the grid");
    let t = pixel_table(params, TINY.cube(scale), |[ix, iy, iz]| {
        cube_centre(params, ix, iy, iz, scale)
    })?;
    Ok(t.mask)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn rotated() -> CalibParams {
        CalibParams {
            band_deg: [-55.0, 35.0],
            fov_deg: 220.0,
            rotation_deg: [15.0, 4.0, -3.0],
            translation: [0.2, -0.1, 0.0],
            ..CalibParams::default()
        }
    }

    #[test]
    fn in_view_mask_at_scale_2_is_the_cube_table() {
        for p in [CalibParams::default(), rotated()] {
            assert_eq!(in_view_mask(&p, 2).unwrap(), tables(&p).unwrap().cube.mask);
            let full = in_view_mask(&p, 1).unwrap();
            assert_eq!(full.len(), TINY.grid_voxels());
        }
    }

    #[test]
    fn continuous_projection_floors_to_the_table_pixel() {
        for p in [CalibParams::default(), rotated()] {
            let t = tables(&p).unwrap();
            let r = p.rotation();
            let [nx, ny, nz] = t.cube.dims;
            for ix in 0..nx {
                for iy in 0..ny {
                    for iz in 0..nz {
                        let i = (ix * ny + iy) * nz + iz;
                        let c = cube_centre(&p, ix, iy, iz, CUBE_SCALE);
                        let got = project_point(&p, &r, c);
                        assert_eq!(got.is_some(), t.cube.mask[i] == 1);
                        assert_eq!(project_pixel(&p, &r, c).is_some(), t.cube.mask[i] == 1);
                        if let Some([u, v]) = got {
                            let u = ((u + EPS).floor() as usize) % p.width;
                            let v = ((v + EPS).floor() as usize).min(p.height - 1);
                            assert_eq!(
                                [u, v],
                                [usize::from(t.cube.u[i]), usize::from(t.cube.v[i])]
                            );
                            assert_eq!(project_pixel(&p, &r, c), Some([u, v]));
                        }
                    }
                }
            }
        }
    }

    #[test]
    fn recorded_parameters_round_trip_and_columns_follow_the_azimuth_test() {
        let p = rotated();
        let back = CalibParams::from_recorded(&p.to_f32()).unwrap();
        assert_eq!(back.fov_deg, 220.0);
        assert_eq!(back.rotation_deg, [15.0, 4.0, -3.0]);
        assert!((back.translation[0] - 0.2).abs() < 1e-7);
        assert!(CalibParams::from_recorded(&[0.0; 3]).is_err());
        let d = CalibParams { fov_deg: 90.0, ..CalibParams::default() };
        let kept: Vec<usize> =
            (0..d.width).filter(|&u| d.azimuth_in_view(d.column_azimuth(u))).collect();
        // 90 of 360 degrees of 384 columns, centred on column 192 (forward).
        assert_eq!(kept.len(), 96);
        assert_eq!((kept[0], kept[95]), (144, 239));
        assert!((0..384).all(|u| CalibParams::default().azimuth_in_view(d.column_azimuth(u))));
    }
}
