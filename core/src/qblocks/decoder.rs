//! Block 2 in int8: the decoder's fused up-and-concat conv, its second conv, and the linear
//! heads.

use super::{QContext, QTensor};
use crate::error::Error;
use crate::observer::Observer;
use crate::ops::conv2d::{Conv2dErp, UpConcatConv2dErp};
use crate::ops::pointwise::Pointwise;
use crate::qops::conv2d::{conv2d_erp_up_concat_q, UpConcatQ};
use crate::qops::elementwise::add_q;
use crate::qops::pointwise::pointwise_q;
use crate::span::Span;
use crate::weights::QConv;

/// The first conv's buffers.
pub struct UpConv<'b> {
    /// `c_deep x h/2 x w/2`: the deeper map.
    pub deep: QTensor<'b>,
    /// `c x h x w`: the encoder map.
    pub skip: QTensor<'b>,
    /// Scratch: the upsampled rows ([`UpConcatConv2dErp::scratch_len_q`]).
    pub rows: &'b mut [i8],
    /// Scratch: the map requantised to the other's scale (as long as the longer map).
    pub cat: &'b mut [i8],
}

/// `out = R(conv([up2(deep); skip]))`, written as `out_id`.
///
/// One conv reads both maps, so they need one quantisation: the map of the narrower range is
/// requantised into the other's (in `cat`), and the converter computed the conv's multipliers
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
    let UpConv { deep, skip, rows, cat } = b;
    let rows = rows.head_mut(shape.scratch_len_q())?;
    let rq = cx.requant(k, out_id, true);
    let (qd, qs) = (cx.params(deep.id), cx.params(skip.id));
    let input = if qd.scale >= qs.scale {
        let cat = cat.head_mut(skip.data.len())?;
        add_q(&[cx.summand(skip, deep.id)], qd.zero, false, cat);
        UpConcatQ { deep: deep.data, z_deep: qd.zero, skip: cat, z_skip: qd.zero }
    } else {
        let cat = cat.head_mut(deep.data.len())?;
        add_q(&[cx.summand(deep, skip.id)], qs.zero, false, cat);
        UpConcatQ { deep: cat, z_deep: qs.zero, skip: skip.data, z_skip: qs.zero }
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
