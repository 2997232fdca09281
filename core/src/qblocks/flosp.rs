//! Blocks 3 and 4 in int8: FLoSP's lift of the three feature maps to the cube and the
//! cylinder, the cylinder's Z collapse fused into it. The sum over the scales is one integer
//! sum of the three maps, each rescaled to the output's quantisation, with one rounding.

use super::{QContext, Rescale};
use crate::blocks::flosp::Feats;
use crate::calib::Calibration;
use crate::error::Error;
use crate::observer::Observer;
use crate::qops::pointwise::linear_requant_q;
use crate::qops::rdbpot_i64;
use crate::qtensor as qt;
use crate::span::Span;
use crate::weights::QConv;

/// The three int8 feature maps (1/2, 1/4, 1/8, quantised as the heads' tensors).
pub type QFeats<'a> = Feats<'a, i8>;

impl Feats<'_, i8> {
    /// Channel `c` at full-resolution pixel `(u, v)`: the scales' sum in `out`'s quantisation.
    fn at(&self, out: &Lift, [c, u, v]: [usize; 3]) -> i8 {
        let mut sum: i64 = 0;
        for (k, ((map, mhw), term)) in self.maps.iter().zip(&self.hw).zip(&out.terms).enumerate() {
            let s = 2usize << k;
            let (vs, us) = (v / s, u / s);
            let qv = map.get((c * mhw[0] + vs) * mhw[1] + us).copied().unwrap_or(0);
            sum += i64::from(i32::from(qv) - term.zero) * i64::from(term.ratio);
        }
        (i64::from(out.zero) + rdbpot_i64(sum, 16)).clamp(-128, 127) as i8
    }
}

/// The sum of the three maps (the heads' tensors) quantised as one tensor: each map's term
/// and the sum's zero point.
struct Lift {
    terms: [Rescale; 3],
    zero: i32,
}

impl Lift {
    fn to<O: Observer>(cx: &QContext<'_, '_, O>, out: u16) -> Self {
        let terms = [0, 1, 2].map(|k| cx.rescale(qt::HEAD + k, out));
        Self { terms, zero: cx.zero(out) }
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
        let (u, v) = (usize::from(u), usize::from(v));
        for (c, vc) in out.chunks_exact_mut(n.max(1)).take(f.f).enumerate() {
            if let Some(x) = vc.get_mut(i) {
                *x = if mask == 1 { f.at(&lift, [c, u, v]) } else { zc };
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
    let mut g = [0i8; 256];
    let mut o = [0i8; 64];
    let (g, o) = (g.head_mut(f.f * z)?, o.head_mut(cout)?);
    let zg = cx.zero(qt::CYL_GATHER) as i8;
    let rq = cx.requant(collapse, qt::CYL, false);
    let lift = Lift::to(cx, qt::CYL_GATHER);
    for (cell, cm) in cal.cyl_mask.chunks_exact(z).enumerate() {
        let (cu, cv) = (cal.cyl_u.span(cell * z, z)?, cal.cyl_v.span(cell * z, z)?);
        for (iz, ((&u, &v), &mask)) in cu.iter().zip(cv).zip(cm).enumerate() {
            let (u, v) = (usize::from(u), usize::from(v));
            for (c, gc) in g.chunks_exact_mut(z).enumerate() {
                if let Some(x) = gc.get_mut(iz) {
                    *x = if mask == 1 { f.at(&lift, [c, u, v]) } else { zg };
                }
            }
        }
        cx.report(qt::CYL_GATHER, g);
        linear_requant_q(g, zg.into(), collapse.w, collapse.bias, rq, o);
        for (&val, xc) in o.iter().zip(out.chunks_exact_mut(cells)) {
            if let Some(x) = xc.get_mut(cell) {
                *x = val;
            }
        }
    }
    cx.report(qt::CYL, out);
    Ok(())
}
