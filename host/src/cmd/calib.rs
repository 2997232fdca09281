//! `o3n calib`: compute the calibration tables (FLoSP cube and cylinder, polar-to-cube) of a
//! camera and write them as a calibration blob (`docs/FORMAT.md`, "Calibration").

use std::path::PathBuf;

use anyhow::{Context, Result};

use crate::blob::write_atomic;
use crate::calib::{self, CalibParams};

/// Arguments of `o3n calib`. Every flag left out takes the QuadOcc default.
#[derive(clap::Args, Debug, Clone)]
pub struct Args {
    /// Elevation band of the image, E_MIN,E_MAX in degrees: the bottom row looks at E_MIN, the
    /// top row at E_MAX. Inside [-90, 90], E_MIN < E_MAX. [default: -60,30]
    #[arg(long, value_name = "E_MIN,E_MAX", value_parser = parse_list::<2>, allow_hyphen_values = true)]
    pub band: Option<[f64; 2]>,

    /// Horizontal field of view in degrees, centred on the camera's forward axis; columns of the
    /// panorama outside it are ignored. 360 is the full circle. In (0, 360]. [default: 360]
    #[arg(long, value_name = "DEG", allow_negative_numbers = true)]
    pub fov: Option<f64>,

    /// Camera rotation YAW,PITCH,ROLL in degrees, about Z (up), Y (left) and X (forward) of the
    /// voxel frame: R = Rz(yaw) Ry(pitch) Rx(roll), camera frame from voxel frame
    /// (nalgebra's Rotation3::from_euler_angles(roll, pitch, yaw)). [default: 0,0,0]
    #[arg(long, value_name = "YAW,PITCH,ROLL", value_parser = parse_list::<3>, allow_hyphen_values = true)]
    pub rotation: Option<[f64; 3]>,

    /// Translation X,Y,Z in metres of q = R p + t (camera frame from voxel frame): the voxel
    /// origin seen from the camera; a camera at position c in the voxel frame has t = -R c.
    /// [default: 0,0,0]
    #[arg(long, value_name = "X,Y,Z", value_parser = parse_list::<3>, allow_hyphen_values = true)]
    pub translation: Option<[f64; 3]>,

    /// Lower z bound of the voxel range in metres; the range is [Z_MIN, Z_MIN + 3.2)
    /// (QuadOcc -1.2, Human360Occ -2.4). [default: -1.2]
    #[arg(long, value_name = "M", allow_negative_numbers = true)]
    pub z_min: Option<f64>,

    /// Output calibration blob (written atomically).
    #[arg(long, value_name = "FILE")]
    pub out: PathBuf,
}

impl Args {
    /// The calibration parameters these arguments give (the default for every flag left out).
    pub fn params(&self) -> CalibParams {
        let d = CalibParams::default();
        CalibParams {
            band_deg: self.band.unwrap_or(d.band_deg),
            fov_deg: self.fov.unwrap_or(d.fov_deg),
            rotation_deg: self.rotation.unwrap_or(d.rotation_deg),
            translation: self.translation.unwrap_or(d.translation),
            z_min: self.z_min.unwrap_or(d.z_min),
            ..d
        }
    }
}

/// `N` comma-separated numbers, e.g. `-60,30`.
fn parse_list<const N: usize>(s: &str) -> Result<[f64; N], String> {
    let parts: Vec<&str> = s.split(',').map(str::trim).collect();
    if parts.len() != N {
        return Err(format!("expected {N} comma-separated numbers, got {:?}", s));
    }
    let mut out = [0.0f64; N];
    for (o, p) in out.iter_mut().zip(parts) {
        *o = p.parse().map_err(|_| format!("{p:?} is not a number"))?;
        if !o.is_finite() {
            return Err(format!("{p:?} is not a finite number"));
        }
    }
    Ok(out)
}

/// Run `o3n calib`: compute the tables, write the blob atomically to `--out` and print one
/// summary line.
///
/// # Errors
/// Invalid parameters (band, field of view, non-finite values) or a failed write, each naming
/// the output file.
pub fn run(args: Args) -> Result<()> {
    let params = args.params();
    let out = &args.out;
    let tables = calib::tables(&params)
        .with_context(|| format!("cannot compute the calibration for {}", out.display()))?;
    let bytes = calib::to_blob(&params)
        .with_context(|| format!("cannot make the calibration blob {}", out.display()))?;
    write_atomic(out, &bytes)
        .with_context(|| format!("cannot write the calibration blob {}", out.display()))?;
    println!(
        "{}: {} bytes; in view: cube {}/{} ({:.1}%), cylinder {}/{} ({:.1}%)",
        out.display(),
        bytes.len(),
        tables.cube.in_view(),
        tables.cube.mask.len(),
        100.0 * tables.cube.in_view_fraction(),
        tables.cyl.in_view(),
        tables.cyl.mask.len(),
        100.0 * tables.cyl.in_view_fraction(),
    );
    Ok(())
}
