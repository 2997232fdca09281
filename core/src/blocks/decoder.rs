//! Block 2: the 2D decoder (up x2 of the deeper map fused into the conv that reads
//! `[up; skip]`, a second conv, and the linear 1x1 heads to F = 16).

use crate::ops::conv2d::{
    conv2d_erp, conv2d_erp_up_concat, Conv2dErp, UpConcat, UpConcatConv2dErp,
};
use crate::ops::pointwise::{pointwise, Pointwise};
use crate::ops::Act;
use crate::weights::Conv;

/// `out = R(conv([up2(deep); skip]))`.
///
/// # Shapes
/// `deep`: `c_deep x h/2 x w/2`; `skip`: `c x h x w`; `rows`: at least `3 w`; `out`:
/// `c x h x w`.
pub fn up_conv(
    k: &Conv<'_>,
    shape: UpConcatConv2dErp,
    input: UpConcat<'_, f32>,
    rows: &mut [f32],
    out: &mut [f32],
) {
    let rows = &mut rows[..shape.scratch_len()];
    conv2d_erp_up_concat(shape, input, k.w, Some(k.b), Act::Relu, rows, out);
}

/// The second conv3x3 R of a decoder step.
///
/// # Shapes
/// `x`, `out`: `c x h x w`.
pub fn conv(k: &Conv<'_>, c: usize, hw: [usize; 2], x: &[f32], out: &mut [f32]) {
    conv2d_erp(
        Conv2dErp { cin: c, cout: c, h: hw[0], w: hw[1], stride: 1 },
        x,
        k.w,
        Some(k.b),
        Act::Relu,
        out,
    );
}

/// A linear 1x1 head.
///
/// # Shapes
/// `x`: `cin x n`; `out`: `cout x n`.
pub fn head(k: &Conv<'_>, cin: usize, cout: usize, x: &[f32], out: &mut [f32]) {
    let n = x.len() / cin;
    pointwise(Pointwise { cin, cout, n }, x, k.w, Some(k.b), Act::Identity, out);
}
