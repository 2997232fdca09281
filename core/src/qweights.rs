//! The validated int8 model: the weight tree and the activation quantisation table.

use crate::blob::Dtype;
use crate::error::Error;
use crate::qtensor as qt;
use crate::weights::{build_int8, QModel};

/// The per-tensor quantisation of every int8 activation ([`crate::qtensor`] ids).
#[derive(Clone, Copy, Debug)]
pub struct QTable<'a> {
    /// Scales, one per id.
    pub scale: &'a [f32],
    /// Zero points.
    pub zero: &'a [i32],
    /// `1 / scale` in f32.
    pub inv: &'a [f32],
}

impl QTable<'_> {
    /// The parameters of tensor `id` (a default for an id past the table, which a parsed
    /// table never has).
    pub fn get(&self, id: u16) -> crate::qops::QParams {
        let i = usize::from(id);
        match (self.scale.get(i), self.zero.get(i), self.inv.get(i)) {
            (Some(&scale), Some(&zero), Some(&inv_scale)) => {
                crate::qops::QParams { scale, zero, inv_scale }
            }
            _ => crate::qops::QParams::new(1.0, 0),
        }
    }
}

/// Validated int8 weights of the `tiny` preset.
#[derive(Clone, Copy, Debug)]
pub struct QWeights<'a> {
    /// The weight tree.
    pub model: QModel<'a>,
    /// The activation quantisation.
    pub q: QTable<'a>,
    /// The blob's checksum field (vocabularies record it).
    pub checksum: u32,
}

impl<'a> QWeights<'a> {
    /// Validate an int8 weights blob of the `tiny` preset (`docs/FORMAT.md`), once.
    ///
    /// # Errors
    /// As [`crate::Weights::parse`], with [`Error::WrongPrecision`] for an f32 blob and
    /// [`Error::BadQuantParam`] for a scale that is not finite and positive, a zero point
    /// outside int8 or a multiplier out of range.
    pub fn parse(bytes: &'a [u8]) -> Result<Self, Error> {
        use crate::blob::{Blob, Kind, Precision};
        use crate::preset::TINY;
        let blob = Blob::parse(bytes, Kind::Weights, TINY.id, TINY.shape_hash())?;
        if blob.precision() != Precision::Int8 {
            return Err(Error::WrongPrecision);
        }
        let mut c = blob.cursor();
        let n = usize::from(qt::COUNT);
        let scale = c.take_named("q.scale", Dtype::F32, &[n])?.f32s()?;
        let zero = c.take_named("q.zero", Dtype::I32, &[n])?.i32s()?;
        let inv = c.take_named("q.inv", Dtype::F32, &[n])?.f32s()?;
        let ok = scale
            .iter()
            .zip(inv)
            .all(|(s, i)| s.is_finite() && *s > 0.0 && i.is_finite() && *i > 0.0);
        if !ok || zero.iter().any(|z| !(-128..=127).contains(z)) {
            return Err(Error::BadQuantParam);
        }
        let model = build_int8(&mut c, &TINY)?;
        if !c.at_end() {
            return Err(Error::BadTensorEntry);
        }
        Ok(QWeights { model, q: QTable { scale, zero, inv }, checksum: blob.header.checksum })
    }
}
