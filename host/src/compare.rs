//! int8 against f32: per block SQNR and cosine similarity, and label agreement
//! (`o3n compare`).

use std::collections::BTreeMap;
use std::ops::ControlFlow;

use anyhow::{anyhow, Result};
use o3n_core::qops::QParams;
use o3n_core::qweights::QWeights;
use o3n_core::{Calibration, Observer, Vocab, Weights, TINY};

use crate::blob::Aligned;
use crate::console::progress;

/// One pass's values of a quantised activation over the images (int8 ones dequantised), and
/// the int8 pass's quantisation of it (`None` in the f32 pass).
pub type Seen = (Vec<f32>, Option<QParams>);

/// Keeps every block output of one pass (int8 outputs dequantised) and, when asked, every
/// quantised activation (by [`o3n_core::qtensor`] id).
#[derive(Default)]
pub struct Blocks(pub BTreeMap<&'static str, Vec<f32>>, pub Option<BTreeMap<u16, Seen>>);

impl Observer for Blocks {
    fn tensor(&mut self, id: u16, data: &[f32]) {
        if let Some(t) = &mut self.1 {
            t.entry(id).or_default().0.extend_from_slice(data);
        }
    }
    fn qtensor(&mut self, id: u16, data: &[i8], q: QParams) {
        if let Some(t) = &mut self.1 {
            let e = t.entry(id).or_default();
            e.0.extend(data.iter().map(|&v| q.dequantize(v)));
            e.1 = Some(q);
        }
    }
    fn block(&mut self, name: &'static str, _shape: &[usize], data: &[f32]) -> ControlFlow<()> {
        self.0.insert(name, data.to_vec());
        ControlFlow::Continue(())
    }
    fn qblock(
        &mut self,
        name: &'static str,
        _shape: &[usize],
        data: &[i8],
        q: QParams,
    ) -> ControlFlow<()> {
        self.0.insert(name, data.iter().map(|&v| q.dequantize(v)).collect());
        ControlFlow::Continue(())
    }
}

/// Accumulated statistics of one block over the images.
#[derive(Clone, Copy, Debug, Default)]
pub struct Stat {
    /// Sum of squares of the f32 values.
    pub signal: f64,
    /// Sum of squares of int8 - f32.
    pub noise: f64,
    /// Sum of products.
    pub dot: f64,
    /// Sum of squares of the int8 values.
    pub int8: f64,
}

impl Stat {
    fn add(&mut self, f: &[f32], q: &[f32]) {
        for (&a, &b) in f.iter().zip(q) {
            let (a, b) = (f64::from(a), f64::from(b));
            self.signal += a * a;
            self.noise += (a - b) * (a - b);
            self.dot += a * b;
            self.int8 += b * b;
        }
    }
    /// `10 log10(signal / noise)` (infinite for identical outputs).
    pub fn sqnr_db(&self) -> f64 {
        10.0 * (self.signal / self.noise).log10()
    }
    /// Cosine similarity of the int8 and f32 outputs.
    pub fn cosine(&self) -> f64 {
        self.dot / (self.signal.sqrt() * self.int8.sqrt())
    }
}

/// The comparison over a set of images.
#[derive(Debug, Default)]
pub struct Report {
    /// Per block, in the SPEC table's order.
    pub blocks: BTreeMap<&'static str, Stat>,
    /// Voxels whose labels agree.
    pub agree: usize,
    /// Voxels compared.
    pub voxels: usize,
    /// Per quantised activation reported by both passes (`--tensors`): the int8 pass against
    /// the f32 pass, and the f32 tensor rounded alone with the int8 pass's quantisation (the
    /// error this tensor's own rounding and clipping add, without what comes from upstream).
    pub tensors: BTreeMap<u16, (Stat, Stat)>,
}

/// The blobs of a comparison: both models with their vocabularies, one calibration.
pub struct Pair<'a> {
    /// f32 model blob.
    pub f32_model: &'a Aligned,
    /// Its vocabulary.
    pub f32_vocab: &'a Aligned,
    /// int8 model blob.
    pub int8_model: &'a Aligned,
    /// Its (int8) vocabulary.
    pub int8_vocab: &'a Aligned,
    /// Calibration blob.
    pub calib: &'a Aligned,
}

/// Run both passes on every image and compare, with a progress bar on stderr ([`progress`]).
///
/// # Errors
/// A blob the core refuses, or a failing pass.
pub fn compare(pair: &Pair<'_>, images: &[Vec<u8>], tensors: bool) -> Result<Report> {
    let wf = Weights::parse(pair.f32_model.bytes()).map_err(|e| anyhow!("f32 model: {e}"))?;
    let vf =
        Vocab::parse(pair.f32_vocab.bytes(), &TINY).map_err(|e| anyhow!("f32 vocabulary: {e}"))?;
    let wq = QWeights::parse(pair.int8_model.bytes()).map_err(|e| anyhow!("int8 model: {e}"))?;
    let vq = Vocab::parse(pair.int8_vocab.bytes(), &TINY)
        .map_err(|e| anyhow!("int8 vocabulary: {e}"))?;
    let cal =
        Calibration::parse(pair.calib.bytes(), &TINY).map_err(|e| anyhow!("calibration: {e}"))?;
    let mut arena = vec![0u128; o3n_core::plan::ARENA_BYTES.div_ceil(16)];
    let mut lf = vec![0u8; TINY.grid_voxels()];
    let mut lq = vec![0u8; TINY.grid_voxels()];
    let mut report = Report::default();
    let pb = progress(images.len());
    for img in images {
        let mut bf = Blocks(BTreeMap::new(), tensors.then(BTreeMap::new));
        o3n_core::infer_observed(
            &wf,
            img,
            &cal,
            &vf,
            bytemuck::cast_slice_mut(&mut arena),
            &mut lf,
            &mut bf,
        )
        .map_err(|e| anyhow!("f32 pass: {e}"))?;
        let mut bq = Blocks(BTreeMap::new(), tensors.then(BTreeMap::new));
        o3n_core::qpipeline::infer_int8_observed(
            &wq,
            img,
            &cal,
            &vq,
            bytemuck::cast_slice_mut(&mut arena),
            &mut lq,
            &mut bq,
        )
        .map_err(|e| anyhow!("int8 pass: {e}"))?;
        for (name, f) in &bf.0 {
            if let Some(q) = bq.0.get(name) {
                report.blocks.entry(name).or_default().add(f, q);
            }
        }
        if let (Some(tf), Some(tq)) = (&bf.1, &bq.1) {
            for (id, (f, _)) in tf {
                if let Some((q, Some(qp))) = tq.get(id) {
                    if q.len() == f.len() {
                        let alone: Vec<f32> =
                            f.iter().map(|&v| qp.dequantize(qp.quantize(v))).collect();
                        let e = report.tensors.entry(*id).or_default();
                        e.0.add(f, q);
                        e.1.add(f, &alone);
                    }
                }
            }
        }
        report.agree += lf.iter().zip(&lq).filter(|(a, b)| a == b).count();
        report.voxels += lf.len();
        pb.inc(1);
    }
    pb.finish_and_clear();
    Ok(report)
}

impl Report {
    /// The markdown table `o3n compare` prints.
    pub fn table(&self) -> String {
        let mut s = String::from("| block | SQNR (dB) | cosine |\n|---|---:|---:|\n");
        for (name, st) in &self.blocks {
            s += &format!("| {name} | {:.1} | {:.5} |\n", st.sqnr_db(), st.cosine());
        }
        if !self.tensors.is_empty() {
            s += "\n| quantised tensor id | SQNR (dB) | cosine | rounded alone (dB) |\n";
            s += "|---|---:|---:|---:|\n";
            for (id, (st, alone)) in &self.tensors {
                s += &format!(
                    "| {id} | {:.1} | {:.5} | {:.1} |\n",
                    st.sqnr_db(),
                    st.cosine(),
                    alone.sqnr_db()
                );
            }
        }
        s += &format!(
            "\nlabel agreement: {:.2}% of {} voxels\n",
            100.0 * self.agree as f64 / self.voxels.max(1) as f64,
            self.voxels
        );
        s
    }
}
