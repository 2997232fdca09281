//! Block 0 (the input tables) and block 1 (the 2D encoder) in int8.

use super::{QContext, QTensor};
use crate::error::Error;
use crate::observer::Observer;
use crate::ops::conv2d::Conv2dErp;
use crate::qops::conv2d::conv2d_erp_q;
use crate::span::Span;
use crate::weights::QConv;

/// `x[c, y, x] = table_c[rgb[y, x, c]]`: the normalisation and its quantisation in one table
/// per channel (`tables`: `3 x 256`).
///
/// # Shapes
/// `rgb`: `h x w x 3` (u8, row-major); `out`: `3 x h x w`.
///
/// # Errors
/// [`Error::Internal`] for tables of the wrong length (the blob's parse rules it out).
pub fn normalise(tables: &[i8], rgb: &[u8], out: &mut [i8]) -> Result<(), Error> {
    let n = out.len() / 3;
    for (c, plane) in out.chunks_exact_mut(n.max(1)).take(3).enumerate() {
        let table = super::lut(tables.span(c * 256, 256)?)?;
        for (o, px) in plane.iter_mut().zip(rgb.chunks_exact(3)) {
            *o = px.get(c).map_or(0, |&b| table[usize::from(b)]);
        }
    }
    Ok(())
}

/// One conv3x3 R of the encoder, writing tensor `out_id`.
///
/// # Shapes
/// `x`: `cin x h x w`; `out`: `cout x h/stride x w/stride`.
pub fn conv<O: Observer>(
    cx: &QContext<'_, '_, O>,
    k: &QConv<'_>,
    shape: Conv2dErp,
    x: QTensor<'_>,
    out: &mut [i8],
    out_id: u16,
) {
    conv2d_erp_q(shape, x.data, cx.zero(x.id), k.w, k.bias, cx.requant(k, out_id, true), out);
}
