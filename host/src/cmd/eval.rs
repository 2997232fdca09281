//! `o3n eval`: IoU per QuadOcc class and mIoU (all, novel, base) of the model (the f32 or the
//! int8 pass, as the model blob says) against ground truth, printed as the paper's tables; per 45-degree azimuth sector (`--sectors`) and on a
//! forward-centred restricted field of view (`--fov`), as the paper's field-of-view analysis.

use std::path::PathBuf;

use anyhow::{ensure, Result};

use crate::blob::Aligned;
use crate::calib::{self, CalibParams};
use crate::console::{say, thousands};
use crate::eval::{evaluate, tables, CLASSES};
use crate::model::{precision_name, Blobs, NovelScore};

/// The long help: the data layout and how the scores are counted.
pub const AFTER_HELP: &str = "\
Data layout: DIR/<frame>/image.png (or image.jpg; any size o3n run accepts) and
DIR/<frame>/labels.npy, the ground truth: 64 x 64 x 8 u8 (C order, x-major: x forward, y
left, z up, z fastest, as o3n run's labels.npy) of QuadOcc ids 0 empty, 1 vehicle, 2 person,
3 road, 4 building, 5 vegetation, 6 terrain, 255 ignored. Every subfolder of DIR not starting
with '.' is a frame, taken in name order.

Predictions become QuadOcc ids by the vocabulary entry's name (vehicle, person, road,
building, vegetation, terrain); 255 (empty) is 0; 254 (unnamed) and entries with other names
are occupied but match no class. Voxels whose ground truth is 255 are not scored. IoU per class
is TP / (TP + FP + FN) summed over all frames, in percent; a class with no TP + FP + FN is
shown as '-' and left out of the means. mIoU is the mean over the six classes, novel over
vehicle, road, building, base over person, vegetation, terrain. The geometry IoU scores
occupied (any class) against empty.

--sectors: the same over eight 45-degree sectors of voxel-centre azimuth atan2(y, x) in the
voxel frame, sector k centred on 45k degrees (0 = forward, +X; 90 = left, +Y), covering
[45k - 22.5, 45k + 22.5).
--fov DEG: the calibration with its field of view set to DEG (forward-centred); the image
columns whose centre azimuth falls outside it are set to black before the pass, and only the
voxels whose centres are in view (that calibration's projection: azimuth and elevation band)
are scored.";

/// Score the model against ground truth: IoU per class, mIoU over all, novel and base classes.
#[derive(clap::Args, Debug)]
pub struct Args {
    /// The model blob (from `o3n convert`, f32 or `--int8`): scored with the core's f32 or
    /// int8 pass.
    #[arg(long, value_name = "FILE")]
    pub model: PathBuf,
    /// The vocabulary blob (from `o3n vocab`); entries named after QuadOcc classes are scored.
    #[arg(long, value_name = "FILE")]
    pub vocab: PathBuf,
    /// The data folder: one subfolder per frame with image.png and labels.npy (see below).
    #[arg(long, value_name = "DIR")]
    pub data: PathBuf,
    /// A calibration blob (from `o3n calib`) for every frame; the default when absent.
    #[arg(long, value_name = "FILE")]
    pub calib: Option<PathBuf>,
    /// Add mIoU per 45-degree azimuth sector of the voxel frame.
    #[arg(long)]
    pub sectors: bool,
    /// Evaluate a forward-centred field of view of DEG degrees, in (0, 360]: input columns
    /// outside it blanked, only voxels in view scored.
    #[arg(long, value_name = "DEG")]
    pub fov: Option<f64>,
    /// How an unknown voxel gets its novel entry: SPEC section 7's cosine + OCA's p, or, as
    /// an ablation (what OCA adds), the cosine alone.
    #[arg(long, value_enum, default_value_t = NovelScore::CosinePlusP)]
    pub novel_score: NovelScore,
}

/// Run `o3n eval`.
///
/// # Errors
/// Bad blobs, a field of view outside (0, 360], a data folder without frames, a frame without
/// its image or ground truth, a malformed ground truth, a refused image: each one line naming
/// the file.
pub fn run(a: Args) -> Result<()> {
    if let Some(f) = a.fov {
        ensure!(
            f.is_finite() && f > 0.0 && f <= 360.0,
            "--fov {f}: the field of view must be in (0, 360] degrees"
        );
    }
    let mut blobs = Blobs::read(&a.model, &a.vocab, a.calib.as_deref())?;
    if let Some(f) = a.fov {
        let p = CalibParams { fov_deg: f, ..*blobs.params() };
        blobs = blobs.with_calibration(Aligned::from_bytes(&calib::to_blob(&p)?), p)?;
    }
    let ev = evaluate(&blobs, &a.data, a.fov, a.sectors, a.novel_score)?;
    let engine = blobs.engine()?;
    let names: Vec<String> = engine
        .names()
        .iter()
        .map(|n| match CLASSES.iter().position(|c| c == n) {
            Some(k) => format!("{n} = {}", k + 1),
            None => format!("{n} = none"),
        })
        .collect();
    let view = match a.fov {
        Some(f) => format!(
            "field of view {f} deg forward-centred: columns outside blanked, voxels in view scored"
        ),
        None => "full 360 deg view: every voxel scored".to_string(),
    };
    let view = format!("{view}{}", a.novel_score.describe());
    let plural = if ev.frames == 1 { "" } else { "s" };
    say(format_args!("## o3n eval: {} frame{plural} of {}\n", ev.frames, a.data.display()));
    say(format_args!(
        "model {} ({} pass), vocabulary {} ({}), calibration {}; {view}; {} voxels scored, {} \
         left out (ignored or out of view)\n",
        a.model.display(),
        precision_name(blobs.precision()),
        a.vocab.display(),
        names.join(", "),
        a.calib.as_ref().map_or_else(|| "default".to_string(), |p| p.display().to_string()),
        thousands(ev.all.scored as usize),
        thousands(ev.left_out as usize)
    ));
    let method = format!(
        "o3n-tiny {} ({})",
        precision_name(blobs.precision()),
        a.model.file_name().map_or_else(String::new, |n| n.to_string_lossy().into_owned())
    );
    say(tables(&ev, &method).trim_end());
    Ok(())
}
