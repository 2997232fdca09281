//! Block 0 (input normalisation) and block 1 (the 2D encoder).

use crate::ops::conv2d::{conv2d_erp, Conv2dErp};
use crate::ops::Act;
use crate::weights::Conv;

/// Per-channel mean and std of the input (SPEC section 3, row 0).
pub const MEAN: [f32; 3] = [123.971, 123.564, 164.785];
/// See [`MEAN`].
pub const STD: [f32; 3] = [84.271, 88.170, 72.966];

/// `x[c, y, x] = (rgb[y, x, c] - mean[c]) / std[c]`.
///
/// # Shapes
/// `rgb`: `h x w x 3` (u8, row-major); `out`: `3 x h x w`.
pub fn normalise(rgb: &[u8], out: &mut [f32]) {
    let n = out.len() / 3;
    for (i, px) in rgb.chunks_exact(3).take(n).enumerate() {
        for c in 0..3 {
            out[c * n + i] = (f32::from(px[c]) - MEAN[c]) / STD[c];
        }
    }
}

/// One conv3x3 R of the encoder.
///
/// # Shapes
/// `x`: `cin x h x w`; `out`: `cout x h/stride x w/stride`.
pub fn conv(
    c: &Conv<'_>,
    cin: usize,
    cout: usize,
    hw: [usize; 2],
    stride: usize,
    x: &[f32],
    out: &mut [f32],
) {
    let shape = Conv2dErp { cin, cout, h: hw[0], w: hw[1], stride };
    conv2d_erp(shape, x, c.w, Some(c.b), Act::Relu, out);
}
