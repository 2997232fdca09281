//! `o3n run`: the model (f32 or int8, as the blob says) on one panorama or a folder of them;
//! labels, scores, pictures and a point cloud per image, and a summary (voxels per class,
//! time per block, arena).

use std::path::PathBuf;

use anyhow::{Context, Result};

use crate::console::{progress, say};
use crate::model::{precision_name, Blobs, NovelScore};
use crate::npy::StagedDir;
use crate::output::{check_replaceable, write_outputs};
use crate::panorama::{self, images_in, stem};
use crate::summary::Report;

/// The long help's account of what `o3n run` does with an image and what it writes.
pub const AFTER_HELP: &str = "\
Input images (PNG or JPEG, any size) become the model's 384 x 96 RGB band:
  - aspect 4:1 (within 1%): an ERP band already (its rows span the calibration's elevation
    band, -60..+30 degrees by default); resized to 384 x 96;
  - aspect 2:1 (within 1%): a full equirectangular panorama, top edge +90 degrees, bottom
    -90; the rows of the calibration's band are cropped (row = H (90 - e) / 180, rounded),
    then resized to 384 x 96;
  - any other aspect is refused.
  The resize is a triangle (bilinear) filter whose support widens with the shrink factor
  (image::imageops::FilterType::Triangle: an area-weighted average when shrinking, no
  ringing); an image of exactly 384 x 96 is used as is. The left and right edges are clamped,
  not wrapped. Alpha is dropped, greyscale becomes RGB.

Outputs in --out (one subfolder per image, named after the file, for a folder of images):
  labels.npy     64 x 64 x 8 u8, x-major (x forward, y left, z up; z fastest): vocabulary ids,
                 254 occupied but named by no entry, 255 empty
  scores.npy     64 x 64 x 8 f32: softmax probability, over the occupancy head's 5 logits
                 (block 09; an int8 model's dequantised), of the class the head chose at
                 that voxel (empty, person, vegetation, terrain or unknown): the head's
                 confidence in the voxel's occupancy and base class; a novel label's choice
                 among novel entries is not in it
  bev.png        bird's-eye map: colour of the highest occupied voxel per column, forward (+X)
                 up, with a legend
  overlay.png    occupied voxel centres projected onto the panorama, coloured by class
  occupancy.ply  ASCII point cloud of the occupied voxel centres (metres, voxel frame),
                 coloured, with a label property (MeshLab, CloudCompare)
The folder is staged beside --out and moved into place only when every image succeeded; an
existing --out is replaced only if it holds nothing but o3n outputs.";

/// Run the model on a panorama (or a folder of them) and write labels, scores, pictures and a
/// point cloud.
#[derive(clap::Args, Debug)]
pub struct Args {
    /// The model blob (from `o3n convert`, f32 or `--int8`): the core's f32 or int8 pass.
    #[arg(long, value_name = "FILE")]
    pub model: PathBuf,
    /// The vocabulary blob (from `o3n vocab`, compiled against this model).
    #[arg(long, value_name = "FILE")]
    pub vocab: PathBuf,
    /// A panorama (PNG or JPEG; see "Input images" in --help), or a folder of them: a batch,
    /// with a progress bar and one output subfolder per image.
    #[arg(long, value_name = "FILE|DIR")]
    pub image: PathBuf,
    /// A calibration blob (from `o3n calib`); the default calibration (band -60..30 degrees,
    /// full circle, identity pose, z from -1.2 m) when absent.
    #[arg(long, value_name = "FILE")]
    pub calib: Option<PathBuf>,
    /// Output folder, written whole or not at all.
    #[arg(long, value_name = "DIR")]
    pub out: PathBuf,
    /// How an unknown voxel gets its novel entry: SPEC section 7's cosine + OCA's p, or, as
    /// an ablation (what OCA adds), the cosine alone.
    #[arg(long, value_enum, default_value_t = NovelScore::CosinePlusP)]
    pub novel_score: NovelScore,
}

/// Run `o3n run`.
///
/// # Errors
/// Bad blobs, an unreadable or refused image, an output folder that cannot be written or
/// replaced: each one line naming the file. Nothing is left at `--out` then.
pub fn run(a: Args) -> Result<()> {
    let blobs = Blobs::read(&a.model, &a.vocab, a.calib.as_deref())?;
    let mut engine = blobs.engine()?;
    engine.novel = a.novel_score;
    let batch = a.image.is_dir();
    let images = if batch { images_in(&a.image)? } else { vec![a.image.clone()] };
    check_replaceable(&a.out)?;
    let stage = StagedDir::new(&a.out)?;
    let mut report = Report::new(&engine);
    say(format_args!(
        "o3n run: {} ({} pass), vocabulary {}{}",
        a.model.display(),
        precision_name(engine.precision()),
        engine.names().join(", "),
        a.novel_score.describe()
    ));
    let pb = progress(images.len());
    for path in &images {
        let name = path.file_name().map_or_else(String::new, |n| n.to_string_lossy().into_owned());
        pb.set_message(name.clone());
        let pano = panorama::load(path, &engine.params)?;
        let frame = engine.run(&pano.rgb).with_context(|| path.display().to_string())?;
        let (dir, dest) = if batch {
            (stage.path().join(stem(path)), a.out.join(stem(path)))
        } else {
            (stage.path().to_path_buf(), a.out.clone())
        };
        write_outputs(&dir, &pano.rgb, &frame, &engine)?;
        let line = report.add(&name, &pano, &frame, &dest);
        pb.suspend(|| say(&line));
        pb.inc(1);
    }
    pb.finish_and_clear();
    stage.commit()?;
    if batch {
        say(format_args!("{} images:", images.len()));
    }
    say(report.summary().trim_end());
    Ok(())
}
