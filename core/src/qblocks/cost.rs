//! Blocks 10 and 11 in int8: the distiller's hidden layers, then the folded cosine cost (an
//! f32 island on the dequantised hidden, quantised as [`qt::COST`]).

use super::unet::pw;
use super::{QContext, QTensor};
use crate::blocks::cost::cosine;
use crate::error::Error;
use crate::observer::Observer;
use crate::ops::pointwise::Pointwise;
use crate::qtensor as qt;
use crate::span::Span;
use crate::vocab::Vocab;
use crate::weights::QConv;

/// Block 10: the distiller's three hidden 1x1 R, `f3d -> hid -> hid -> hid` over `n` voxels
/// (tensors `DIST + 0..3`).
///
/// # Errors
/// [`Error::Internal`] for buffers shorter than the shapes.
pub fn distil<O: Observer>(
    cx: &mut QContext<'_, '_, O>,
    w: &[QConv<'_>; 3],
    [f3d, hid]: [usize; 2],
    (n, v3d): (usize, QTensor<'_>),
    [h1, h2, out]: [&mut [i8]; 3],
) -> Result<(), Error> {
    let layer = |cin| (Pointwise { cin, cout: hid, n }, true);
    let [w0, w1, w2] = w;
    pw(cx, w0, layer(f3d), v3d, (&mut *h1, qt::DIST))?;
    cx.report(qt::DIST, h1);
    pw(cx, w1, layer(hid), QTensor { data: h1, id: qt::DIST }, (&mut *h2, qt::DIST + 1))?;
    cx.report(qt::DIST + 1, h2);
    pw(cx, w2, layer(hid), QTensor { data: h2, id: qt::DIST + 1 }, (&mut *out, qt::DIST + 2))?;
    cx.report(qt::DIST + 2, out);
    Ok(())
}

/// Block 11: the cosine cost of the hidden `h` (`hid x n`, tensor `DIST + 2`) into `out`
/// (`Nc x n`).
///
/// # Errors
/// [`Error::Internal`] for a hidden width the plan rules out.
pub fn cost<O: Observer>(
    cx: &mut QContext<'_, '_, O>,
    v: &Vocab<'_>,
    hid: usize,
    h: &[i8],
    out: &mut [i8],
) -> Result<(), Error> {
    let n = h.len().checked_div(hid).ok_or(Error::Internal)?;
    if n == 0 {
        return Err(Error::Internal);
    }
    let (qh, qc) = (cx.params(qt::DIST + 2), cx.params(qt::COST));
    let mut hv = [0.0f32; 64];
    let hv = hv.head_mut(hid)?;
    for i in 0..n {
        for (x, row) in hv.iter_mut().zip(h.chunks_exact(n)) {
            *x = qh.dequantize(row.get(i).copied().unwrap_or(0));
        }
        cosine(v, hv, |l, c| {
            if let Some(o) = out.get_mut(l * n + i) {
                *o = qc.quantize(c);
            }
        });
    }
    cx.report(qt::COST, out);
    Ok(())
}
