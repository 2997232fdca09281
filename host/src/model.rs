//! The model a run uses: [`Model`] (a validated model blob of either precision), [`Blobs`]
//! (the three validated blobs of a run, the vocabulary checked against the model), and
//! [`Engine`] (one pass at a time over them, with per-block timing and the occupancy head's
//! confidence, as a [`Frame`]).

use std::ops::ControlFlow;
use std::path::Path;
use std::time::{Duration, Instant};

use anyhow::{anyhow, bail, ensure, Context, Result};
use o3n_core::blob::Precision;
use o3n_core::merge::merge_by;
use o3n_core::qops::QParams;
use o3n_core::qweights::QWeights;
use o3n_core::{Calibration, Observer, Summary, Vocab, Weights, TINY};

use crate::blob::Aligned;
use crate::calib::CalibParams;
use crate::render::Palette;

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
            novel: NovelScore::default(),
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

/// Times each block and keeps the occupancy logits (an int8 pass's dequantised), and with
/// `keep_novel` the cost and OCA's `p` (dequantised likewise).
struct Timer {
    last: Instant,
    blocks: [Duration; 14],
    logits: Vec<f32>,
    keep_novel: bool,
    cost: Vec<f32>,
    p: Vec<f32>,
}

impl Timer {
    /// Charge the time since the last block output to block `name`'s number; keep the logits.
    fn see(&mut self, name: &str, values: impl FnOnce(&mut Vec<f32>)) {
        let now = Instant::now();
        let k = name.get(..2).and_then(|d| d.parse::<usize>().ok()).unwrap_or(0).min(13);
        self.blocks[k] += now - self.last;
        let keep = match name {
            "09_occupancy_logits" => Some(&mut self.logits),
            "11_cost" if self.keep_novel => Some(&mut self.cost),
            "12_oca" if self.keep_novel => Some(&mut self.p),
            _ => None,
        };
        if let Some(v) = keep {
            v.clear();
            values(v);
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
        // the confidence is of the class the int8 head chose; the cost and p dequantised as
        // the int8 merge does (o3n_core::merge::merge_int8).
        self.see(name, |l| l.extend(data.iter().map(|&v| q.dequantize(v))));
        ControlFlow::Continue(())
    }
}

/// [`NovelScore::Cosine`]: the merge recomputed from what `t` kept (the occupancy argmax,
/// first maximum, as the passes take it; cost + p), checked against the pass's `labels`, then
/// `labels` rewritten with the cosine alone.
fn relabel_by_cosine(v: &Vocab<'_>, t: &Timer, labels: &mut [u8]) -> Result<()> {
    let (n, half) = (TINY.grid_voxels(), TINY.grid_voxels() / 8);
    ensure!(
        t.cost.len() == v.len() * half && t.p.len() == t.cost.len(),
        "internal error: the pass showed no cost or p of {} entries",
        v.len()
    );
    let k = TINY.occ_classes;
    let y: Vec<u8> = (0..n)
        .map(|i| {
            let at = |c: usize| t.logits[c * n + i];
            (1..k).fold(0, |best, c| if at(c) > at(best) { c } else { best }) as u8
        })
        .collect();
    let cell = |m: &[f32], l: usize, j: usize| m.get(l * half + j).copied().unwrap_or_default();
    let mut check = vec![0u8; n];
    merge_by(v, TINY.grid, &y, |l, j| cell(&t.cost, l, j) + cell(&t.p, l, j), &mut check);
    ensure!(
        check == labels,
        "internal error: the merge recomputed from the pass's outputs differs from its labels"
    );
    merge_by(v, TINY.grid, &y, |l, j| cell(&t.cost, l, j), labels);
    Ok(())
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
    /// How the labels name an unknown voxel's novel class (an inference-time ablation; the
    /// pass itself always runs SPEC section 7's merge).
    pub novel: NovelScore,
}

/// The score by which an unknown voxel gets its novel entry.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, clap::ValueEnum)]
pub enum NovelScore {
    /// SPEC section 7: the cosine cost plus OCA's `p` (the pass's labels as they are).
    #[default]
    CosinePlusP,
    /// The cosine cost alone (OCA's `p` left out): what OCA adds, as an ablation. The pass's
    /// merge is recomputed on the host from its occupancy logits, cost and `p` (checked to
    /// give the pass's labels exactly), then again without `p`.
    Cosine,
}

impl NovelScore {
    /// What a command's header says of it: nothing for the SPEC's merge.
    pub fn describe(self) -> &'static str {
        match self {
            NovelScore::CosinePlusP => "",
            NovelScore::Cosine => "; novel entries by the cosine alone (no OCA p)",
        }
    }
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
        let keep_novel = self.novel == NovelScore::Cosine;
        let mut t = Timer {
            last: start,
            blocks: [Duration::ZERO; 14],
            logits: Vec::new(),
            keep_novel,
            cost: Vec::new(),
            p: Vec::new(),
        };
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
        if keep_novel {
            relabel_by_cosine(&self.vocab, &t, &mut labels)?;
        }
        Ok(Frame {
            scores: head_confidence(&t.logits, TINY.occ_classes),
            labels,
            blocks: t.blocks,
            total: end - start,
            arena_bytes: summary.arena_bytes,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn confidence_is_the_softmax_of_the_first_maximum() {
        // Two voxels, three classes: [0, 0, ln 2] and a tie [1, 1, 0].
        let l = [0.0, 1.0, 0.0, 1.0, 2f32.ln(), 0.0];
        let s = head_confidence(&l, 3);
        assert!((s[0] - 0.5).abs() < 1e-6 && (s[1] - 1.0 / (2.0 + (-1f32).exp())).abs() < 1e-6);
    }
}
