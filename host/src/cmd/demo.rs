//! `o3n demo`: the bundled model, vocabulary and sample panoramas, end to end, with no
//! arguments: pictures in `./o3n-demo/`.
//!
//! What is bundled (compiled into the binary, so it runs from anywhere):
//! - the model: the reference checkpoint `tests/golden/checkpoints/seed-7.safetensors`, the best
//!   the repository has until a trained one lands (its weights are seeded random draws with
//!   batch-norm statistics folded from a rendered scene: the labels show what the pipeline
//!   does, not what a trained model would see);
//! - the vocabulary: the six QuadOcc names with the stand-in text embeddings of the golden
//!   case `a-default` (`tests/golden/cases/a-default/vocab/`);
//! - the samples: the three golden cases' `image.png` (rendered 384 x 96 scenes), each run with
//!   the default calibration.

use std::path::{Path, PathBuf};

use anyhow::{anyhow, ensure, Context, Result};

use crate::blob::Aligned;
use crate::calib::CalibParams;
use crate::cmd::run::{check_replaceable, panorama, say, write_outputs, Blobs, Report};
use crate::npy::StagedDir;

macro_rules! golden {
    ($path:literal) => {
        concat!(env!("CARGO_MANIFEST_DIR"), "/../tests/golden/", $path)
    };
}

/// The bundled checkpoint (safetensors).
const CHECKPOINT: &[u8] = include_bytes!(golden!("checkpoints/seed-7.safetensors"));
/// Where it comes from, for messages.
const CHECKPOINT_NAME: &str = "tests/golden/checkpoints/seed-7.safetensors";
/// The default vocabulary's text embeddings (6 x 512 f32 `.npy`) and names.
const TEXTS: &[u8] = include_bytes!(golden!("cases/a-default/vocab/text.npy"));
const NAMES: &str = include_str!(golden!("cases/a-default/vocab/names.txt"));
/// The sample panoramas: output subfolder and PNG bytes.
const SAMPLES: [(&str, &[u8]); 3] = [
    ("a-default", include_bytes!(golden!("cases/a-default/image.png"))),
    ("b-rotated-fov", include_bytes!(golden!("cases/b-rotated-fov/image.png"))),
    ("c-human360-box", include_bytes!(golden!("cases/c-human360-box/image.png"))),
];

/// Run the bundled model and vocabulary on the sample panoramas; pictures in ./o3n-demo/.
#[derive(clap::Args, Debug)]
pub struct Args {
    /// Output folder (written whole or not at all; replaced if it holds only o3n outputs).
    #[arg(long, value_name = "DIR", default_value = "o3n-demo")]
    pub out: PathBuf,
}

/// The long help.
pub const AFTER_HELP: &str = "\
Bundled: the reference checkpoint (tests/golden/checkpoints/seed-7.safetensors: seeded random
weights, not a trained model), the default vocabulary (vehicle, person, road, building,
vegetation, terrain with the stand-in text embeddings of tests/golden/cases/a-default), the
three golden sample panoramas and the default calibration.
Writes <out>/model.o3n and <out>/vocab.o3v (for o3n run), and per sample
<out>/<sample>/{labels.npy, scores.npy, bev.png, overlay.png, occupancy.ply}.";

/// The default vocabulary: names and text rows.
///
/// # Errors
/// None in practice (the bundled files are fixed); a malformed `.npy` otherwise.
pub fn default_vocabulary() -> Result<(Vec<String>, Vec<Vec<f32>>)> {
    let names: Vec<String> =
        NAMES.lines().map(str::trim).filter(|l| !l.is_empty()).map(str::to_string).collect();
    let npy = npyz::NpyFile::new(TEXTS).context("bundled text embeddings")?;
    let shape: Vec<usize> = npy.shape().iter().map(|&d| d as usize).collect();
    let data = npy.into_vec::<f32>().context("bundled text embeddings")?;
    ensure!(
        shape.len() == 2 && shape[0] == names.len(),
        "bundled text embeddings: shape {shape:?} for {} names",
        names.len()
    );
    Ok((names, data.chunks(shape[1]).map(<[f32]>::to_vec).collect()))
}

/// The bundled model, vocabulary and default calibration as validated blobs.
///
/// # Errors
/// None in practice; a conversion or compilation failure otherwise (a bug).
pub fn bundled() -> Result<Blobs> {
    let model = crate::convert::convert_f32(CHECKPOINT)
        .with_context(|| format!("bundled checkpoint {CHECKPOINT_NAME}"))?;
    let model = Aligned::from_bytes(&model);
    let (names, rows) = default_vocabulary()?;
    let vocab = crate::vocab::compile(model.bytes(), &names, &rows)
        .map_err(|e| anyhow!("default vocabulary: {e}"))?;
    let params = CalibParams::default();
    let calib = Aligned::from_bytes(&crate::calib::to_blob(&params)?);
    Blobs::new(
        model,
        Aligned::from_bytes(&vocab.bytes),
        calib,
        params,
        [CHECKPOINT_NAME, "the default vocabulary", "the default calibration"],
    )
}

/// Run `o3n demo`.
///
/// # Errors
/// An output folder that cannot be written or replaced (one line naming it); nothing is left
/// at `--out` then.
pub fn run(a: Args) -> Result<()> {
    check_replaceable(&a.out)?;
    let blobs = bundled()?;
    let mut engine = blobs.engine()?;
    let stage = StagedDir::new(&a.out)?;
    for (name, blob) in [("model.o3n", blobs.model_bytes()), ("vocab.o3v", blobs.vocab_bytes())] {
        let p = stage.path().join(name);
        std::fs::write(&p, blob).with_context(|| format!("cannot write {}", p.display()))?;
    }
    say(format_args!(
        "o3n demo: model {CHECKPOINT_NAME} (reference weights, not trained), vocabulary {}, \
         default calibration",
        engine.names().join(", ")
    ));
    let mut report = Report::new(&engine.palette);
    for (sample, png) in SAMPLES {
        let img =
            image::load_from_memory(png).with_context(|| format!("bundled sample {sample}"))?;
        let pano = panorama(img, sample, &engine.params)?;
        let frame = engine.run(&pano.rgb).with_context(|| format!("sample {sample}"))?;
        write_outputs(&stage.path().join(sample), &pano.rgb, &frame, &engine)?;
        say(report.add(sample, &pano, &frame, &a.out.join(sample)));
    }
    stage.commit()?;
    say(report.summary().trim_end());
    let out = a.out.display();
    say(format_args!(
        "pictures: {out}/<sample>/bev.png and overlay.png; point clouds: occupancy.ply"
    ));
    say(format_args!(
        "your own panorama: o3n run --model {} --vocab {} --image PANO.png --out DIR",
        Path::new(&a.out).join("model.o3n").display(),
        Path::new(&a.out).join("vocab.o3v").display()
    ));
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_default_vocabulary_is_the_six_quadocc_classes() {
        let (names, rows) = default_vocabulary().unwrap();
        assert_eq!(names, crate::cmd::eval::CLASSES.map(str::to_string).to_vec());
        assert!(rows.iter().all(|r| r.len() == 512));
    }
}
