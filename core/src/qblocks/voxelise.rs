//! Block 7 in int8: the voxelise 1x1 at the polar cells the polar-to-cube table reads.

use super::{QContext, QTensor};
use crate::blocks::voxelise::Voxelise;
use crate::calib::P2c;
use crate::observer::Observer;
use crate::weights::QConv;

/// `out[c, i] = requant(b[o] + sum_k W[o, k] (x[k, cell_i] - z_x))` with
/// `o = c * z_l + slot_i`, or the output's zero point where the cell is -1; written as
/// `out_id`.
///
/// # Shapes
/// As [`crate::blocks::voxelise::voxelise`].
pub fn voxelise<O: Observer>(
    cx: &mut QContext<'_, '_, O>,
    w: &QConv<'_>,
    shape: Voxelise,
    x: QTensor<'_>,
    table: P2c<'_>,
    (out, out_id): (&mut [i8], u16),
) {
    let Voxelise { cin, f_l, z_l } = shape;
    let P2c { cell, slot } = table;
    let l = x.data.len().checked_div(cin).unwrap_or(0);
    let n = cell.len();
    if l == 0 || n == 0 {
        return;
    }
    let zx = cx.zero(x.id);
    let rq = cx.requant(w, out_id, false);
    for (i, (&ce, &sl)) in cell.iter().zip(slot).enumerate() {
        for (c, out_c) in out.chunks_exact_mut(n).take(f_l).enumerate() {
            let Some(y) = out_c.get_mut(i) else { continue };
            *y = if ce < 0 {
                rq.zero as i8
            } else {
                let o = c * z_l + usize::from(sl);
                let pidx = ce as usize;
                let w_o = w.w.chunks_exact(cin).nth(o).unwrap_or_default();
                let mut acc: i32 = 0;
                for (&wk, x_k) in w_o.iter().zip(x.data.chunks_exact(l)) {
                    acc += (i32::from(x_k.get(pidx).copied().unwrap_or(0)) - zx) * i32::from(wk);
                }
                rq.output(o, acc.saturating_add(w.bias.get(o).copied().unwrap_or(0)))
            };
        }
    }
    cx.report(out_id, out);
}

/// The voxelise 1x1 against a naive gather-then-1x1 with the reference output stage, on random
/// polar-to-cube tables with cells outside the cylinder (-1).
#[cfg(test)]
mod tests {
    use super::*;
    use crate::qblocks::tests::{biases, multipliers, pairs, ref_output, Record, Table};
    use crate::qops::testutil::Rng;
    use std::vec;
    use std::vec::Vec;

    #[test]
    #[cfg_attr(miri, ignore = "slow under Miri (tests/miri.sh)")]
    fn voxelise_matches_a_naive_gather_and_1x1() {
        let mut rng = Rng::new(701);
        let mut outside = 0;
        for case in 0..100 {
            let shape =
                Voxelise { cin: rng.range(1, 7), f_l: rng.range(1, 5), z_l: rng.range(1, 5) };
            let Voxelise { cin, f_l, z_l } = shape;
            let (l, n) = (rng.range(1, 20), rng.range(1, 30));
            let cell: Vec<i16> = (0..n)
                .map(|_| if rng.range(0, 4) == 0 { -1 } else { rng.range(0, l) as i16 })
                .collect();
            let slot: Vec<u8> = (0..n).map(|_| rng.range(0, z_l) as u8).collect();
            let cout = f_l * z_l;
            let k = rng.i8s(cout * cin);
            let bias = biases(&mut rng, cout, cin);
            let mult = multipliers(&mut rng, cout, cin);
            let rq = pairs(&mult);
            let x = rng.i8s(cin * l);
            let table = Table::random(&mut rng, 3);
            let (x_id, out_id) = (rng.range(0, 3) as u16, rng.range(0, 3) as u16);
            let mut obs = Record::default();
            let mut cx = QContext::new(table.view(), &mut obs);
            let (zx, py) = (cx.zero(x_id), cx.params(out_id));
            let mut got = vec![0x55; f_l * n];
            let w = QConv { w: &k, bias: &bias, rq: &rq };
            let p2c = P2c { cell: &cell, slot: &slot };
            voxelise(&mut cx, &w, shape, QTensor { data: &x, id: x_id }, p2c, (&mut got, out_id));
            for i in 0..n {
                for c in 0..f_l {
                    let want = if cell[i] < 0 {
                        // Real 0 outside the cylinder, as the f32 pass's 0.
                        outside += 1;
                        py.zero as i8
                    } else {
                        let (o, p) = (c * z_l + usize::from(slot[i]), cell[i] as usize);
                        let sum: i64 = (0..cin)
                            .map(|kk| {
                                (i64::from(x[kk * l + p]) - i64::from(zx))
                                    * i64::from(k[o * cin + kk])
                            })
                            .sum();
                        ref_output(sum, bias[o], mult[o], py.zero, false)
                    };
                    assert_eq!(
                        got[c * n + i],
                        want,
                        "case {case}: {shape:?} voxel {i} channel {c}"
                    );
                }
            }
            assert_eq!(obs.tensors, [(out_id, got.clone(), py)], "case {case}: reported as out_id");
        }
        assert!(outside > 0);
    }
}
