//! Block 9 in int8: the occupancy head, and the argmax the merge reads.

use super::unet::{aspp, conv3d, pw, up};
use super::{QContext, QTensor};
use crate::error::Error;
use crate::observer::Observer;
use crate::ops::conv3d::Conv3d;
use crate::ops::conv_transpose3d::ConvTranspose3dX2;
use crate::ops::pointwise::Pointwise;
use crate::qtensor as qt;
use crate::schedule::Volume;
use crate::weights::QModel;

/// The head's buffers.
pub struct Buffers<'b> {
    /// `F x cube`: V3D, the input.
    pub v3d: QTensor<'b>,
    /// `F x cube`: the conv3x3x3.
    pub conv: &'b mut [i8],
    /// `F x cube`: the ASPP's output.
    pub aspp: &'b mut [i8],
    /// The ASPP's three temporaries, `F x cube`.
    pub temps: [&'b mut [i8]; 3],
    /// `F/2 x grid`: the up conv.
    pub up: &'b mut [i8],
    /// `classes x grid`: the logits (tensor [`qt::HEAD_LOGITS`]).
    pub logits: &'b mut [i8],
}

/// The occupancy logits of V3D (`level`: F channels over the cube); the grid is the cube
/// doubled on every axis.
///
/// # Errors
/// [`Error::Internal`] for buffers shorter than the plan's.
pub fn occupancy<O: Observer>(
    cx: &mut QContext<'_, '_, O>,
    m: &QModel<'_>,
    level: Volume,
    classes: usize,
    b: Buffers<'_>,
) -> Result<(), Error> {
    let Volume { c, size } = level;
    let Buffers { v3d, conv, aspp: acc, temps, up: hu, logits } = b;
    let dense = (Conv3d::dense(c, c, size, [3, 3, 3]), true);
    conv3d(cx, &m.head_conv, dense, v3d, (&mut *conv, qt::HEAD_CONV))?;
    cx.report(qt::HEAD_CONV, conv);
    let conv = QTensor { data: conv, id: qt::HEAD_CONV };
    aspp(cx, &m.head_aspp, level, conv, &mut *acc, temps, qt::HEAD_ASPP)?;
    let shape = ConvTranspose3dX2 { cin: c, cout: c / 2, size };
    let acc = QTensor { data: acc, id: qt::HEAD_ASPP + qt::aspp::SUM };
    up(cx, &m.head_up, shape, acc, (&mut *hu, qt::HEAD_UP))?;
    let cls = (Pointwise { cin: c / 2, cout: classes, n: 8 * level.voxels() }, false);
    let hu = QTensor { data: hu, id: qt::HEAD_UP };
    pw(cx, &m.head_cls, cls, hu, (&mut *logits, qt::HEAD_LOGITS))?;
    cx.report(qt::HEAD_LOGITS, logits);
    Ok(())
}
