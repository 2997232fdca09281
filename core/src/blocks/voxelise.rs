//! Block 7: the voxelise 1x1 (channel `c * Z_l + z`), evaluated only at the polar cells the
//! polar-to-cube table reads, straight into the level's cube (SPEC section 5).

use crate::calib::P2c;
use crate::weights::Conv;

/// Geometry of a voxelise 1x1.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Voxelise {
    /// Channels of the polar stage.
    pub cin: usize,
    /// Channels of the level's cube.
    pub f_l: usize,
    /// Z slots per polar cell (the 1x1 has `f_l * z_l` outputs).
    pub z_l: usize,
}

/// `out[c, i] = b[o] + sum_k W[o, k] x[k, cell_i]` with `o = c * z_l + slot_i`, or 0 where the
/// cell is -1 (r >= 12.8 m).
///
/// # Shapes
/// `x`: `cin x L` (the polar stage); `table`: the level's voxels; `out`:
/// `f_l x (level voxels)`; `w.w`: `[f_l * z_l, cin]`.
pub fn voxelise(w: &Conv<'_>, shape: Voxelise, x: &[f32], table: P2c<'_>, out: &mut [f32]) {
    let Voxelise { cin, f_l, z_l } = shape;
    let P2c { cell, slot } = table;
    let l = x.len() / cin;
    let n = cell.len();
    for (i, (&ce, &sl)) in cell.iter().zip(slot).enumerate() {
        for c in 0..f_l {
            out[c * n + i] = if ce < 0 {
                0.0
            } else {
                let o = c * z_l + usize::from(sl);
                let p = ce as usize;
                let mut acc = w.b[o];
                for k in 0..cin {
                    acc += w.w[o * cin + k] * x[k * l + p];
                }
                acc
            };
        }
    }
}
