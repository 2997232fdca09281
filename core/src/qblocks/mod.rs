//! The int8 blocks of the SPEC section-3 table, one module per block as in [`crate::blocks`]:
//! functions over int8 slices that the int8 schedule ([`crate::qpipeline`]) hands from the
//! arena, with the f32 islands of SPEC section 10 (LayerNorm, the scan, the cosine cost, OCA's
//! attention, the softmax) on dequantised values.
//!
//! Every activation is quantised as one [`crate::qtensor`] id. A block takes its input as a
//! [`QTensor`] (the data and the id it is quantised as), the ids of what it writes, and a
//! [`QContext`]: the activation table, which gives each id's scale and zero point, and the
//! observer, which sees every tensor the block stores ([`QContext::report`]).

pub mod cost;
pub mod decoder;
pub mod encoder;
pub mod flosp;
pub mod head;
pub mod oca;
pub mod psm;
pub mod unet;
pub mod voxelise;

use crate::error::Error;
use crate::observer::{go_on, Observer};
use crate::qops::elementwise::AddInput;
use crate::qops::{add_ratio, QParams, Requant};
use crate::qweights::QTable;
use crate::weights::QConv;

/// An int8 activation with the [`crate::qtensor`] id of its quantisation.
#[derive(Clone, Copy)]
pub struct QTensor<'a> {
    /// The values.
    pub data: &'a [i8],
    /// Its quantisation's id.
    pub id: u16,
}

/// A summand's zero point and its scale ratio to the sum ([`add_ratio`]).
#[derive(Clone, Copy, Debug)]
pub struct Rescale {
    /// The summand's zero point.
    pub zero: i32,
    /// `round(2^16 s_in / s_out)`.
    pub ratio: i32,
}

impl Rescale {
    /// `q` as a summand.
    pub fn of(self, q: &[i8]) -> AddInput<'_> {
        AddInput { q, zero: self.zero, ratio: self.ratio }
    }
}

/// What every int8 block runs with: the model's activation table and the pass's observer.
pub struct QContext<'t, 'o, O> {
    table: QTable<'t>,
    obs: &'o mut O,
}

impl<'t, 'o, O: Observer> QContext<'t, 'o, O> {
    /// A context over `table` reporting to `obs`.
    pub fn new(table: QTable<'t>, obs: &'o mut O) -> Self {
        Self { table, obs }
    }

    /// The quantisation of tensor `id`.
    pub fn params(&self, id: u16) -> QParams {
        self.table.get(id)
    }

    /// The zero point of tensor `id`.
    pub fn zero(&self, id: u16) -> i32 {
        self.table.get(id).zero
    }

    /// The output stage of layer `conv` writing tensor `out` (with the ReLU fused or not).
    pub fn requant<'c>(&self, conv: &QConv<'c>, out: u16, relu: bool) -> Requant<'c> {
        Requant { mult: conv.rq, zero: self.zero(out), relu }
    }

    /// `x` as one summand of a tensor sum written as `out`.
    pub fn summand<'x>(&self, x: QTensor<'x>, out: u16) -> AddInput<'x> {
        self.rescale(x.id, out).of(x.data)
    }

    /// How a tensor quantised as `id` enters a sum quantised as `out` (computed once, outside
    /// a loop that sums per position: the ratio is an f64 division).
    pub fn rescale(&self, id: u16, out: u16) -> Rescale {
        Rescale {
            zero: self.zero(id),
            ratio: add_ratio(self.params(id).scale, self.params(out).scale),
        }
    }

    /// Hands tensor `id`, as stored, to the observer ([`Observer::qtensor`]).
    pub fn report(&mut self, id: u16, data: &[i8]) {
        let q = self.params(id);
        self.obs.qtensor(id, data, q);
    }

    /// Hands a block's output to the observer ([`Observer::qblock`]), which may stop the pass.
    ///
    /// # Errors
    /// [`Error::Stopped`] when the observer asks to stop.
    pub fn see(
        &mut self,
        name: &'static str,
        shape: &[usize],
        x: QTensor<'_>,
    ) -> Result<(), Error> {
        let q = self.params(x.id);
        go_on(self.obs.qblock(name, shape, x.data, q))
    }
}

/// The table of a LUT tensor (`silu`, `gelu`, the input's per channel), checked for length.
pub(crate) fn lut(t: &[i8]) -> Result<&[i8; 256], Error> {
    t.try_into().map_err(|_| Error::Internal)
}
