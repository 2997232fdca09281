//! `o3n run`: the model (f32 or int8, as the blob says) on one panorama or a folder of them;
//! labels, scores, pictures and a point cloud per image, and a summary (voxels per class,
//! time per block, arena).
//!
//! The pieces `o3n eval` and `o3n demo` share live here too: [`Blobs`] (the three validated
//! blobs), [`Model`] (a model blob of either precision), [`Engine`] (one pass with per-block
//! timing and the occupancy head's confidence), [`panorama`] (any PNG or JPEG to the model's
//! 384 x 96 band) and [`write_outputs`].

use std::ops::ControlFlow;
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use anyhow::{anyhow, bail, ensure, Context, Result};
use image::{imageops, DynamicImage};
use indicatif::{ProgressBar, ProgressStyle};
use o3n_core::blob::Precision;
use o3n_core::merge::{EMPTY, UNNAMED};
use o3n_core::qops::QParams;
use o3n_core::qweights::QWeights;
use o3n_core::{Calibration, Observer, Summary, Vocab, Weights, TINY};

use crate::blob::Aligned;
use crate::calib::CalibParams;
use crate::npy::{write_f32, write_u8, StagedDir};
use crate::render::{self, Palette};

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
}

/// Aspect ratios are accepted within this relative tolerance (1%).
pub const ASPECT_TOLERANCE: f64 = 0.01;

/// A panorama converted to the model's input.
#[derive(Clone, Debug)]
pub struct Panorama {
    /// `96 x 384 x 3` RGB, row-major.
    pub rgb: Vec<u8>,
    /// How it was made, e.g. `2048 x 1024 equirectangular, rows 341..853 cropped, resized`.
    pub how: String,
}

/// Convert a decoded image to the model's band (the filter of [`AFTER_HELP`]); `source` names
/// it in messages, `params` gives the band a full 2:1 panorama is cropped to.
///
/// # Errors
/// An empty image, or one whose aspect is neither 4:1 nor 2:1 (within 1%).
pub fn panorama(img: DynamicImage, source: &str, params: &CalibParams) -> Result<Panorama> {
    let rgb = img.into_rgb8();
    let (w, h) = rgb.dimensions();
    let [th, tw] = TINY.image;
    let (tw, th) = (tw as u32, th as u32);
    ensure!(w > 0 && h > 0, "{source}: the image is empty");
    let aspect = f64::from(w) / f64::from(h);
    let near = |a: f64| (aspect / a - 1.0).abs() <= ASPECT_TOLERANCE;
    let [e_min, e_max] = params.band_deg;
    let (band, how) = if near(4.0) {
        (rgb, format!("{w} x {h} band"))
    } else if near(2.0) {
        let row =
            |e: f64| ((f64::from(h) * (90.0 - e) / 180.0).round().clamp(0.0, f64::from(h))) as u32;
        let (y0, y1) = (row(e_max), row(e_min));
        ensure!(
            y1 > y0,
            "{source}: {w} x {h} is too small to crop the band {e_min}..{e_max} degrees from; \
             give a larger panorama"
        );
        let crop = imageops::crop_imm(&rgb, 0, y0, w, y1 - y0).to_image();
        (crop, format!("{w} x {h} equirectangular, rows {y0}..{y1} ({e_min}..{e_max} deg)"))
    } else {
        bail!(
            "{source}: image is {w} x {h} (aspect {aspect:.2}:1), not a panorama band; o3n takes \
             an ERP band of aspect 4:1 (resized to {tw} x {th}) or a full 2:1 equirectangular \
             panorama (its {e_min}..{e_max} degree rows cropped, then resized)"
        )
    };
    if band.dimensions() == (tw, th) {
        let how = if how.ends_with("band") { how + ", used as is" } else { how };
        return Ok(Panorama { rgb: band.into_raw(), how });
    }
    let out = imageops::resize(&band, tw, th, imageops::FilterType::Triangle);
    Ok(Panorama { rgb: out.into_raw(), how: format!("{how}, resized to {tw} x {th}") })
}

/// Read a PNG or JPEG and convert it with [`panorama`].
///
/// # Errors
/// An unreadable or undecodable file, or a refused size.
pub fn load_panorama(path: &Path, params: &CalibParams) -> Result<Panorama> {
    // The format comes from the bytes, not the extension (a PNG named .jpg still reads).
    let what = || format!("cannot read image {} (PNG or JPEG expected)", path.display());
    let img = image::ImageReader::open(path)
        .and_then(image::ImageReader::with_guessed_format)
        .with_context(what)?
        .decode()
        .with_context(what)?;
    panorama(img, &path.display().to_string(), params)
}

/// A validated model blob of either precision: the f32 pass ([`o3n_core::infer`]) or the
/// int8 one ([`o3n_core::qpipeline::infer_int8`], what the firmware runs). The weight trees
/// are kilobytes of slice views, of different sizes, so each is boxed.
#[derive(Clone, Debug)]
pub enum Model<'a> {
    /// An f32 blob (`o3n convert`).
    F32(Box<Weights<'a>>),
    /// An int8 blob (`o3n convert --int8`).
    Int8(Box<QWeights<'a>>),
}

impl<'a> Model<'a> {
    /// Validate a model blob as the precision its header names.
    ///
    /// # Errors
    /// As [`Weights::parse`] and [`QWeights::parse`].
    pub fn parse(bytes: &'a [u8]) -> Result<Self, o3n_core::Error> {
        match Weights::parse(bytes) {
            Err(o3n_core::Error::WrongPrecision) => {
                QWeights::parse(bytes).map(|w| Model::Int8(Box::new(w)))
            }
            r => r.map(|w| Model::F32(Box::new(w))),
        }
    }

    /// The blob's checksum (vocabularies record it).
    pub fn checksum(&self) -> u32 {
        match self {
            Model::F32(w) => w.checksum,
            Model::Int8(w) => w.checksum,
        }
    }

    /// The blob's precision.
    pub fn precision(&self) -> Precision {
        match self {
            Model::F32(_) => Precision::F32,
            Model::Int8(_) => Precision::Int8,
        }
    }

    /// One image through the pass of the blob's precision ([`o3n_core::infer_observed`] or
    /// [`o3n_core::qpipeline::infer_int8_observed`]), `obs` seeing its blocks; `arena` holds at
    /// least [`arena_bytes`] of that precision.
    ///
    /// # Errors
    /// The core's.
    pub fn infer_observed<O: Observer>(
        &self,
        image: &[u8],
        cal: &Calibration<'_>,
        vocab: &Vocab<'_>,
        arena: &mut [u8],
        labels: &mut [u8],
        obs: &mut O,
    ) -> Result<Summary, o3n_core::Error> {
        match self {
            Model::F32(w) => o3n_core::infer_observed(w, image, cal, vocab, arena, labels, obs),
            Model::Int8(w) => {
                o3n_core::qpipeline::infer_int8_observed(w, image, cal, vocab, arena, labels, obs)
            }
        }
    }
}

/// `f32` or `int8`.
pub fn precision_name(p: Precision) -> &'static str {
    match p {
        Precision::F32 => "f32",
        Precision::Int8 => "int8",
    }
}

/// Arena bytes the pass of `p` needs for any vocabulary (16 entries): the f32 core's
/// `ARENA_BYTES` or the int8 core's `QARENA_BYTES`.
pub fn arena_bytes(p: Precision) -> usize {
    match p {
        Precision::F32 => o3n_core::plan::ARENA_BYTES,
        Precision::Int8 => o3n_core::plan::QARENA_BYTES,
    }
}

/// The three blobs of a run in aligned memory, each validated, the vocabulary checked against
/// the model, and the calibration's parameters (for the pictures).
pub struct Blobs {
    model: Aligned,
    vocab: Aligned,
    calib: Aligned,
    params: CalibParams,
    precision: Precision,
}

impl Blobs {
    /// Read and validate the blobs; the default calibration when `calib` is `None`.
    ///
    /// # Errors
    /// An unreadable file or a blob the core refuses, each naming the file and what makes a
    /// good one; a vocabulary compiled against another model.
    pub fn read(model: &Path, vocab: &Path, calib: Option<&Path>) -> Result<Self> {
        let m = Aligned::read(model)?;
        let v = Aligned::read(vocab)?;
        let (c, params, c_name) = match calib {
            Some(p) => {
                let c = Aligned::read(p)?;
                let cal = Calibration::parse(c.bytes(), &TINY).map_err(|e| {
                    anyhow!(
                        "{}: not a usable calibration blob: {e}; make one with o3n calib",
                        p.display()
                    )
                })?;
                let params = CalibParams::from_recorded(cal.params)
                    .with_context(|| format!("{}: recorded parameters", p.display()))?;
                (c, params, p.display().to_string())
            }
            None => (
                Aligned::from_bytes(&crate::calib::default_blob()?),
                CalibParams::default(),
                "the default calibration".to_string(),
            ),
        };
        Self::new(
            m,
            v,
            c,
            params,
            [&model.display().to_string(), &vocab.display().to_string(), &c_name],
        )
    }

    /// Blobs already in memory (the demo's), with the parameters the calibration was made
    /// from; `names` (model, vocabulary, calibration) are used in messages.
    ///
    /// # Errors
    /// As [`Blobs::read`].
    pub fn new(
        model: Aligned,
        vocab: Aligned,
        calib: Aligned,
        params: CalibParams,
        names: [&str; 3],
    ) -> Result<Self> {
        let [mn, vn, cn] = names;
        let w = Model::parse(model.bytes()).map_err(|e| {
            anyhow!("{mn}: not a usable model blob: {e}; make one with o3n convert")
        })?;
        let v = Vocab::parse(vocab.bytes(), &TINY).map_err(|e| {
            anyhow!("{vn}: not a usable vocabulary blob: {e}; compile one with o3n vocab")
        })?;
        Calibration::parse(calib.bytes(), &TINY).map_err(|e| {
            anyhow!("{cn}: not a usable calibration blob: {e}; make one with o3n calib")
        })?;
        if v.model_checksum != w.checksum() {
            bail!(
                "{vn}: compiled for another model than {mn} (model checksum {:08x}, this one \
                 {:08x}); compile it again with o3n vocab --model {mn}",
                v.model_checksum,
                w.checksum()
            );
        }
        let precision = w.precision();
        if v.precision != precision {
            bail!(
                "{vn}: an {} vocabulary for the {} model {mn}; compile it again with o3n vocab \
                 --model {mn}",
                precision_name(v.precision),
                precision_name(precision)
            );
        }
        Ok(Blobs { model, vocab, calib, params, precision })
    }

    /// The same model and vocabulary with another calibration blob, made from `params`.
    ///
    /// # Errors
    /// A calibration blob the core refuses.
    pub fn with_calibration(self, calib: Aligned, params: CalibParams) -> Result<Self> {
        Calibration::parse(calib.bytes(), &TINY)
            .map_err(|e| anyhow!("internal error: a computed calibration fails: {e}"))?;
        Ok(Blobs { calib, params, ..self })
    }

    /// The model blob's bytes.
    pub fn model_bytes(&self) -> &[u8] {
        self.model.bytes()
    }

    /// The vocabulary blob's bytes.
    pub fn vocab_bytes(&self) -> &[u8] {
        self.vocab.bytes()
    }

    /// The calibration's parameters.
    pub fn params(&self) -> &CalibParams {
        &self.params
    }

    /// The model's precision (the pass [`Blobs::engine`] runs).
    pub fn precision(&self) -> Precision {
        self.precision
    }

    /// An engine over these blobs, with its own arena.
    ///
    /// # Errors
    /// None in practice: the blobs were validated by [`Blobs::new`].
    pub fn engine(&self) -> Result<Engine<'_>> {
        let err = |e: o3n_core::Error| anyhow!("internal error: a validated blob fails: {e}");
        let weights = Model::parse(self.model.bytes()).map_err(err)?;
        let vocab = Vocab::parse(self.vocab.bytes(), &TINY).map_err(err)?;
        let cal = Calibration::parse(self.calib.bytes(), &TINY).map_err(err)?;
        let names: Vec<String> = (0..vocab.len()).map(|i| vocab.name(i).to_string()).collect();
        Ok(Engine {
            weights,
            vocab,
            cal,
            params: self.params,
            palette: Palette::new(&names),
            names,
            arena: vec![0u128; arena_bytes(self.precision).div_ceil(16)],
        })
    }
}

/// The blocks of the SPEC's table, as the summary names them (block 13 is the time from the
/// last block output to the end of the pass).
pub const BLOCKS: [&str; 14] = [
    "00_input",
    "01_encoder",
    "02_decoder",
    "03_flosp_cube",
    "04_flosp_cylinder",
    "05_psm_stage1",
    "06_psm_stage2",
    "07_voxelise",
    "08_unet",
    "09_occupancy_head",
    "10_distiller",
    "11_cost",
    "12_oca",
    "13_merge",
];

/// What one pass gives.
#[derive(Clone, Debug)]
pub struct Frame {
    /// `64 x 64 x 8` labels (vocabulary ids, 254, 255).
    pub labels: Vec<u8>,
    /// `64 x 64 x 8` softmax probability of the occupancy head's chosen class.
    pub scores: Vec<f32>,
    /// Time of each block of [`BLOCKS`]: from the previous block's output to its own (the
    /// observer's own work excluded).
    pub blocks: [Duration; 14],
    /// The whole pass.
    pub total: Duration,
    /// Arena bytes the plan used.
    pub arena_bytes: usize,
}

/// Times each block and keeps the occupancy logits (an int8 pass's dequantised).
struct Timer {
    last: Instant,
    blocks: [Duration; 14],
    logits: Vec<f32>,
}

impl Timer {
    /// Charge the time since the last block output to block `name`'s number; keep the logits.
    fn see(&mut self, name: &str, logits: impl FnOnce(&mut Vec<f32>)) {
        let now = Instant::now();
        let k = name.get(..2).and_then(|d| d.parse::<usize>().ok()).unwrap_or(0).min(13);
        self.blocks[k] += now - self.last;
        if name == "09_occupancy_logits" {
            self.logits.clear();
            logits(&mut self.logits);
        }
        self.last = Instant::now();
    }
}

impl Observer for Timer {
    fn block(&mut self, name: &'static str, _shape: &[usize], data: &[f32]) -> ControlFlow<()> {
        self.see(name, |l| l.extend_from_slice(data));
        ControlFlow::Continue(())
    }

    fn qblock(
        &mut self,
        name: &'static str,
        _shape: &[usize],
        data: &[i8],
        q: QParams,
    ) -> ControlFlow<()> {
        // One scale per tensor: the dequantised logits keep the int8 order (and ties), so
        // the confidence is of the class the int8 head chose.
        self.see(name, |l| l.extend(data.iter().map(|&v| q.dequantize(v))));
        ControlFlow::Continue(())
    }
}

/// `scores.npy`: per voxel, the softmax probability (over the `classes` logits, channel-first
/// `classes x voxels`) of the first maximum, `1 / sum_c exp(l_c - max)`, in f64.
pub fn head_confidence(logits: &[f32], classes: usize) -> Vec<f32> {
    let n = logits.len() / classes.max(1);
    (0..n)
        .map(|i| {
            let max = (0..classes).map(|c| logits[c * n + i]).fold(f32::NEG_INFINITY, f32::max);
            let sum: f64 =
                (0..classes).map(|c| (f64::from(logits[c * n + i]) - f64::from(max)).exp()).sum();
            (1.0 / sum) as f32
        })
        .collect()
}

/// One pass at a time over validated blobs.
pub struct Engine<'a> {
    weights: Model<'a>,
    vocab: Vocab<'a>,
    cal: Calibration<'a>,
    /// The calibration's parameters (pictures, masks).
    pub params: CalibParams,
    /// Colours and names of the labels.
    pub palette: Palette,
    names: Vec<String>,
    arena: Vec<u128>,
}

impl Engine<'_> {
    /// The vocabulary's entry names, in order (label `i` is entry `i`).
    pub fn names(&self) -> &[String] {
        &self.names
    }

    /// The pass this engine runs.
    pub fn precision(&self) -> Precision {
        self.weights.precision()
    }

    /// Run one image through the f32 or the int8 pass (the model blob's precision).
    ///
    /// # Shapes
    /// `image`: `96 x 384 x 3` RGB.
    ///
    /// # Errors
    /// The core's, for an image of another size (the blobs were validated).
    pub fn run(&mut self, image: &[u8]) -> Result<Frame> {
        let mut labels = vec![0u8; TINY.grid_voxels()];
        let start = Instant::now();
        let mut t = Timer { last: start, blocks: [Duration::ZERO; 14], logits: Vec::new() };
        let arena = bytemuck::cast_slice_mut(&mut self.arena);
        let summary = self
            .weights
            .infer_observed(image, &self.cal, &self.vocab, arena, &mut labels, &mut t)
            .map_err(|e| anyhow!("inference failed: {e}"))?;
        let end = Instant::now();
        t.blocks[13] += end - t.last;
        ensure!(
            t.logits.len() == TINY.occ_classes * TINY.grid_voxels(),
            "internal error: the pass showed no occupancy logits"
        );
        Ok(Frame {
            scores: head_confidence(&t.logits, TINY.occ_classes),
            labels,
            blocks: t.blocks,
            total: end - start,
            arena_bytes: summary.arena_bytes,
        })
    }
}

/// The files [`write_outputs`] writes (and `o3n demo`'s blobs and ground-truth map): an
/// existing output folder holding nothing else may be replaced.
pub const OUTPUT_FILES: [&str; 8] = [
    "labels.npy",
    "scores.npy",
    "bev.png",
    "overlay.png",
    "occupancy.ply",
    "model.o3n",
    "vocab.o3v",
    "truth.png",
];

/// Write `labels.npy`, `scores.npy`, `bev.png`, `overlay.png` and `occupancy.ply` of a frame
/// into `dir` (created).
///
/// # Errors
/// A write failure, naming the file.
pub fn write_outputs(dir: &Path, image: &[u8], frame: &Frame, engine: &Engine<'_>) -> Result<()> {
    std::fs::create_dir_all(dir).with_context(|| format!("cannot create {}", dir.display()))?;
    let g = TINY.grid;
    write_u8(&dir.join("labels.npy"), &g, &frame.labels)?;
    write_f32(&dir.join("scores.npy"), &g, &frame.scores)?;
    render::save_png(&render::bev(&frame.labels, &engine.palette), &dir.join("bev.png"))?;
    let overlay = render::overlay(image, &frame.labels, &engine.palette, &engine.params);
    render::save_png(&overlay, &dir.join("overlay.png"))?;
    let p = dir.join("occupancy.ply");
    std::fs::write(&p, render::ply(&frame.labels, &engine.palette, &engine.params))
        .with_context(|| format!("cannot write {}", p.display()))?;
    Ok(())
}

/// Refuse to replace `out` unless it is absent, or a folder holding only o3n outputs
/// ([`OUTPUT_FILES`], directly or in subfolders one level down).
///
/// # Errors
/// `out` is a file, or a folder with anything else in it.
pub fn check_replaceable(out: &Path) -> Result<()> {
    fn ours(dir: &Path, depth: usize) -> bool {
        let Ok(entries) = std::fs::read_dir(dir) else { return false };
        entries.into_iter().all(|e| {
            let Ok(e) = e else { return false };
            let Ok(t) = e.file_type() else { return false };
            let name = e.file_name();
            if t.is_file() {
                OUTPUT_FILES.iter().any(|f| name == *f)
            } else {
                t.is_dir() && depth == 0 && ours(&e.path(), 1)
            }
        })
    }
    if !out.exists() {
        return Ok(());
    }
    ensure!(out.is_dir(), "{}: exists and is not a folder; choose another --out", out.display());
    ensure!(
        ours(out, 0),
        "{}: exists and holds files o3n did not write; choose another --out or remove it",
        out.display()
    );
    Ok(())
}

/// The PNG and JPEG files of a folder, sorted by name.
///
/// # Errors
/// An unreadable folder, no image in it, or two images with the same stem (they would share
/// an output folder).
pub fn images_in(dir: &Path) -> Result<Vec<PathBuf>> {
    let mut v: Vec<PathBuf> = std::fs::read_dir(dir)
        .with_context(|| format!("cannot read folder {}", dir.display()))?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| {
            p.is_file()
                && p.extension().and_then(|e| e.to_str()).is_some_and(|e| {
                    ["png", "jpg", "jpeg"].contains(&e.to_ascii_lowercase().as_str())
                })
        })
        .collect();
    v.sort();
    ensure!(!v.is_empty(), "{}: holds no .png or .jpg image", dir.display());
    for (i, a) in v.iter().enumerate() {
        if let Some(b) = v[i + 1..].iter().find(|b| b.file_stem() == a.file_stem()) {
            bail!("{} and {} would both write {}; rename one", a.display(), b.display(), stem(a));
        }
    }
    Ok(v)
}

/// A file's stem as text (the output subfolder of a batch).
pub fn stem(p: &Path) -> String {
    p.file_stem().map_or_else(|| "image".to_string(), |s| s.to_string_lossy().into_owned())
}

/// `1234567` as `1,234,567`.
pub fn thousands(n: usize) -> String {
    let s = n.to_string();
    let mut out = String::new();
    for (i, ch) in s.chars().enumerate() {
        if i > 0 && (s.len() - i) % 3 == 0 {
            out.push(',');
        }
        out.push(ch);
    }
    out
}

/// Accumulates the summary of one or more frames.
pub struct Report {
    palette: Palette,
    precision: Precision,
    counts: [usize; 256],
    blocks: [Duration; 14],
    total: Duration,
    frames: usize,
    arena_bytes: usize,
}

impl Report {
    /// An empty report for an engine's vocabulary and pass.
    pub fn new(engine: &Engine<'_>) -> Self {
        Report {
            palette: engine.palette.clone(),
            precision: engine.precision(),
            counts: [0; 256],
            blocks: [Duration::ZERO; 14],
            total: Duration::ZERO,
            frames: 0,
            arena_bytes: 0,
        }
    }

    /// Add a frame; returns its one-line account (`name`, how the image was made, occupied
    /// voxels, time, where it went).
    pub fn add(&mut self, name: &str, pano: &Panorama, frame: &Frame, dest: &Path) -> String {
        let c = render::counts(&frame.labels);
        for (a, b) in self.counts.iter_mut().zip(c) {
            *a += b;
        }
        for (a, b) in self.blocks.iter_mut().zip(frame.blocks) {
            *a += b;
        }
        self.total += frame.total;
        self.frames += 1;
        self.arena_bytes = frame.arena_bytes;
        let occupied = frame.labels.len() - c[usize::from(EMPTY)];
        format!(
            "{name}: {}; {} occupied voxels of {}; {:.0} ms -> {}",
            pano.how,
            thousands(occupied),
            thousands(frame.labels.len()),
            frame.total.as_secs_f64() * 1e3,
            dest.display()
        )
    }

    /// The summary: voxels per class beside the time per block, then the arena.
    pub fn summary(&self) -> String {
        let n = self.frames.max(1);
        let all: usize = self.counts.iter().sum();
        let mut left = Vec::new();
        let labels: Vec<u8> = (0..self.palette.len() as u8).chain([UNNAMED, EMPTY]).collect();
        let width = labels.iter().map(|&l| self.palette.name(l).len()).max().unwrap_or(5).max(7);
        let head = if self.frames > 1 { "voxels (all images)" } else { "voxels" };
        let cw = head.len().max(10);
        left.push(format!("{:<width$}  {head:>cw$}  {:>6}", "class", "share"));
        for &l in &labels {
            let c = self.counts[usize::from(l)];
            let share = 100.0 * c as f64 / all.max(1) as f64;
            let name = match l {
                UNNAMED => "unnamed",
                _ => self.palette.name(l),
            };
            left.push(format!("{name:<width$}  {:>cw$}  {share:>5.1}%", thousands(c)));
        }
        let mut right = Vec::new();
        let head = if self.frames > 1 { "ms (mean)" } else { "ms" };
        right.push(format!("{:<18} {head:>10}", "block"));
        for (name, d) in BLOCKS.iter().zip(self.blocks) {
            right.push(format!("{name:<18} {:>10.1}", d.as_secs_f64() * 1e3 / n as f64));
        }
        right.push(format!("{:<18} {:>10.1}", "total", self.total.as_secs_f64() * 1e3 / n as f64));
        let lw = left.iter().map(String::len).max().unwrap_or(0);
        let mut s = String::new();
        for i in 0..left.len().max(right.len()) {
            let l = left.get(i).map_or("", String::as_str);
            let r = right.get(i).map_or("", String::as_str);
            s.push_str(format!("  {l:<lw$}    {r}").trim_end());
            s.push('\n');
        }
        let (core, arena) = match self.precision {
            Precision::F32 => ("f32", "ARENA_BYTES"),
            Precision::Int8 => ("int8", "QARENA_BYTES"),
        };
        s.push_str(&format!(
            "  arena: {} bytes used by the plan for {} vocabulary entries (the {core} core's \
             {arena}, for 16: {})\n",
            thousands(self.arena_bytes),
            self.palette.len(),
            thousands(arena_bytes(self.precision))
        ));
        s
    }
}

/// Print a line on stdout, ignoring a closed pipe (`o3n run ... | head` must not fail the run).
pub fn say(line: impl std::fmt::Display) {
    use std::io::Write as _;
    let _ = writeln!(std::io::stdout(), "{line}");
}

/// A progress bar for `n` items on stderr (hidden when stderr is not a terminal, and for a
/// single item).
pub fn progress(n: usize) -> ProgressBar {
    if n < 2 {
        return ProgressBar::hidden();
    }
    let pb = ProgressBar::new(n as u64);
    if let Ok(style) = ProgressStyle::with_template("{bar:40} {pos}/{len} {elapsed} {msg}") {
        pb.set_style(style);
    }
    pb
}

/// Run `o3n run`.
///
/// # Errors
/// Bad blobs, an unreadable or refused image, an output folder that cannot be written or
/// replaced: each one line naming the file. Nothing is left at `--out` then.
pub fn run(a: Args) -> Result<()> {
    let blobs = Blobs::read(&a.model, &a.vocab, a.calib.as_deref())?;
    let mut engine = blobs.engine()?;
    let batch = a.image.is_dir();
    let images = if batch { images_in(&a.image)? } else { vec![a.image.clone()] };
    check_replaceable(&a.out)?;
    let stage = StagedDir::new(&a.out)?;
    let mut report = Report::new(&engine);
    say(format_args!(
        "o3n run: {} ({} pass), vocabulary {}",
        a.model.display(),
        precision_name(engine.precision()),
        engine.names().join(", ")
    ));
    let pb = progress(images.len());
    for path in &images {
        let name = path.file_name().map_or_else(String::new, |n| n.to_string_lossy().into_owned());
        pb.set_message(name.clone());
        let pano = load_panorama(path, &engine.params)?;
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

#[cfg(test)]
mod tests {
    use super::*;

    fn solid(w: u32, h: u32) -> DynamicImage {
        let mut img = image::RgbImage::new(w, h);
        for (x, y, p) in img.enumerate_pixels_mut() {
            // Rows carry their index so crops can be told apart.
            p.0 = [(y % 256) as u8, (x % 256) as u8, 7];
        }
        DynamicImage::ImageRgb8(img)
    }

    #[test]
    fn exact_size_passes_through_and_4_to_1_is_resized() {
        let d = CalibParams::default();
        let p = panorama(solid(384, 96), "x", &d).unwrap();
        assert_eq!(p.rgb, solid(384, 96).into_rgb8().into_raw());
        assert!(p.how.ends_with("used as is"), "{}", p.how);
        let p = panorama(solid(1536, 384), "x", &d).unwrap();
        assert_eq!(p.rgb.len(), TINY.image_bytes());
        assert!(p.how.contains("resized to 384 x 96"));
    }

    #[test]
    fn a_2_to_1_panorama_is_cropped_to_the_band() {
        let d = CalibParams::default();
        // 384 x 192: rows 192 * 60 / 180 = 64 .. 192 * 150 / 180 = 160, exactly 96 rows.
        let p = panorama(solid(384, 192), "x", &d).unwrap();
        assert!(p.how.contains("rows 64..160"), "{}", p.how);
        assert_eq!(&p.rgb[..3], &[64, 0, 7]);
        assert_eq!(p.rgb[TINY.image_bytes() - 3], 159);
    }

    #[test]
    fn other_aspects_are_refused_in_one_line() {
        let e = panorama(solid(10, 10), "pano.png", &CalibParams::default()).unwrap_err();
        let e = format!("{e:#}");
        assert!(e.starts_with("pano.png: image is 10 x 10 (aspect 1.00:1)"), "{e}");
        assert!(!e.contains('\n'));
    }

    #[test]
    fn confidence_is_the_softmax_of_the_first_maximum() {
        // Two voxels, three classes: [0, 0, ln 2] and a tie [1, 1, 0].
        let l = [0.0, 1.0, 0.0, 1.0, 2f32.ln(), 0.0];
        let s = head_confidence(&l, 3);
        assert!((s[0] - 0.5).abs() < 1e-6 && (s[1] - 1.0 / (2.0 + (-1f32).exp())).abs() < 1e-6);
    }

    #[test]
    fn thousands_groups_digits() {
        assert_eq!(
            (thousands(0), thousands(999), thousands(1000)),
            ("0".into(), "999".into(), "1,000".into())
        );
        assert_eq!(thousands(1234567), "1,234,567");
    }
}
