//! `o3n demo`: the bundled model, vocabulary and sample panoramas, end to end, with no
//! arguments: pictures in `./o3n-demo/`, and the IoU of every sample against its ground truth.
//!
//! What is bundled (compiled into the binary, so it runs from anywhere; `host/demo/`, rebuilt
//! by `tests/reference/demo-bundle.sh`, its `manifest.json` lists every file):
//! - the model: O3N-tiny trained on synthetic QuadOcc-like scenes
//!   (`tests/reference/trained/o3n-tiny.safetensors`, `tests/reference/TRAINING.md`) as the
//!   int8 blob `host/demo/o3n-tiny-int8.o3n` (`o3n convert --int8`, calibrated on the 32
//!   panoramas of the calib split), what the firmware runs; the f32 checkpoint too (1.4 MB),
//!   for `--f32`;
//! - the vocabulary: the six QuadOcc names with their all-MiniLM-L6-v2 text embeddings
//!   (`tests/reference/embeddings/`), compiled for the model as `o3n vocab` does;
//! - the samples: the first 8 frames of the held-out split (seeds 900000 to 900007, never
//!   trained on; day, night and dusk), each a 384 x 96 panorama with its 64 x 64 x 8 ground
//!   truth, run with the default calibration.

use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{anyhow, ensure, Context, Result};
use o3n_core::blob::Precision;
use o3n_core::merge::EMPTY;

use crate::blob::Aligned;
use crate::calib::CalibParams;
use crate::console::say;
use crate::eval::{parse_ground_truth, pct, quadocc_map, Confusion, BASE, CLASSES, IGNORED, NOVEL};
use crate::model::{precision_name, Blobs, Engine};
use crate::npy::StagedDir;
use crate::output::{check_replaceable, write_outputs};
use crate::panorama;
use crate::render;
use crate::summary::Report;

macro_rules! repo {
    ($path:literal) => {
        concat!(env!("CARGO_MANIFEST_DIR"), "/../", $path)
    };
}

/// The trained checkpoint (safetensors, f32).
const CHECKPOINT: &[u8] = include_bytes!(repo!("tests/reference/trained/o3n-tiny.safetensors"));
/// Where it comes from, for messages.
const CHECKPOINT_NAME: &str = "tests/reference/trained/o3n-tiny.safetensors";
/// Its int8 blob (`o3n convert --int8`, `host/demo/manifest.json`).
const INT8: &[u8] = include_bytes!(repo!("host/demo/o3n-tiny-int8.o3n"));
/// Where it comes from, for messages.
const INT8_NAME: &str = "host/demo/o3n-tiny-int8.o3n";
/// The committed text embeddings (`N x 512` f32 `.npy`) and their names, one a line.
const TEXTS: &[u8] = include_bytes!(repo!("tests/reference/embeddings/minilm-512.npy"));
const TEXT_NAMES: &str = include_str!(repo!("tests/reference/embeddings/names.txt"));

/// A bundled sample: its name (`<seed>-<lighting>`, the output subfolder), panorama (PNG) and
/// ground truth (`labels.npy`, QuadOcc ids).
struct Sample {
    name: &'static str,
    png: &'static [u8],
    labels: &'static [u8],
}

macro_rules! sample {
    ($name:literal) => {
        Sample {
            name: $name,
            png: include_bytes!(concat!(
                env!("CARGO_MANIFEST_DIR"),
                "/demo/samples/",
                $name,
                "/image.png"
            )),
            labels: include_bytes!(concat!(
                env!("CARGO_MANIFEST_DIR"),
                "/demo/samples/",
                $name,
                "/labels.npy"
            )),
        }
    };
}

/// The samples, in seed order.
const SAMPLES: [Sample; 8] = [
    sample!("900000-day"),
    sample!("900001-night"),
    sample!("900002-day"),
    sample!("900003-day"),
    sample!("900004-night"),
    sample!("900005-night"),
    sample!("900006-night"),
    sample!("900007-dusk"),
];

/// Run the bundled trained model (int8) on 8 sample panoramas, score them against their
/// ground truth; pictures in ./o3n-demo/.
#[derive(clap::Args, Debug)]
pub struct Args {
    /// Output folder (written whole or not at all; replaced if it holds only o3n outputs).
    #[arg(long, value_name = "DIR", default_value = "o3n-demo")]
    pub out: PathBuf,
    /// Run the f32 pass (the bundled checkpoint, converted) instead of the int8 one.
    #[arg(long)]
    pub f32: bool,
}

/// The long help.
pub const AFTER_HELP: &str = "\
Bundled: O3N-tiny trained on synthetic QuadOcc-like scenes
(tests/reference/trained/o3n-tiny.safetensors) as its int8 blob
(host/demo/o3n-tiny-int8.o3n, what the firmware runs; --f32 runs the checkpoint in f32
instead), the six QuadOcc names with their all-MiniLM-L6-v2 text embeddings, 8 held-out
synthetic panoramas (seeds 900000..900007, never trained on) with their 64 x 64 x 8 ground
truth, and the default calibration.
Writes <out>/model.o3n and <out>/vocab.o3v (for o3n run and o3n eval), and per sample
<out>/<sample>/{labels.npy, scores.npy, bev.png, overlay.png, occupancy.ply, truth.png}
(truth.png: the ground truth's bird's-eye map, beside bev.png). Prints, per sample and over
all 8, the IoU of each class, mIoU, novel and base mIoU and the geometry IoU, counted as
o3n eval counts them (o3n eval --data host/demo/samples in a clone gives the same overall
numbers).";

/// The default vocabulary: the six QuadOcc names and their rows of the committed text
/// embeddings.
///
/// # Errors
/// None in practice (the bundled files are fixed); a malformed `.npy` or a missing name
/// otherwise.
pub fn default_vocabulary() -> Result<(Vec<String>, Vec<Vec<f32>>)> {
    let have: Vec<&str> = TEXT_NAMES.lines().map(str::trim).collect();
    let npy = npyz::NpyFile::new(TEXTS).context("bundled text embeddings")?;
    let shape: Vec<usize> = npy.shape().iter().map(|&d| d as usize).collect();
    let data = npy.into_vec::<f32>().context("bundled text embeddings")?;
    ensure!(
        shape.len() == 2 && shape[0] == have.len() && data.len() == shape[0] * shape[1],
        "bundled text embeddings: shape {shape:?} for {} names",
        have.len()
    );
    let mut rows = Vec::new();
    for name in CLASSES {
        let i = have
            .iter()
            .position(|n| *n == name)
            .with_context(|| format!("bundled text embeddings: no {name}"))?;
        rows.push(data[i * shape[1]..(i + 1) * shape[1]].to_vec());
    }
    Ok((CLASSES.map(str::to_string).to_vec(), rows))
}

/// The bundled model (int8, or the checkpoint converted to f32), the default vocabulary
/// compiled for it and the default calibration, as validated blobs.
///
/// # Errors
/// None in practice; a conversion or compilation failure otherwise (a bug).
pub fn bundled(precision: Precision) -> Result<Blobs> {
    let (model, name) = match precision {
        Precision::Int8 => (Aligned::from_bytes(INT8), INT8_NAME),
        Precision::F32 => {
            let blob = crate::convert::convert_f32(CHECKPOINT)
                .with_context(|| format!("bundled checkpoint {CHECKPOINT_NAME}"))?;
            (Aligned::from_bytes(&blob), CHECKPOINT_NAME)
        }
    };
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
        [name, "the default vocabulary", "the default calibration"],
    )
}

/// Ground truth (QuadOcc ids) as labels of the engine's vocabulary, for its pictures:
/// unobserved voxels (255) are drawn empty.
fn truth_labels(gt: &[u8], engine: &Engine<'_>) -> Vec<u8> {
    let mut to_label = [EMPTY; 256];
    for (k, class) in CLASSES.iter().enumerate() {
        if let Some(i) = engine.names().iter().position(|n| n == class) {
            to_label[k + 1] = i as u8;
        }
    }
    gt.iter().map(|&g| if g == IGNORED { EMPTY } else { to_label[usize::from(g)] }).collect()
}

/// The IoU table: one row per sample and the total, columns mIoU, novel, base, the six
/// classes in the paper's order, geometry.
fn iou_table(rows: &[(&str, Confusion)], all: &Confusion) -> String {
    let classes: Vec<usize> = NOVEL.iter().chain(&BASE).copied().collect();
    let mut head: Vec<String> = ["mIoU", "novel", "base"].map(str::to_string).to_vec();
    head.extend(classes.iter().map(|&k| CLASSES[k - 1].to_string()));
    head.push("geometry".to_string());
    let cells = |c: &Confusion| {
        let mut v = vec![pct(c.miou_all()), pct(c.miou(&NOVEL)), pct(c.miou(&BASE))];
        v.extend(classes.iter().map(|&k| pct(c.iou(k))));
        v.push(pct(c.geometry_iou()));
        v
    };
    let total = format!("all {}", rows.len());
    let mut table: Vec<(String, Vec<String>)> =
        rows.iter().map(|(n, c)| (n.to_string(), cells(c))).collect();
    table.push((total, cells(all)));
    let nw = table.iter().map(|(n, _)| n.len()).max().unwrap_or(6).max(6);
    let widths: Vec<usize> = head.iter().map(|h| h.len().max(6)).collect();
    let line = |name: &str, v: &[String]| {
        let mut s = format!("  {name:<nw$}");
        for (x, w) in v.iter().zip(&widths) {
            s.push_str(&format!("  {x:>w$}"));
        }
        s
    };
    let mut s = String::from(
        "  IoU (%) against the ground truth (unobserved voxels not scored; '-': no such voxel \
         predicted or present):\n",
    );
    s.push_str(&line("sample", &head));
    s.push('\n');
    for (name, v) in &table {
        s.push_str(&line(name, v));
        s.push('\n');
    }
    s
}

/// Run `o3n demo`.
///
/// # Errors
/// An output folder that cannot be written or replaced (one line naming it); nothing is left
/// at `--out` then.
pub fn run(a: Args) -> Result<()> {
    let start = Instant::now();
    check_replaceable(&a.out)?;
    let precision = if a.f32 { Precision::F32 } else { Precision::Int8 };
    let blobs = bundled(precision)?;
    let mut engine = blobs.engine()?;
    let stage = StagedDir::new(&a.out)?;
    for (name, blob) in [("model.o3n", blobs.model_bytes()), ("vocab.o3v", blobs.vocab_bytes())] {
        let p = stage.path().join(name);
        std::fs::write(&p, blob).with_context(|| format!("cannot write {}", p.display()))?;
    }
    let model = match precision {
        Precision::Int8 => format!("{INT8_NAME}, the int8 pass (what the firmware runs)"),
        Precision::F32 => format!("{CHECKPOINT_NAME}, the f32 pass"),
    };
    say(format_args!(
        "o3n demo: O3N-tiny trained on synthetic scenes ({CHECKPOINT_NAME}) as {model}; \
         vocabulary {} (all-MiniLM-L6-v2 texts); default calibration",
        engine.names().join(", ")
    ));
    say(format_args!(
        "{} held-out synthetic panoramas (seeds 900000..900007, never trained on) with ground \
         truth:",
        SAMPLES.len()
    ));
    let map = quadocc_map(engine.names());
    let mut report = Report::new(&engine);
    let mut all = Confusion::default();
    let mut rows = Vec::new();
    for s in &SAMPLES {
        let img =
            image::load_from_memory(s.png).with_context(|| format!("bundled sample {}", s.name))?;
        let pano = panorama::from_image(img, s.name, &engine.params)?;
        let gt = parse_ground_truth(s.labels, &format!("bundled sample {}", s.name))?;
        let frame = engine.run(&pano.rgb).with_context(|| format!("sample {}", s.name))?;
        let dir = stage.path().join(s.name);
        write_outputs(&dir, &pano.rgb, &frame, &engine)?;
        let truth = render::bev_titled(
            &truth_labels(&gt, &engine),
            &engine.palette,
            "ground truth: highest occupied voxel per column (unobserved as empty)",
        );
        render::save_png(&truth, &dir.join("truth.png"))?;
        let mut c = Confusion::default();
        c.add_frame(&gt, &frame.labels, &map);
        all.add_frame(&gt, &frame.labels, &map);
        let line = report.add(s.name, &pano, &frame, &a.out.join(s.name));
        say(format_args!("{line}; mIoU {}", pct(c.miou_all())));
        rows.push((s.name, c));
    }
    stage.commit()?;
    say(report.summary().trim_end());
    say(iou_table(&rows, &all).trim_end());
    let out = a.out.display();
    say(format_args!(
        "pictures: {out}/<sample>/bev.png (predicted) beside truth.png (ground truth), and \
         overlay.png; point clouds: occupancy.ply"
    ));
    say(format_args!(
        "your own panorama: o3n run --model {} --vocab {} --image PANO.png --out DIR",
        Path::new(&a.out).join("model.o3n").display(),
        Path::new(&a.out).join("vocab.o3v").display()
    ));
    say(format_args!(
        "{} pass, {} samples in {:.1} s",
        precision_name(precision),
        SAMPLES.len(),
        start.elapsed().as_secs_f64()
    ));
    Ok(())
}

#[cfg(test)]
mod tests {
    use o3n_core::qops::QParams;
    use o3n_core::qweights::QWeights;

    use super::*;

    #[test]
    fn the_default_vocabulary_is_the_six_quadocc_classes() {
        let (names, rows) = default_vocabulary().unwrap();
        assert_eq!(names, CLASSES.map(str::to_string).to_vec());
        assert!(rows.iter().all(|r| r.len() == 512));
        // Unit rows, all different (the MiniLM embeddings, not a placeholder).
        for (i, r) in rows.iter().enumerate() {
            let n: f32 = r.iter().map(|x| x * x).sum();
            assert!((n - 1.0).abs() < 1e-4, "{}: |t|^2 = {n}", names[i]);
            assert!(rows[..i].iter().all(|q| q != r));
        }
    }

    /// The bundled int8 blob is the bundled checkpoint quantised with the blob's own
    /// activation table: it cannot drift from the checkpoint (the table's calibration is
    /// checked by `tests/reference/demo-bundle.sh --check`).
    #[test]
    fn the_int8_blob_is_the_checkpoint_quantised() {
        let blob = Aligned::from_bytes(INT8);
        let w = QWeights::parse(blob.bytes()).unwrap();
        let q: Vec<QParams> = (0..w.q.scale.len())
            .map(|i| QParams { scale: w.q.scale[i], zero: w.q.zero[i], inv_scale: w.q.inv[i] })
            .collect();
        let again = crate::quantize::quantise_with(CHECKPOINT, q).unwrap();
        assert!(again == INT8, "host/demo/o3n-tiny-int8.o3n is not the checkpoint quantised");
    }

    #[test]
    fn both_bundles_validate_and_the_samples_have_ground_truth() {
        for p in [Precision::Int8, Precision::F32] {
            assert_eq!(bundled(p).unwrap().precision(), p);
        }
        for s in &SAMPLES {
            let gt = parse_ground_truth(s.labels, s.name).unwrap();
            let observed_occupied = gt.iter().filter(|&&g| g != 0 && g != IGNORED).count();
            assert!(observed_occupied > 1000, "{}: {observed_occupied}", s.name);
            let img = image::load_from_memory(s.png).unwrap();
            assert_eq!((img.width(), img.height()), (384, 96), "{}", s.name);
        }
    }

    #[test]
    fn truth_pictures_draw_unobserved_voxels_empty() {
        let blobs = bundled(Precision::Int8).unwrap();
        let engine = blobs.engine().unwrap();
        let gt = [0, 1, 3, 6, IGNORED, 2];
        let l = truth_labels(&gt, &engine);
        // vehicle, person, road, building, vegetation, terrain: ids 0..5 of the vocabulary.
        assert_eq!(l, [EMPTY, 0, 2, 5, EMPTY, 1]);
    }
}
