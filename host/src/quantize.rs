//! int8 conversion (`o3n convert --int8 --calib DIR`): calibrate every activation's range on
//! representative panoramas with the f32 pass, then quantise the checkpoint as
//! `docs/QUANTIZATION.md` says, in the order the core's weight tree takes it.

use std::path::Path;

use anyhow::{anyhow, bail, ensure, Context, Result};
use o3n_core::blob::{Kind, Name, Precision};
use o3n_core::ops::activation::{gelu_tanh, silu};
use o3n_core::qops::elementwise::lut_from_fn;
use o3n_core::qops::{Multiplier, QParams};
use o3n_core::qtensor as qt;
use o3n_core::weights::{Int8, Layer, LutFn, ModelT, QConv, QLin, Source};
use o3n_core::{Calibration, Observer, Vocab, Weights, TINY};

use crate::blob::{Aligned, BlobWriter};
use crate::console::progress;
use crate::convert::{convert_f32, read_checkpoint, Tensors};

/// Fewest calibration panoramas accepted.
pub const MIN_IMAGES: usize = 32;

/// Tensors whose quantisation is shared (their union range): OCA's fuse reads `[x; gs]` as one
/// tensor. (The decoder's concats instead requantise the narrower of their two maps into the
/// other's quantisation at run time, so the skip maps keep their own precision.)
pub const TIES: [(u16, u16); 1] = [(qt::OCA + qt::oca::EMBED, qt::OCA + qt::oca::GS)];

/// Min and max of every quantised activation over the calibration images.
#[derive(Clone, Debug)]
pub struct Ranges {
    /// Lower bounds by id.
    pub lo: Vec<f32>,
    /// Upper bounds by id.
    pub hi: Vec<f32>,
}

impl Default for Ranges {
    fn default() -> Self {
        let n = usize::from(qt::COUNT);
        Ranges { lo: vec![f32::INFINITY; n], hi: vec![f32::NEG_INFINITY; n] }
    }
}

impl Observer for Ranges {
    fn tensor(&mut self, id: u16, data: &[f32]) {
        let i = usize::from(id);
        for &x in data {
            self.lo[i] = self.lo[i].min(x);
            self.hi[i] = self.hi[i].max(x);
        }
    }
}

impl Ranges {
    /// The quantisation of every activation, ties joined.
    pub fn qparams(&self) -> Vec<QParams> {
        let (mut lo, mut hi) = (self.lo.clone(), self.hi.clone());
        for (a, b) in TIES {
            let (a, b) = (usize::from(a), usize::from(b));
            let (l, h) = (lo[a].min(lo[b]), hi[a].max(hi[b]));
            (lo[a], lo[b], hi[a], hi[b]) = (l, l, h, h);
        }
        lo.iter().zip(&hi).map(|(&l, &h)| QParams::from_range(l, h)).collect()
    }
}

/// The panoramas of `dir` (PNG or JPEG, the preset's size), sorted by name.
///
/// # Errors
/// An unreadable folder or image, an image of another size, fewer than [`MIN_IMAGES`].
pub fn read_images(dir: &Path) -> Result<Vec<Vec<u8>>> {
    let mut paths: Vec<_> = std::fs::read_dir(dir)
        .with_context(|| format!("cannot read calibration folder {}", dir.display()))?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| {
            let ext = p.extension().and_then(|e| e.to_str()).unwrap_or("").to_ascii_lowercase();
            ext == "png" || ext == "jpg" || ext == "jpeg"
        })
        .collect();
    paths.sort();
    if paths.len() < MIN_IMAGES {
        bail!(
            "{}: {} panoramas; int8 calibration needs at least {MIN_IMAGES}",
            dir.display(),
            paths.len()
        );
    }
    paths.iter().map(|p| crate::image_io::read_rgb_exact(p, TINY.image)).collect()
}

/// Histogram bins per activation for the range search.
const BINS: usize = 2048;

/// Value histograms of every activation over fixed ranges (the second calibration pass).
struct Histograms {
    lo: Vec<f32>,
    hi: Vec<f32>,
    counts: Vec<u64>,
}

impl Observer for Histograms {
    fn tensor(&mut self, id: u16, data: &[f32]) {
        let i = usize::from(id);
        let (lo, hi) = (self.lo[i], self.hi[i]);
        let width = (hi - lo).max(f32::MIN_POSITIVE);
        let bins = &mut self.counts[i * BINS..(i + 1) * BINS];
        for &x in data {
            let b = (((x - lo) / width) * BINS as f32) as usize;
            bins[b.min(BINS - 1)] += 1;
        }
    }
}

impl Histograms {
    /// The range `alpha [lo, hi]` (alpha in (0, 1]) minimising the expected squared error of
    /// quantising the histogram: clipping error outside the range, `step^2 / 12` inside.
    fn best_range(&self, i: usize) -> (f32, f32) {
        let (lo, hi) = (f64::from(self.lo[i].min(0.0)), f64::from(self.hi[i].max(0.0)));
        let (lo_obs, hi_obs) = (f64::from(self.lo[i]), f64::from(self.hi[i]));
        let width = (hi_obs - lo_obs).max(f64::MIN_POSITIVE);
        let counts = &self.counts[i * BINS..(i + 1) * BINS];
        let mut best = (f64::INFINITY, lo, hi);
        for k in 0..100 {
            let alpha = 1.0 - 0.0095 * f64::from(k);
            let (a, b) = (alpha * lo, alpha * hi);
            let step = (b - a) / 255.0;
            let inside = step * step / 12.0;
            let mut err = 0.0;
            for (j, &n) in counts.iter().enumerate() {
                if n == 0 {
                    continue;
                }
                let x = lo_obs + (j as f64 + 0.5) * width / BINS as f64;
                let e = if x < a {
                    (a - x) * (a - x)
                } else if x > b {
                    (x - b) * (x - b)
                } else {
                    inside
                };
                err += n as f64 * e;
            }
            if err < best.0 {
                best = (err, a, b);
            }
        }
        (best.1 as f32, best.2 as f32)
    }
}

/// The vocabulary the calibration passes score the voxels against. The cost volume and every
/// OCA activation depend on it, so their ranges are only as representative as it is.
#[derive(Clone, Copy, Debug)]
pub enum CalibTexts<'a> {
    /// The six QuadOcc names with the model's own NMA prototypes as their texts (the default:
    /// it needs nothing beside the checkpoint). The cost volume against prototypes spreads
    /// wider than against text embeddings, so OCA's calibrated ranges come out wider than a
    /// text vocabulary's.
    Prototypes,
    /// Text embeddings (`N x 512`) and their names, as `o3n vocab` takes them: the vocabulary
    /// the firmware will carry, or one like it.
    Texts {
        /// One name per row.
        names: &'a [String],
        /// The text embeddings.
        rows: &'a [Vec<f32>],
    },
}

/// [`calibrate_with`] against the model's own prototypes ([`CalibTexts::Prototypes`]).
///
/// # Errors
/// As [`calibrate_with`].
pub fn calibrate(f32_blob: &[u8], images: &[Vec<u8>]) -> Result<Ranges> {
    calibrate_with(f32_blob, images, CalibTexts::Prototypes)
}

/// Calibrate: run the f32 model on every image (default calibration; the vocabulary is
/// `texts`), record each activation's range, then in a second pass its histogram, and keep the
/// clipping range that minimises the squared quantisation error. Both passes show one
/// progress bar on stderr ([`progress`]).
///
/// # Errors
/// A model that does not parse, a vocabulary that does not compile, or a failing pass.
pub fn calibrate_with(
    f32_blob: &[u8],
    images: &[Vec<u8>],
    texts: CalibTexts<'_>,
) -> Result<Ranges> {
    let model = Aligned::from_bytes(f32_blob);
    let weights = Weights::parse(model.bytes()).map_err(|e| anyhow!("f32 model: {e}"))?;
    let compiled = match texts {
        CalibTexts::Prototypes => {
            let rows: Vec<&[f32]> = weights.model.prototypes.chunks(TINY.emb).collect();
            crate::vocab::compile(model.bytes(), &crate::vocab::PROTOTYPE_ROWS, &rows)?
        }
        CalibTexts::Texts { names, rows } => crate::vocab::compile(model.bytes(), names, rows)?,
    };
    let vocab_blob = Aligned::from_bytes(&compiled.bytes);
    let vocab = Vocab::parse(vocab_blob.bytes(), &TINY)
        .map_err(|e| anyhow!("calibration vocabulary: {e}"))?;
    let cal_blob = Aligned::from_bytes(&crate::calib::default_blob()?);
    let cal =
        Calibration::parse(cal_blob.bytes(), &TINY).map_err(|e| anyhow!("calibration: {e}"))?;
    let mut arena = vec![0u128; o3n_core::plan::ARENA_BYTES.div_ceil(16)];
    let mut labels = vec![0u8; TINY.grid_voxels()];
    let mut ranges = Ranges::default();
    let pb = progress(2 * images.len());
    pb.set_message("calibration: ranges");
    for img in images {
        let arena = bytemuck::cast_slice_mut(&mut arena);
        o3n_core::infer_observed(&weights, img, &cal, &vocab, arena, &mut labels, &mut ranges)
            .map_err(|e| anyhow!("calibration pass: {e}"))?;
        pb.inc(1);
    }
    // Second pass: histograms over the observed ranges, then the squared-error-optimal clip.
    let n = usize::from(qt::COUNT);
    let counts = vec![0; n * BINS];
    let mut hist = Histograms { lo: ranges.lo.clone(), hi: ranges.hi.clone(), counts };
    pb.set_message("calibration: histograms");
    for img in images {
        let arena = bytemuck::cast_slice_mut(&mut arena);
        o3n_core::infer_observed(&weights, img, &cal, &vocab, arena, &mut labels, &mut hist)
            .map_err(|e| anyhow!("calibration pass: {e}"))?;
        pb.inc(1);
    }
    pb.finish_and_clear();
    for i in 0..n {
        let (lo, hi) = hist.best_range(i);
        ranges.lo[i] = lo;
        ranges.hi[i] = hi;
    }
    Ok(ranges)
}

/// Writes the int8 blob as the core's weight tree asks for it.
struct Writer {
    t: Tensors,
    q: Vec<QParams>,
    w: BlobWriter,
    failure: Option<anyhow::Error>,
}

fn name_of(name: Name<'_>) -> String {
    let mut s = String::new();
    // Writing to a String cannot fail.
    let _ = name.write_to(&mut s);
    s
}

/// Per-output-channel symmetric int8 weights: `(q_w, s_w)`; `axis` is the output axis (0, or 1
/// for a transposed conv).
pub fn quantise_weights(w: &[f32], shape: &[usize], axis: usize) -> (Vec<i8>, Vec<f32>) {
    let cout = shape[axis];
    let inner: usize = shape[axis + 1..].iter().product();
    let outer: usize = shape[..axis].iter().product();
    let idx = |a: usize, o: usize, i: usize| (a * cout + o) * inner + i;
    let mut scales = vec![0f32; cout];
    for (o, s) in scales.iter_mut().enumerate() {
        let mut m = 0f32;
        for a in 0..outer {
            for i in 0..inner {
                m = m.max(w[idx(a, o, i)].abs());
            }
        }
        *s = if m > 0.0 { m / 127.0 } else { 1.0 };
    }
    let mut q = vec![0i8; w.len()];
    for a in 0..outer {
        for (o, &s) in scales.iter().enumerate() {
            for i in 0..inner {
                let k = idx(a, o, i);
                q[k] = (f64::from(w[k]) / f64::from(s)).round().clamp(-127.0, 127.0) as i8;
            }
        }
    }
    (q, scales)
}

impl Writer {
    fn tensor(&mut self, name: &str, shape: &[usize]) -> Result<Vec<f32>> {
        let (got, data) =
            self.t.remove(name).ok_or_else(|| anyhow!("checkpoint has no tensor {name}"))?;
        if got != shape {
            bail!("tensor {name} has shape {got:?}, the tiny preset needs {shape:?}");
        }
        if data.iter().any(|x| !x.is_finite()) {
            bail!("tensor {name} holds a non-finite value");
        }
        Ok(data)
    }

    /// Write a layer's int8 weight and int32 bias; returns its accumulator scales `s_x s_w[o]`.
    fn layer(&mut self, name: &str, wshape: &[usize], cout: usize, l: Layer) -> Result<Vec<f64>> {
        let w = self.tensor(&format!("{name}.weight"), wshape)?;
        let b =
            if l.bias { self.tensor(&format!("{name}.bias"), &[cout])? } else { vec![0.0; cout] };
        // A transposed conv (Cin x Cout x k) has its output channels on axis 1.
        let axis = usize::from(wshape[0] != cout);
        let (q, sw) = quantise_weights(&w, wshape, axis);
        let mut sx = f64::from(self.q[usize::from(l.input)].scale);
        if l.also != Layer::NONE {
            // Two maps through one conv: the int8 pass carries both at the larger scale.
            sx = sx.max(f64::from(self.q[usize::from(l.also)].scale));
        }
        let acc_scale: Vec<f64> = sw.iter().map(|&s| sx * f64::from(s)).collect();
        // An AvgPool shortcut's multiplier carries 1 / taps, so its bias unit is s_x s_w / taps.
        let taps = f64::from(l.taps);
        let bias: Vec<i32> = b
            .iter()
            .zip(&acc_scale)
            .map(|(&b, &s)| {
                (taps * f64::from(b) / s).round().clamp(f64::from(i32::MIN), f64::from(i32::MAX))
                    as i32
            })
            .collect();
        self.w.add_i8(&format!("{name}.weight"), wshape, &q)?;
        self.w.add_i32(&format!("{name}.bias"), &[cout], &bias)?;
        Ok(acc_scale)
    }

    fn conv_impl(&mut self, name: &str, wshape: &[usize], cout: usize, l: Layer) -> Result<()> {
        let acc_scale = self.layer(name, wshape, cout, l)?;
        let in_proj = name.ends_with("in_proj");
        let mut rq = Vec::with_capacity(2 * cout);
        for (o, s) in acc_scale.iter().enumerate() {
            // in_proj's rows [a; z] write two activations (A, then Z).
            let out = if in_proj && o >= cout / 2 { l.output + 1 } else { l.output };
            let sy = f64::from(self.q[usize::from(out)].scale);
            let real = s / (f64::from(l.taps) * sy);
            let m = match Multiplier::from_f64(real) {
                Some(m) => m,
                // Below 2^-32 the output is z_y whatever the accumulator: store M = 0.
                None if real < 2f64.powi(-32) => Multiplier::ZERO,
                None => bail!("{name}: requantisation multiplier {real:e} is not representable"),
            };
            rq.push(m.m);
            rq.push(m.shift);
        }
        self.w.add_i32(&format!("{name}.rq"), &[cout, 2], &rq)
    }

    fn fail<T: Default>(&mut self, r: Result<()>) -> Result<T, o3n_core::Error> {
        match r {
            Ok(()) => Ok(T::default()),
            Err(e) => {
                self.failure = Some(e);
                Err(o3n_core::Error::MissingTensor)
            }
        }
    }
}

impl Source<'static, Int8> for Writer {
    fn conv(
        &mut self,
        name: Name<'_>,
        wshape: &[usize],
        cout: usize,
        l: Layer,
    ) -> Result<QConv<'static>, o3n_core::Error> {
        let n = name_of(name);
        let r = self.conv_impl(&n, wshape, cout, l);
        self.fail(r)
    }

    fn to_f32(
        &mut self,
        name: Name<'_>,
        wshape: &[usize],
        cout: usize,
        l: Layer,
    ) -> Result<QLin<'static>, o3n_core::Error> {
        let n = name_of(name);
        let r = self.layer(&n, wshape, cout, l).and_then(|s| {
            let deq: Vec<f32> = s.iter().map(|&x| x as f32).collect();
            self.w.add_f32(&format!("{n}.deq"), &[cout], &deq)
        });
        self.fail(r)
    }

    fn lut(
        &mut self,
        name: Name<'_>,
        f: LutFn,
        input: u16,
        output: u16,
    ) -> Result<&'static [i8], o3n_core::Error> {
        let n = name_of(name);
        let (qi, qo) = (self.q[usize::from(input)], self.q[usize::from(output)]);
        let table: Vec<i8> = match f {
            LutFn::Input => (0..3)
                .flat_map(|c| {
                    let mean = o3n_core::blocks::encoder::MEAN[c];
                    let std = o3n_core::blocks::encoder::STD[c];
                    (0..256u16).map(move |v| qo.quantize((f32::from(v) - mean) / std))
                })
                .collect(),
            LutFn::Silu | LutFn::Gelu => {
                let mut t = [0i8; 256];
                let act = if f == LutFn::Silu { silu } else { gelu_tanh };
                lut_from_fn(&qi, &qo, act, &mut t);
                t.to_vec()
            }
        };
        let shape: &[usize] = if f == LutFn::Input { &[3, 256] } else { &[256] };
        let r = self.w.add_i8(&n, shape, &table);
        self.fail(r).map(|()| &[][..])
    }

    fn f32(&mut self, name: Name<'_>, shape: &[usize]) -> Result<&'static [f32], o3n_core::Error> {
        let n = name_of(name);
        let r = self.tensor(&n, shape).and_then(|d| self.w.add_f32(&n, shape, &d));
        self.fail(r).map(|()| &[][..])
    }
}

/// Quantise a checkpoint with calibrated ranges into an int8 model blob.
///
/// # Errors
/// A tensor missing or mis-shaped, or a blob the core refuses.
pub fn quantise(checkpoint: &[u8], ranges: &Ranges) -> Result<Vec<u8>> {
    quantise_with(checkpoint, ranges.qparams())
}

/// Quantise a checkpoint with a given activation table (one [`QParams`] per
/// [`o3n_core::qtensor`] id, as [`Ranges::qparams`] gives and an int8 blob stores): the
/// blob is a function of the checkpoint and the table, so an int8 blob's own table
/// reproduces it from its checkpoint.
///
/// # Errors
/// As [`quantise`]; a table of another length.
pub fn quantise_with(checkpoint: &[u8], q: Vec<QParams>) -> Result<Vec<u8>> {
    ensure!(
        q.len() == usize::from(qt::COUNT),
        "{} activation parameters; the tiny preset has {}",
        q.len(),
        qt::COUNT
    );
    let mut w = BlobWriter::new(Kind::Weights, Precision::Int8, TINY);
    let n = usize::from(qt::COUNT);
    w.add_f32("q.scale", &[n], &q.iter().map(|p| p.scale).collect::<Vec<_>>())?;
    w.add_i32("q.zero", &[n], &q.iter().map(|p| p.zero).collect::<Vec<_>>())?;
    w.add_f32("q.inv", &[n], &q.iter().map(|p| p.inv_scale).collect::<Vec<_>>())?;
    let mut writer = Writer { t: read_checkpoint(checkpoint)?, q, w, failure: None };
    ModelT::<Int8>::build(&mut writer, &TINY)
        .map_err(|e| writer.failure.take().unwrap_or_else(|| anyhow!("{e}")))?;
    if !writer.t.is_empty() {
        let mut extra: Vec<_> = writer.t.keys().cloned().collect();
        extra.sort();
        bail!("checkpoint has tensors the tiny preset does not use: {}", extra.join(", "));
    }
    let blob = writer.w.finish()?;
    let aligned = Aligned::from_bytes(&blob);
    o3n_core::qweights::QWeights::parse(aligned.bytes())
        .map_err(|e| anyhow!("internal error: int8 blob does not parse: {e}"))?;
    Ok(blob)
}

/// `o3n convert --int8`: calibrate on the panoramas of `calib_dir` against the model's own
/// prototypes, then quantise.
///
/// # Errors
/// As [`convert_int8_with`].
pub fn convert_int8(checkpoint: &[u8], calib_dir: &Path) -> Result<Vec<u8>> {
    convert_int8_with(checkpoint, calib_dir, CalibTexts::Prototypes)
}

/// `o3n convert --int8 [--calib-texts T]`: calibrate on the panoramas of `calib_dir` against
/// `texts`, then quantise.
///
/// # Errors
/// As [`read_images`], [`calibrate_with`] and [`quantise`].
pub fn convert_int8_with(
    checkpoint: &[u8],
    calib_dir: &Path,
    texts: CalibTexts<'_>,
) -> Result<Vec<u8>> {
    let images = read_images(calib_dir)?;
    let ranges = calibrate_with(&convert_f32(checkpoint)?, &images, texts)?;
    quantise(checkpoint, &ranges)
}
