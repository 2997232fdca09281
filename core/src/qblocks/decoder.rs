//! Block 2 in int8: the decoder's fused up-and-concat conv, its second conv, and the linear
//! heads.

use super::{QContext, QTensor};
use crate::error::Error;
use crate::observer::Observer;
use crate::ops::conv2d::{Conv2dErp, UpConcatConv2dErp};
use crate::ops::pointwise::Pointwise;
use crate::qops::conv2d::{conv2d_erp_up_concat_q, UpConcatQ};
use crate::qops::elementwise::add_q_inplace;
use crate::qops::pointwise::pointwise_q;
use crate::span::Span;
use crate::weights::QConv;

/// The first conv's buffers. The two maps die with this step: the one requantised into the
/// other's quantisation is requantised in place.
pub struct UpConv<'b> {
    /// `c_deep x h/2 x w/2`: the deeper map, quantised as `.1`.
    pub deep: (&'b mut [i8], u16),
    /// `c x h x w`: the encoder map, quantised as `.1`.
    pub skip: (&'b mut [i8], u16),
    /// Scratch: the upsampled rows ([`UpConcatConv2dErp::scratch_len_q`]).
    pub rows: &'b mut [i8],
}

/// `out = R(conv([up2(deep); skip]))`, written as `out_id`.
///
/// One conv reads both maps, so they need one quantisation: the map of the narrower range is
/// requantised into the other's, in place, and the converter computed the conv's multipliers
/// for the wider one.
///
/// # Errors
/// [`Error::Internal`] for scratch shorter than the plan's.
pub fn up_conv<O: Observer>(
    cx: &QContext<'_, '_, O>,
    k: &QConv<'_>,
    shape: UpConcatConv2dErp,
    b: UpConv<'_>,
    out: &mut [i8],
    out_id: u16,
) -> Result<(), Error> {
    let UpConv { deep: (deep, deep_id), skip: (skip, skip_id), rows } = b;
    let rows = rows.head_mut(shape.scratch_len_q())?;
    let rq = cx.requant(k, out_id, true);
    let (qd, qs) = (cx.params(deep_id), cx.params(skip_id));
    let input = if qd.scale >= qs.scale {
        let r = cx.rescale(skip_id, deep_id);
        add_q_inplace(skip, r.zero, r.ratio, &[], qd.zero, false);
        UpConcatQ { deep, z_deep: qd.zero, skip, z_skip: qd.zero }
    } else {
        let r = cx.rescale(deep_id, skip_id);
        add_q_inplace(deep, r.zero, r.ratio, &[], qs.zero, false);
        UpConcatQ { deep, z_deep: qs.zero, skip, z_skip: qs.zero }
    };
    conv2d_erp_up_concat_q(shape, input, k.w, k.bias, rq, rows, out);
    Ok(())
}

/// The second conv3x3 R of a decoder step (`c x h x w` in and out).
pub fn conv<O: Observer>(
    cx: &QContext<'_, '_, O>,
    k: &QConv<'_>,
    [c, h, w]: [usize; 3],
    x: QTensor<'_>,
    out: &mut [i8],
    out_id: u16,
) {
    let shape = Conv2dErp { cin: c, cout: c, h, w, stride: 1 };
    super::encoder::conv(cx, k, shape, x, out, out_id);
}

/// A linear 1x1 head, `cin x n -> cout x n`.
pub fn head<O: Observer>(
    cx: &QContext<'_, '_, O>,
    k: &QConv<'_>,
    shape: Pointwise,
    x: QTensor<'_>,
    out: &mut [i8],
    out_id: u16,
) {
    let rq = cx.requant(k, out_id, false);
    pointwise_q(shape, x.data, cx.zero(x.id), k.w, k.bias, rq, out);
}

/// The fused up-and-concat conv against the kernel run on the map requantised by hand (both
/// branches: deep or skip the wider), the head against a naive 1x1; and the layer support the
/// block tests of `cost`, `oca`, `psm` and `head` share: a random int8 layer and its naive 1x1
/// with the reference output stage.
#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use crate::qblocks::tests::{biases, multipliers, pairs, ratio, ref_output, Record, Table};
    use crate::qops::testutil::{ref_rdbpot, Rng};
    use crate::qops::{Multiplier, QParams, Requant};
    use std::vec;
    use std::vec::Vec;

    /// A random int8 layer of `cout` outputs and `taps` weights each (the ranges of
    /// [`multipliers`] and [`biases`]), owned.
    pub(crate) struct Layer {
        pub(crate) w: Vec<i8>,
        pub(crate) bias: Vec<i32>,
        pub(crate) mult: Vec<Multiplier>,
        pub(crate) rq: Vec<i32>,
    }

    impl Layer {
        pub(crate) fn random(rng: &mut Rng, cout: usize, taps: usize) -> Self {
            let w = rng.i8s(cout * taps);
            let bias = biases(rng, cout, taps);
            let mult = multipliers(rng, cout, taps);
            let rq = pairs(&mult);
            Self { w, bias, mult, rq }
        }

        /// The view the blocks take.
        pub(crate) fn conv(&self) -> QConv<'_> {
            QConv { w: &self.w, bias: &self.bias, rq: &self.rq }
        }

        /// Output `o` from its tap sum (bias excluded).
        pub(crate) fn out(&self, o: usize, sum: i64, zy: i32, relu: bool) -> i8 {
            ref_output(sum, self.bias[o], self.mult[o], zy, relu)
        }

        /// Naive 1x1 on `x` (`cin x n`, zero point `zx`), `cin` from the weight length:
        /// `out[o, j] = out_o(sum_c (x[c, j] - zx) w[o, c])`.
        pub(crate) fn pw(&self, x: &[i8], zx: i32, n: usize, (zy, relu): (i32, bool)) -> Vec<i8> {
            let cout = self.bias.len();
            let cin = self.w.len() / cout;
            assert_eq!(x.len(), cin * n, "input of the naive 1x1");
            let mut y = vec![0i8; cout * n];
            for (o, row) in y.chunks_exact_mut(n).enumerate() {
                for (j, v) in row.iter_mut().enumerate() {
                    let sum: i64 = (0..cin)
                        .map(|c| {
                            let d = i64::from(x[c * n + j]) - i64::from(zx);
                            d * i64::from(self.w[o * cin + c])
                        })
                        .sum();
                    *v = self.out(o, sum, zy, relu);
                }
            }
            y
        }
    }

    /// `q` (quantised as `from`) in `to`'s quantisation with one rounding:
    /// `clamp(z_to + round((q - z_from) A / 2^16))`, `A` the f64 ratio of the scales.
    fn requantised(q: &[i8], from: QParams, to: QParams) -> Vec<i8> {
        let a = i128::from(ratio(from.scale, to.scale));
        let one = |v: i8| {
            let d = i128::from(i32::from(v) - from.zero);
            (i128::from(to.zero) + ref_rdbpot(d * a, 16)).clamp(-128, 127) as i8
        };
        q.iter().map(|&v| one(v)).collect()
    }

    #[test]
    #[cfg_attr(miri, ignore = "slow under Miri (tests/miri.sh)")]
    fn up_conv_requantises_the_narrower_map_into_the_wider_ones_quantisation() {
        let mut rng = Rng::new(201);
        let mut branches = [0usize; 2];
        for case in 0..80 {
            let (h, w) = (2 * rng.range(1, 4), 2 * rng.range(1, 5));
            let (c_deep, c_skip, cout) = (rng.range(1, 4), rng.range(1, 4), rng.range(1, 4));
            let shape = UpConcatConv2dErp { c_deep, c_skip, cout, h, w };
            // Ids 0 (deep), 1 (skip), 2 (out); every fourth case the scales tie (skip into deep).
            let narrow = rng.uniform(0.005, 0.05);
            let wide = if case % 4 == 3 { narrow } else { narrow * rng.uniform(1.01, 8.0) };
            let deep_wide = case % 2 == 0 || case % 4 == 3;
            let (sd, ss) = if deep_wide { (wide, narrow) } else { (narrow, wide) };
            let table = Table::new(&[(sd, rng.zero()), (ss, rng.zero()), (0.05, rng.zero())]);
            let k = Layer::random(&mut rng, cout, 9 * (c_deep + c_skip));
            let (deep, skip) = (rng.i8s(shape.deep_len()), rng.i8s(shape.skip_len()));
            // Scratch longer than needed: only the head is used.
            let mut rows = vec![0x55; shape.scratch_len_q() + 3];
            let mut got = vec![0x55; cout * h * w];
            let mut obs = Record::default();
            let cx = QContext::new(table.view(), &mut obs);
            let (pd, ps, zy) = (cx.params(0), cx.params(1), cx.zero(2));
            let (mut deep_b, mut skip_b) = (deep.clone(), skip.clone());
            let b = UpConv { deep: (&mut deep_b, 0), skip: (&mut skip_b, 1), rows: &mut rows };
            up_conv(&cx, &k.conv(), shape, b, &mut got, 2).expect("scratch of the plan's size");
            let (d2, s2, z) = if deep_wide {
                (deep.clone(), requantised(&skip, ps, pd), pd.zero)
            } else {
                (requantised(&deep, pd, ps), skip.clone(), ps.zero)
            };
            // The narrower map requantised in place, the wider one untouched.
            assert_eq!((&deep_b, &skip_b), (&d2, &s2), "case {case}: the maps after the step");
            let input = UpConcatQ { deep: &d2, z_deep: z, skip: &s2, z_skip: z };
            let rq = Requant { mult: &k.rq, zero: zy, relu: true };
            let mut want = vec![0; got.len()];
            let mut rows2 = vec![0; shape.scratch_len_q()];
            conv2d_erp_up_concat_q(shape, input, &k.w, &k.bias, rq, &mut rows2, &mut want);
            assert_eq!(got, want, "case {case}: {shape:?}, deep wider {deep_wide}");
            branches[usize::from(deep_wide)] += 1;
            assert!(obs.tensors.is_empty() && obs.blocks.is_empty(), "case {case}: reports");
        }
        assert!(branches.iter().all(|&b| b >= 20), "{branches:?}");
    }

    #[test]
    fn up_conv_rejects_scratch_shorter_than_the_plans() {
        let shape = UpConcatConv2dErp { c_deep: 2, c_skip: 1, cout: 1, h: 2, w: 4 };
        let mut rng = Rng::new(202);
        let k = Layer::random(&mut rng, 1, 27);
        let (deep, skip) = (rng.i8s(shape.deep_len()), rng.i8s(shape.skip_len()));
        let table = Table::new(&[(0.1, 3), (0.02, -5), (0.05, 0)]);
        let mut obs = Record::default();
        let cx = QContext::new(table.view(), &mut obs);
        let mut out = vec![0; 8];
        let mut run = |rows: usize| {
            let mut r = vec![0; rows];
            let (mut d, mut s) = (deep.clone(), skip.clone());
            let b = UpConv { deep: (&mut d, 0), skip: (&mut s, 1), rows: &mut r };
            up_conv(&cx, &k.conv(), shape, b, &mut out, 2)
        };
        assert_eq!(run(shape.scratch_len_q()), Ok(()));
        assert_eq!(run(shape.scratch_len_q() - 1), Err(Error::Internal));
    }

    #[test]
    #[cfg_attr(miri, ignore = "slow under Miri (tests/miri.sh)")]
    fn head_is_a_linear_1x1_on_the_tables_zero_points() {
        let mut rng = Rng::new(203);
        for case in 0..60 {
            let shape =
                Pointwise { cin: rng.range(1, 9), cout: rng.range(1, 6), n: rng.range(1, 30) };
            let Pointwise { cin, cout, n } = shape;
            let table = Table::random(&mut rng, 3);
            let (x_id, out_id) = (rng.range(0, 3) as u16, rng.range(0, 3) as u16);
            let k = Layer::random(&mut rng, cout, cin);
            let x = rng.i8s(cin * n);
            let mut got = vec![0x55; cout * n];
            let mut obs = Record::default();
            let cx = QContext::new(table.view(), &mut obs);
            let (zx, zy) = (cx.zero(x_id), cx.zero(out_id));
            head(&cx, &k.conv(), shape, QTensor { data: &x, id: x_id }, &mut got, out_id);
            assert_eq!(got, k.pw(&x, zx, n, (zy, false)), "case {case}: {shape:?}");
        }
    }
}
