//! The calibration blob: FLoSP voxel-to-pixel tables, in-view masks and polar-to-cube tables
//! (SPEC sections 2 and 5), computed on the host in f64 (`o3n calib`) and validated here
//! index by index before any is used.

use crate::blob::{Blob, Cursor, Dtype, Kind, Name, Part};
use crate::error::Error;
use crate::preset::Preset;

/// Number of calibration parameters recorded in the blob (`params`, for reference only: the
/// core uses the tables): band e_min, e_max (deg), field of view (deg), yaw, pitch, roll (deg),
/// translation x, y, z (m), z_min (m).
pub const PARAMS: usize = 10;

/// A validated calibration: every index is inside its grid.
#[derive(Clone, Copy, Debug)]
pub struct Calibration<'a> {
    /// The parameters the tables were computed from (see [`PARAMS`]).
    pub params: &'a [f32],
    /// Cube (scale 2) full-resolution pixel column per voxel, flat `(x * Y + y) * Z + z`.
    pub cube_u: &'a [u16],
    /// Cube pixel row per voxel.
    pub cube_v: &'a [u16],
    /// Cube in-view mask (0 or 1).
    pub cube_mask: &'a [u8],
    /// Cylinder (stage 1) pixel column per cell, flat `(r * P + p) * Z + z`.
    pub cyl_u: &'a [u16],
    /// Cylinder pixel row per cell.
    pub cyl_v: &'a [u16],
    /// Cylinder in-view mask.
    pub cyl_mask: &'a [u8],
    /// Level-2 cube (16 x 16 x 2) -> stage-1 polar cell `r * P + p`, or -1 (zeros).
    pub p2c_l2_cell: &'a [i16],
    /// Level-2 height slot (0..2).
    pub p2c_l2_slot: &'a [u8],
    /// Level-3 cube (8 x 8 x 1) -> stage-2 polar cell, or -1.
    pub p2c_l3_cell: &'a [i16],
    /// Level-3 height slot (0).
    pub p2c_l3_slot: &'a [u8],
}

/// The polar-to-cube table of one UNet level: per voxel of the level's cube, the polar cell it
/// reads (`r * P + p`, or -1 for zeros) and the height slot.
#[derive(Clone, Copy, Debug)]
pub struct P2c<'a> {
    /// Polar cell per voxel, or -1.
    pub cell: &'a [i16],
    /// Height slot per voxel.
    pub slot: &'a [u8],
}

impl<'a> Calibration<'a> {
    /// The polar-to-cube table of UNet level 2 (from stage 1).
    pub const fn p2c_l2(&self) -> P2c<'a> {
        P2c { cell: self.p2c_l2_cell, slot: self.p2c_l2_slot }
    }
    /// The polar-to-cube table of UNet level 3 (from stage 2).
    pub const fn p2c_l3(&self) -> P2c<'a> {
        P2c { cell: self.p2c_l3_cell, slot: self.p2c_l3_slot }
    }
}

/// The `u`, `v` and mask tables of one grid.
type PixelTables<'a> = (&'a [u16], &'a [u16], &'a [u8]);

fn pixels<'a>(
    c: &mut Cursor<'a>,
    prefix: &str,
    dims: [usize; 3],
    hw: [usize; 2],
) -> Result<PixelTables<'a>, Error> {
    let u = c
        .take(Name { parts: &[Part::Text(prefix), Part::Text("u")] }, Dtype::U16, &dims)?
        .u16s()?;
    let v = c
        .take(Name { parts: &[Part::Text(prefix), Part::Text("v")] }, Dtype::U16, &dims)?
        .u16s()?;
    let m = c
        .take(Name { parts: &[Part::Text(prefix), Part::Text("mask")] }, Dtype::U8, &dims)?
        .u8s()?;
    for ((&mi, &ui), &vi) in m.iter().zip(u).zip(v) {
        if mi > 1 || usize::from(ui) >= hw[1] || usize::from(vi) >= hw[0] {
            return Err(Error::CalibrationIndexOutOfRange);
        }
    }
    Ok((u, v, m))
}

fn polar<'a>(
    c: &mut Cursor<'a>,
    level: &str,
    dims: [usize; 3],
    cells: usize,
    slots: usize,
) -> Result<(&'a [i16], &'a [u8]), Error> {
    let cell = c
        .take(Name { parts: &[Part::Text(level), Part::Text("cell")] }, Dtype::I16, &dims)?
        .i16s()?;
    let slot = c
        .take(Name { parts: &[Part::Text(level), Part::Text("slot")] }, Dtype::U8, &dims)?
        .u8s()?;
    for (&ce, &sl) in cell.iter().zip(slot) {
        let ok_cell = ce == -1 || (ce >= 0 && (ce as usize) < cells);
        if !ok_cell || usize::from(sl) >= slots {
            return Err(Error::CalibrationIndexOutOfRange);
        }
    }
    Ok((cell, slot))
}

impl<'a> Calibration<'a> {
    /// Validate a calibration blob for `preset`.
    ///
    /// # Shapes
    /// `cube_*`: the scale-2 cube (32 x 32 x 4 for tiny); `cyl_*`: R1 x P1 x Z (32 x 90 x 8);
    /// `p2c_l2_*`: the scale-4 cube, `p2c_l3_*`: the scale-8 cube.
    ///
    /// # Errors
    /// The container errors of [`Blob::parse`]; [`Error::MissingTensor`],
    /// [`Error::WrongShape`], [`Error::WrongDtype`] for a table that is not the expected one;
    /// [`Error::WrongImageSize`] for tables made for another image size;
    /// [`Error::CalibrationIndexOutOfRange`] for any index outside its grid.
    pub fn parse(bytes: &'a [u8], preset: &Preset) -> Result<Self, Error> {
        let blob = Blob::parse(bytes, Kind::Calibration, preset.id, preset.shape_hash())?;
        let mut c = blob.cursor();
        let params = c.take_named("params", Dtype::F32, &[PARAMS])?.f32s()?;
        let size = c.take_named("image_size", Dtype::U16, &[2])?.u16s()?;
        let &[rows, cols] = size else { return Err(Error::WrongShape) };
        if usize::from(rows) != preset.image[0] || usize::from(cols) != preset.image[1] {
            return Err(Error::WrongImageSize);
        }
        let (cube_u, cube_v, cube_mask) = pixels(&mut c, "cube", preset.cube(2), preset.image)?;
        let cyl = [preset.cyl1[0], preset.cyl1[1], preset.cyl_z];
        let (cyl_u, cyl_v, cyl_mask) = pixels(&mut c, "cyl", cyl, preset.image)?;
        let (p2c_l2_cell, p2c_l2_slot) =
            polar(&mut c, "p2c_l2", preset.cube(4), preset.cyl1[0] * preset.cyl1[1], 2)?;
        let (p2c_l3_cell, p2c_l3_slot) =
            polar(&mut c, "p2c_l3", preset.cube(8), preset.cyl2[0] * preset.cyl2[1], 1)?;
        if !c.at_end() {
            return Err(Error::BadTensorEntry);
        }
        Ok(Calibration {
            params,
            cube_u,
            cube_v,
            cube_mask,
            cyl_u,
            cyl_v,
            cyl_mask,
            p2c_l2_cell,
            p2c_l2_slot,
            p2c_l3_cell,
            p2c_l3_slot,
        })
    }
}
