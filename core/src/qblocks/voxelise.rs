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
