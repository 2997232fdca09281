//! Blocks 3 and 4 in int8: FLoSP's lift of the three feature maps to the cube and the
//! cylinder, the cylinder's Z collapse fused into it. The sum over the scales is one integer
//! sum of the three maps, each rescaled to the output's quantisation, with one rounding.

use super::{QContext, Rescale};
use crate::blocks::flosp::Feats;
use crate::calib::Calibration;
use crate::error::Error;
use crate::observer::Observer;
use crate::qops::pointwise::{linear_batch_q, Pointwise};
use crate::qops::{rdbpot, rdbpot_i64};
use crate::qtensor as qt;
use crate::span::Span;
use crate::weights::QConv;

/// The three int8 feature maps (1/2, 1/4, 1/8, quantised as the heads' tensors).
pub type QFeats<'a> = Feats<'a, i8>;

impl Feats<'_, i8> {
    /// Full-resolution pixel `(u, v)`'s offset in one channel of each map.
    fn pixel(&self, u: usize, v: usize) -> [usize; 3] {
        let mut at = [0usize; 3];
        for (k, (a, mhw)) in at.iter_mut().zip(&self.hw).enumerate() {
            let s = 2usize << k;
            *a = (v / s) * mhw[1] + u / s;
        }
        at
    }

    /// Channel `c` at the pixel whose offsets [`Self::pixel`] gave: the scales' sum in `out`'s
    /// quantisation. (Inlined into the channel loops, which compute the pixel once.)
    #[inline(always)]
    fn at(&self, out: &Lift, px: [usize; 3], c: usize) -> i8 {
        let maps = self.maps.iter().zip(&self.hw).zip(&out.terms).zip(px);
        let values = maps.map(|(((map, mhw), term), off)| {
            let qv = map.get(c * (mhw[0] * mhw[1]) + off).copied().unwrap_or(0);
            (i32::from(qv), term)
        });
        if let Some(zsum) = out.narrow {
            // The same integer sum as below, in i32 (Lift::narrow), the zero points' part
            // taken out, and the same rounding.
            let sum = values.fold(0i32, |s, (q, t)| s + q * t.ratio) - zsum;
            (out.zero + rdbpot(sum, 16)).clamp(-128, 127) as i8
        } else {
            let values = values.map(|(q, t)| (q - t.zero, t.ratio));
            let sum = values.fold(0i64, |s, (d, r)| s + i64::from(d) * i64::from(r));
            (i64::from(out.zero) + rdbpot_i64(sum, 16)).clamp(-128, 127) as i8
        }
    }
}

/// The sum of the three maps (the heads' tensors) quantised as one tensor: each map's term
/// and the sum's zero point.
struct Lift {
    terms: [Rescale; 3],
    zero: i32,
    /// `Some(sum of zero ratio)` when the sum fits an i32: each term `(q - zero) ratio` is at
    /// most `255 |ratio|` (int8 values and zero points), so three of them, and the parts
    /// `q ratio` and `zero ratio` (each at most `128 |ratio|`), stay within
    /// `765 max |ratio| <= i32::MAX`.
    narrow: Option<i32>,
}

impl Lift {
    fn to<O: Observer>(cx: &QContext<'_, '_, O>, out: u16) -> Self {
        let terms = [0, 1, 2].map(|k| cx.rescale(qt::HEAD + k, out));
        let zero = cx.zero(out);
        let fits = terms.iter().all(|t| {
            (-128..=127).contains(&t.zero) && t.ratio.unsigned_abs() <= i32::MAX as u32 / 765
        }) && (-128..=127).contains(&zero);
        let narrow = fits.then(|| terms.iter().map(|t| t.zero * t.ratio).sum());
        Self { terms, zero, narrow }
    }
}

/// Block 3: `out[c, i]` = the scales' sum at voxel `i`'s pixel for in-view voxels, the zero
/// point otherwise (tensor [`qt::VC1`]).
///
/// # Shapes
/// `out`: `F x (cube voxels)`.
pub fn cube<O: Observer>(
    cx: &mut QContext<'_, '_, O>,
    f: &QFeats<'_>,
    cal: &Calibration<'_>,
    out: &mut [i8],
) {
    let n = cal.cube_mask.len();
    let zc = cx.zero(qt::VC1) as i8;
    let lift = Lift::to(cx, qt::VC1);
    let voxels = cal.cube_u.iter().zip(cal.cube_v).zip(cal.cube_mask);
    for (i, ((&u, &v), &mask)) in voxels.enumerate() {
        let channels = out.chunks_exact_mut(n.max(1)).take(f.f);
        if mask == 1 {
            let px = f.pixel(usize::from(u), usize::from(v));
            for (c, vc) in channels.enumerate() {
                if let Some(x) = vc.get_mut(i) {
                    *x = f.at(&lift, px, c);
                }
            }
        } else {
            for vc in channels {
                if let Some(x) = vc.get_mut(i) {
                    *x = zc;
                }
            }
        }
    }
    cx.report(qt::VC1, out);
}

/// Block 4: per polar cell, gather the `Z x F` features (channel `c * Z + z`, tensor
/// [`qt::CYL_GATHER`]) and collapse them with the 1x1 to `cout` (tensor [`qt::CYL`]).
///
/// # Shapes
/// `out`: `cout x (R * P)`.
///
/// # Errors
/// [`Error::Internal`] for tables or widths the plan rules out.
pub fn cylinder<O: Observer>(
    cx: &mut QContext<'_, '_, O>,
    f: &QFeats<'_>,
    cal: &Calibration<'_>,
    (z, collapse): (usize, &QConv<'_>),
    cout: usize,
    out: &mut [i8],
) -> Result<(), Error> {
    let cells = cal.cyl_mask.len().checked_div(z).unwrap_or(0);
    if z == 0 || cells == 0 {
        return Err(Error::Internal);
    }
    // The cells go through the collapse in batches, position-major.
    const B: usize = 32;
    let (k, mut g, mut o) = (f.f * z, [0i8; B * 256], [0i8; B * 64]);
    if k == 0 || k > 256 || cout == 0 || cout > 64 {
        return Err(Error::Internal);
    }
    let zg = cx.zero(qt::CYL_GATHER) as i8;
    let rq = cx.requant(collapse, qt::CYL, false);
    let lift = Lift::to(cx, qt::CYL_GATHER);
    for c0 in (0..cells).step_by(B) {
        let nb = B.min(cells - c0);
        let (g, o) = (g.head_mut(nb * k)?, o.head_mut(nb * cout)?);
        for (j, g) in g.chunks_exact_mut(k).enumerate() {
            let cell = c0 + j;
            let cm = cal.cyl_mask.span(cell * z, z)?;
            let (cu, cv) = (cal.cyl_u.span(cell * z, z)?, cal.cyl_v.span(cell * z, z)?);
            for (iz, ((&u, &v), &mask)) in cu.iter().zip(cv).zip(cm).enumerate() {
                let px = f.pixel(usize::from(u), usize::from(v));
                for (c, gc) in g.chunks_exact_mut(z).enumerate() {
                    if let Some(x) = gc.get_mut(iz) {
                        *x = if mask == 1 { f.at(&lift, px, c) } else { zg };
                    }
                }
            }
            cx.report(qt::CYL_GATHER, g);
        }
        let shape = Pointwise { cin: k, cout, n: nb };
        linear_batch_q(shape, g, zg.into(), collapse.w, collapse.bias, rq, o);
        for (j, o) in o.chunks_exact(cout).enumerate() {
            for (&val, xc) in o.iter().zip(out.chunks_exact_mut(cells)) {
                if let Some(x) = xc.get_mut(c0 + j) {
                    *x = val;
                }
            }
        }
    }
    cx.report(qt::CYL, out);
    Ok(())
}

/// The lift against a naive per-voxel sum of the three maps in the output's quantisation (one
/// rounding of `sum_k (q_k - z_k) A_k / 2^16`) and, within one step, against the f32 block on
/// the dequantised maps; the cylinder against a naive gather and 1x1, on hand-made
/// calibration tables.
#[cfg(test)]
mod tests {
    use super::*;
    use crate::blocks::flosp as f32_flosp;
    use crate::qblocks::decoder::tests::Layer;
    use crate::qblocks::tests::{ratio, Record, Table};
    use crate::qops::testutil::{assert_lsb, ref_rdbpot, Rng};
    use crate::qops::QParams;
    use std::format;
    use std::vec;
    use std::vec::Vec;

    /// Three random maps of an `h x w` image (multiples of 8) and `f` channels.
    struct Maps {
        maps: [Vec<i8>; 3],
        hw: [[usize; 2]; 3],
        f: usize,
    }

    impl Maps {
        fn random(rng: &mut Rng, [h, w]: [usize; 2], f: usize) -> Self {
            let hw = [1, 2, 3].map(|k| [h >> k, w >> k]);
            let maps = hw.map(|[mh, mw]| rng.i8s(f * mh * mw));
            Self { maps, hw, f }
        }

        fn feats(&self) -> QFeats<'_> {
            Feats { maps: [&self.maps[0], &self.maps[1], &self.maps[2]], hw: self.hw, f: self.f }
        }

        /// Channel `c` at pixel `(u, v)`: the three maps (nearest, `k`-th at `2^(k+1)`) in
        /// `to`'s quantisation, one rounding.
        fn lift(&self, heads: &[QParams; 3], to: QParams, at: [usize; 3]) -> i8 {
            let terms = heads.map(|h| (h.zero, ratio(h.scale, to.scale)));
            self.lift_with(terms, to.zero, at)
        }

        /// [`Maps::lift`] with each map's `(zero, ratio)` and the output's zero point given.
        fn lift_with(&self, terms: [(i32, i64); 3], zero: i32, [c, u, v]: [usize; 3]) -> i8 {
            let mut sum = 0i128;
            for (k, (map, [mh, mw])) in self.maps.iter().zip(self.hw).enumerate() {
                let s = 2 << k;
                let q = map[(c * mh + v / s) * mw + u / s];
                let (z, r) = terms[k];
                sum += i128::from(i32::from(q) - z) * i128::from(r);
            }
            (i128::from(zero) + ref_rdbpot(sum, 16)).clamp(-128, 127) as i8
        }

        fn dequantised(&self, heads: &[QParams; 3]) -> [Vec<f32>; 3] {
            [0, 1, 2].map(|k| self.maps[k].iter().map(|&q| heads[k].dequantize(q)).collect())
        }
    }

    /// `Feats::at` in both of its sums (i32 where `Lift::narrow` allows it, i64 otherwise)
    /// against the naive sum in i128 of the same terms, with ratios up to the i32 sum's limit
    /// and past it, and zero points at the extremes.
    #[test]
    fn at_sums_in_i32_and_i64_as_the_naive_sum() {
        let mut rng = Rng::new(31);
        let (h, w, f) = (16, 32, 3);
        let limit = i32::MAX / 765;
        // Under Miri 12 cases (each of the four ratio kinds three times) instead of 200.
        let cases = if cfg!(miri) { 12 } else { 200 };
        for case in 0..cases {
            let maps = Maps::random(&mut rng, [h, w], f);
            let feats = maps.feats();
            let ratio = |rng: &mut Rng| match case % 4 {
                0 => rng.int(-i64::from(limit), i64::from(limit)) as i32,
                1 => rng.pick(&[limit, -limit]),
                2 => rng.int(i64::from(limit) + 1, i64::from(i32::MAX)) as i32,
                _ => rng.int(-65_536 * 4, 65_536 * 4) as i32,
            };
            let zero = |rng: &mut Rng| {
                let any = rng.int(-128, 127) as i32;
                rng.pick(&[-128, 127, any])
            };
            let terms = [0; 3].map(|_| Rescale { zero: zero(&mut rng), ratio: ratio(&mut rng) });
            let out_zero = zero(&mut rng);
            let fits = terms.iter().all(|t| t.ratio.unsigned_abs() <= limit as u32);
            let zsum =
                terms.iter().map(|t| t.zero.wrapping_mul(t.ratio)).fold(0, i32::wrapping_add);
            let wide = Lift { terms, zero: out_zero, narrow: None };
            let narrow = Lift { terms, zero: out_zero, narrow: Some(zsum) };
            let naive = terms.map(|t| (t.zero, i64::from(t.ratio)));
            for _ in 0..20 {
                let (c, u, v) = (rng.range(0, f), rng.range(0, w), rng.range(0, h));
                let want = maps.lift_with(naive, out_zero, [c, u, v]);
                let px = feats.pixel(u, v);
                assert_eq!(feats.at(&wide, px, c), want, "i64 sum, case {case}");
                if fits {
                    assert_eq!(feats.at(&narrow, px, c), want, "i32 sum, case {case}");
                }
            }
        }
    }

    /// Pixel tables of `n` entries inside an `h x w` image, three in four in view.
    fn pixels(rng: &mut Rng, n: usize, [h, w]: [usize; 2]) -> (Vec<u16>, Vec<u16>, Vec<u8>) {
        let u = (0..n).map(|_| rng.range(0, w) as u16).collect();
        let v = (0..n).map(|_| rng.range(0, h) as u16).collect();
        let m = (0..n).map(|_| u8::from(rng.range(0, 4) > 0)).collect();
        (u, v, m)
    }

    fn calibration<'a>(
        cube: &'a (Vec<u16>, Vec<u16>, Vec<u8>),
        cyl: &'a (Vec<u16>, Vec<u16>, Vec<u8>),
    ) -> Calibration<'a> {
        Calibration {
            params: &[],
            cube_u: &cube.0,
            cube_v: &cube.1,
            cube_mask: &cube.2,
            cyl_u: &cyl.0,
            cyl_v: &cyl.1,
            cyl_mask: &cyl.2,
            p2c_l2_cell: &[],
            p2c_l2_slot: &[],
            p2c_l3_cell: &[],
            p2c_l3_slot: &[],
        }
    }

    /// A table for ids `0..=CYL`: the heads' scales random, the sums' about the heads' sum
    /// (so that the lift spreads over the int8 range), every zero point random.
    fn table(rng: &mut Rng) -> Table {
        let mut q = vec![(1.0, 0); usize::from(qt::CYL) + 1];
        let mut total = 0.0;
        for k in 0..3 {
            let s = rng.uniform(0.01, 0.05);
            total += s;
            q[usize::from(qt::HEAD) + k] = (s, rng.zero());
        }
        for id in [qt::VC1, qt::CYL_GATHER, qt::CYL] {
            q[usize::from(id)] = (total * rng.uniform(0.4, 1.2), rng.zero());
        }
        Table::new(&q)
    }

    #[test]
    #[cfg_attr(miri, ignore = "slow under Miri (tests/miri.sh)")]
    fn cube_is_one_rounding_of_the_three_maps_and_within_a_step_of_f32() {
        let mut rng = Rng::new(301);
        let mut informative = 0;
        for case in 0..60 {
            let hw = [8 * rng.range(1, 3), 8 * rng.range(1, 4)];
            let ch = rng.range(1, 5);
            let maps = Maps::random(&mut rng, hw, ch);
            let n = rng.range(1, 40);
            let (tables, cyl) = (pixels(&mut rng, n, hw), pixels(&mut rng, 0, hw));
            let cal = calibration(&tables, &cyl);
            let table = table(&mut rng);
            let mut obs = Record::default();
            let mut cx = QContext::new(table.view(), &mut obs);
            let heads = [0, 1, 2].map(|k| cx.params(qt::HEAD + k));
            let q = cx.params(qt::VC1);
            let mut got = vec![0x55; maps.f * n];
            cube(&mut cx, &maps.feats(), &cal, &mut got);
            let deq = maps.dequantised(&heads);
            let f = Feats { maps: [&deq[0], &deq[1], &deq[2]], hw: maps.hw, f: maps.f };
            let mut real = vec![f32::NAN; got.len()];
            f32_flosp::cube(&f, &cal, &mut real);
            for c in 0..maps.f {
                for i in 0..n {
                    let (u, v) = (usize::from(tables.0[i]), usize::from(tables.1[i]));
                    let want = if tables.2[i] == 1 {
                        maps.lift(&heads, q, [c, u, v])
                    } else {
                        q.zero as i8
                    };
                    assert_eq!(got[c * n + i], want, "case {case}: channel {c} voxel {i}");
                }
            }
            let what = format!("case {case}: against f32");
            informative += usize::from(assert_lsb(&got, &real, &q, 1, &what));
            assert_eq!(obs.tensors, [(qt::VC1, got, q)], "case {case}: reported as VC1");
        }
        assert!(informative >= 20, "{informative}");
    }

    #[test]
    #[cfg_attr(miri, ignore = "slow under Miri (tests/miri.sh)")]
    fn cylinder_is_a_naive_gather_then_the_collapse_1x1() {
        let mut rng = Rng::new(302);
        for case in 0..60 {
            let hw = [8 * rng.range(1, 3), 8 * rng.range(1, 4)];
            let ch = rng.range(1, 5);
            let maps = Maps::random(&mut rng, hw, ch);
            let (z, cells, cout) = (rng.range(1, 5), rng.range(1, 10), rng.range(1, 6));
            let (cube, cyl) = (pixels(&mut rng, 0, hw), pixels(&mut rng, cells * z, hw));
            let cal = calibration(&cube, &cyl);
            let table = table(&mut rng);
            let collapse = Layer::random(&mut rng, cout, maps.f * z);
            let mut obs = Record::default();
            let mut cx = QContext::new(table.view(), &mut obs);
            let heads = [0, 1, 2].map(|k| cx.params(qt::HEAD + k));
            let (qg, qc) = (cx.params(qt::CYL_GATHER), cx.params(qt::CYL));
            let mut got = vec![0x55; cout * cells];
            let shape = (z, &collapse.conv());
            cylinder(&mut cx, &maps.feats(), &cal, shape, cout, &mut got).expect("in the plan");
            let mut want = vec![0i8; cout * cells];
            let mut gathers = Vec::new();
            for cell in 0..cells {
                // Channel c * Z + iz of the gather.
                let mut g = vec![0i8; maps.f * z];
                for c in 0..maps.f {
                    for iz in 0..z {
                        let t = cell * z + iz;
                        let (u, v) = (usize::from(cyl.0[t]), usize::from(cyl.1[t]));
                        g[c * z + iz] = if cyl.2[t] == 1 {
                            maps.lift(&heads, qg, [c, u, v])
                        } else {
                            qg.zero as i8
                        };
                    }
                }
                for (o, &y) in collapse.pw(&g, qg.zero, 1, (qc.zero, false)).iter().enumerate() {
                    want[o * cells + cell] = y;
                }
                gathers.push((qt::CYL_GATHER, g, qg));
            }
            assert_eq!(got, want, "case {case}: z {z} cells {cells} cout {cout}");
            gathers.push((qt::CYL, want, qc));
            assert_eq!(obs.tensors, gathers, "case {case}: each gather, then the collapse");
        }
    }

    #[test]
    fn cylinder_rejects_widths_the_plan_rules_out() {
        let mut rng = Rng::new(303);
        let hw = [8, 16];
        let maps = Maps::random(&mut rng, hw, 2);
        let (cube, cyl) = (pixels(&mut rng, 0, hw), pixels(&mut rng, 6, hw));
        let cal = calibration(&cube, &cyl);
        let table = table(&mut rng);
        let mut obs = Record::default();
        let mut cx = QContext::new(table.view(), &mut obs);
        let mut out = vec![0x55; 64 * 6];
        let mut run = |z: usize, cout: usize| {
            let collapse = Layer::random(&mut rng, cout, 2 * z.max(1));
            let shape = (z, &collapse.conv());
            cylinder(&mut cx, &maps.feats(), &cal, shape, cout, &mut out[..cout * 6 / z.max(1)])
        };
        assert_eq!(run(3, 2), Ok(()));
        // No height, fewer tables than one cell's, a gather past 256 or a collapse past 64.
        assert_eq!(run(0, 2), Err(Error::Internal));
        assert_eq!(run(7, 2), Err(Error::Internal));
        assert_eq!(run(3, 65), Err(Error::Internal));
        let wide = Maps::random(&mut rng, hw, 129);
        let collapse = Layer::random(&mut rng, 1, 129 * 2);
        let r = cylinder(&mut cx, &wide.feats(), &cal, (2, &collapse.conv()), 1, &mut out[..3]);
        assert_eq!(r, Err(Error::Internal));
    }
}
