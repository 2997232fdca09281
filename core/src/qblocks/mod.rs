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

/// The context against the table it is built on, and the test support the block tests share:
/// an owned activation table, an observer that records what it is handed, random
/// requantisation parameters and a reference output stage written from the rounding rules of
/// `docs/QUANTIZATION.md` in i128 (the `qops` tests' own is private to `qops`).
#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    pub(crate) use crate::qops::testutil::{pairs, ref_output, Rng};
    use crate::qops::Multiplier;
    use core::ops::ControlFlow;
    use std::vec::Vec;

    /// The arrays a [`QTable`] views.
    pub(crate) struct Table {
        scale: Vec<f32>,
        zero: Vec<i32>,
        inv: Vec<f32>,
    }

    impl Table {
        /// Ids `0..q.len()` with these `(scale, zero)`.
        pub(crate) fn new(q: &[(f32, i32)]) -> Self {
            Self {
                scale: q.iter().map(|p| p.0).collect(),
                zero: q.iter().map(|p| p.1).collect(),
                inv: q.iter().map(|p| 1.0 / p.0).collect(),
            }
        }

        /// `n` ids with random scales and zero points.
        pub(crate) fn random(rng: &mut Rng, n: usize) -> Self {
            let q: Vec<(f32, i32)> =
                (0..n).map(|_| (rng.uniform(0.002, 0.2), rng.zero())).collect();
            Self::new(&q)
        }

        pub(crate) fn view(&self) -> QTable<'_> {
            QTable { scale: &self.scale, zero: &self.zero, inv: &self.inv }
        }
    }

    /// An observer keeping every int8 tensor and block it is handed; it stops the pass at a
    /// block when `stop` is set.
    #[derive(Default)]
    pub(crate) struct Record {
        pub(crate) tensors: Vec<(u16, Vec<i8>, QParams)>,
        pub(crate) blocks: Vec<(&'static str, Vec<usize>, Vec<i8>, QParams)>,
        pub(crate) stop: bool,
    }

    impl Observer for Record {
        fn qtensor(&mut self, id: u16, data: &[i8], q: QParams) {
            self.tensors.push((id, data.to_vec(), q));
        }

        fn qblock(
            &mut self,
            name: &'static str,
            shape: &[usize],
            data: &[i8],
            q: QParams,
        ) -> ControlFlow<()> {
            self.blocks.push((name, shape.to_vec(), data.to_vec(), q));
            if self.stop {
                ControlFlow::Break(())
            } else {
                ControlFlow::Continue(())
            }
        }
    }

    /// Random per-channel multipliers for a layer of `taps` multiply-adds per output, scaled
    /// so that outputs spread over the int8 range and past it (one in eight is zero).
    pub(crate) fn multipliers(rng: &mut Rng, cout: usize, taps: usize) -> Vec<Multiplier> {
        let spread = 7500.0 * libm::sqrt(taps.max(1) as f64);
        (0..cout)
            .map(|_| match rng.range(0, 8) {
                0 => Multiplier::ZERO,
                _ => {
                    let real = 60.0 / spread * libm::exp2(f64::from(rng.uniform(-3.0, 3.0)));
                    Multiplier::from_f64(real).expect("in range")
                }
            })
            .collect()
    }

    /// Random biases, sometimes at the ends of i32 (the accumulator saturates).
    pub(crate) fn biases(rng: &mut Rng, cout: usize, taps: usize) -> Vec<i32> {
        let b = 20_000.0 * libm::sqrtf(taps.max(1) as f32);
        (0..cout)
            .map(|_| match rng.range(0, 10) {
                0 => i32::MIN,
                1 => i32::MAX,
                _ => rng.uniform(-b, b) as i32,
            })
            .collect()
    }

    /// `round(2^16 s_in / s_out)`, ties away from zero, in f64.
    pub(crate) fn ratio(s_in: f32, s_out: f32) -> i64 {
        libm::round(f64::from(s_in) * 65536.0 / f64::from(s_out)) as i64
    }

    #[test]
    fn ref_output_by_hand() {
        // M = 0.5 is m = 2^30, shift 0: only the high product rounds, ties up (2.5 -> 3,
        // -2.5 -> -2); M = 0.25 shifts right once more, ties away (-3 / 2 -> -2).
        let half = Multiplier::from_f64(0.5).unwrap();
        assert_eq!((half.m, half.shift), (1 << 30, 0));
        assert_eq!(ref_output(5, 0, half, 10, false), 13);
        assert_eq!(ref_output(-5, 0, half, 10, false), 8);
        assert_eq!(ref_output(-7, 0, half, 10, true), 10);
        let quarter = Multiplier::from_f64(0.25).unwrap();
        assert_eq!(ref_output(-6, 0, quarter, 0, false), -2);
        // Double rounding: 5 * 0.25 = 1.25, but the high product 2.5 rounds to 3 first.
        assert_eq!(ref_output(5, 0, quarter, 0, false), 2);
        assert_eq!(ref_output(1000, 0, half, 0, false), 127);
        assert_eq!(ref_output(5, i32::MAX, Multiplier::ZERO, -3, false), -3);
        let two = Multiplier::from_f64(2.0).unwrap();
        assert_eq!(ref_output(-70, 1, two, 0, false), -128);
    }

    #[test]
    #[cfg_attr(miri, ignore = "slow under Miri (tests/miri.sh)")]
    fn ref_output_agrees_with_the_kernels_output_stage() {
        // The reference is the tests' oracle: check it once against qops' (itself tested
        // against the i128 reference of qops' tests).
        let mut rng = Rng::new(1400);
        for case in 0..2000 {
            let taps = rng.range(1, 500);
            let m = multipliers(&mut rng, 1, taps);
            let bias = biases(&mut rng, 1, taps)[0];
            let sum = rng.int(-(taps as i64) * 255 * 128, taps as i64 * 255 * 128);
            let (zy, relu) = (rng.zero(), rng.range(0, 2) == 0);
            let rq = crate::qops::Requant { mult: &m[0].to_pair(), zero: zy, relu };
            let acc = (sum as i32).saturating_add(bias);
            assert_eq!(ref_output(sum, bias, m[0], zy, relu), rq.output(0, acc), "case {case}");
        }
    }

    #[test]
    fn context_reads_each_tensors_quantisation_from_the_table() {
        let table = Table::new(&[(0.5, -3), (0.125, 7), (2.0, 127), (0.01, -128)]);
        let mut obs = Record::default();
        let cx = QContext::new(table.view(), &mut obs);
        for (id, (s, z)) in
            [(0.5, -3), (0.125, 7), (2.0, 127), (0.01, -128)].into_iter().enumerate()
        {
            let q = cx.params(id as u16);
            assert_eq!((q.scale, q.zero, q.inv_scale), (s, z, 1.0 / s), "id {id}");
            assert_eq!(cx.zero(id as u16), z, "id {id}");
        }
        // An id past the table (never in a parsed one) gives scale 1, zero 0.
        assert_eq!(cx.params(4), QParams::new(1.0, 0));
        let rq = [1 << 30, -3, 1 << 30, 2];
        let conv = QConv { w: &[], bias: &[], rq: &rq };
        for relu in [false, true] {
            let r = cx.requant(&conv, 1, relu);
            assert_eq!((r.mult, r.zero, r.relu), (&rq[..], 7, relu), "the output's zero point");
        }
    }

    #[test]
    #[cfg_attr(miri, ignore = "slow under Miri (tests/miri.sh)")]
    fn summands_carry_their_zero_point_and_scale_ratio() {
        let mut rng = Rng::new(1401);
        for case in 0..200 {
            let table = Table::random(&mut rng, 3);
            let mut obs = Record::default();
            let cx = QContext::new(table.view(), &mut obs);
            let (x, out) = (rng.range(0, 3) as u16, rng.range(0, 3) as u16);
            let data = rng.i8s(5);
            let a = cx.summand(QTensor { data: &data, id: x }, out);
            let want = ratio(cx.params(x).scale, cx.params(out).scale);
            assert_eq!(i64::from(a.ratio), want, "case {case}: {x} into {out}");
            assert_eq!((a.q, a.zero), (&data[..], cx.zero(x)), "case {case}");
            let r = cx.rescale(x, out);
            assert_eq!((r.zero, r.ratio), (a.zero, a.ratio), "case {case}");
        }
    }

    #[test]
    fn report_and_see_hand_the_tensor_and_its_quantisation_over() {
        let table = Table::new(&[(0.5, -3), (0.25, 9)]);
        let mut obs = Record::default();
        let mut cx = QContext::new(table.view(), &mut obs);
        cx.report(1, &[1, -2, 3]);
        assert_eq!(cx.see("07_block", &[2, 1], QTensor { data: &[4, 5], id: 0 }), Ok(()));
        assert_eq!(obs.tensors, [(1, std::vec![1, -2, 3], QParams::new(0.25, 9))]);
        assert_eq!(
            obs.blocks,
            [("07_block", std::vec![2, 1], std::vec![4, 5], QParams::new(0.5, -3))]
        );
        obs.stop = true;
        let mut cx = QContext::new(table.view(), &mut obs);
        assert_eq!(cx.see("08", &[1], QTensor { data: &[0], id: 1 }), Err(Error::Stopped));
        assert_eq!(obs.blocks.len(), 2);
    }

    #[test]
    fn lut_takes_exactly_256_entries() {
        let t = [3i8; 257];
        assert_eq!(lut(&t[..256]).map(|t| t[255]), Ok(3));
        assert_eq!(lut(&t[..255]), Err(Error::Internal));
        assert_eq!(lut(&t), Err(Error::Internal));
    }
}
