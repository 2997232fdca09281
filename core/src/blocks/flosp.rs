//! Blocks 3 and 4: FLoSP, the nearest-neighbour lift of the 2D features to 3D centres through
//! the calibration tables (SPEC section 2), and the cylinder's Z collapse fused into it.

use crate::calib::Calibration;
use crate::observer::Observer;
use crate::ops::pointwise::linear;
use crate::ops::Act;
use crate::qtensor::CYL_GATHER;
use crate::weights::Conv;

/// The three feature maps (1/2, 1/4, 1/8) with their sizes (f32, or int8 in the int8 pass:
/// `crate::qblocks::flosp`).
#[derive(Clone, Copy)]
pub struct Feats<'a, T = f32> {
    /// `F x H/k x W/k` for k = 2, 4, 8.
    pub maps: [&'a [T]; 3],
    /// `[h, w]` of each map.
    pub hw: [[usize; 2]; 3],
    /// Channels F.
    pub f: usize,
}

impl Feats<'_, f32> {
    /// Sum over scales of channel `c` at full-resolution pixel `(u, v)` (scales in order 2, 4, 8).
    #[inline]
    fn at(&self, c: usize, u: usize, v: usize) -> f32 {
        let mut s = 0.0;
        for (k, (map, hw)) in [2usize, 4, 8].iter().zip(self.maps.iter().zip(&self.hw)) {
            let (y, x) = (v / k, u / k);
            s += map[(c * hw[0] + y) * hw[1] + x];
        }
        s
    }
}

/// Block 3: `out[c, i] = sum_k F_k[c, v_i div k, u_i div k]` for in-view voxels, 0 otherwise.
///
/// # Shapes
/// `out`: `F x (cube voxels)`, voxels flat `(x * Y + y) * Z + z`.
pub fn cube(f: &Feats<'_>, cal: &Calibration<'_>, out: &mut [f32]) {
    let n = cal.cube_mask.len();
    for i in 0..n {
        let (u, v) = (usize::from(cal.cube_u[i]), usize::from(cal.cube_v[i]));
        let on = cal.cube_mask[i] == 1;
        for c in 0..f.f {
            out[c * n + i] = if on { f.at(c, u, v) } else { 0.0 };
        }
    }
}

/// Block 4: per polar cell, gather the `Z x F` features (channel `c * Z + z`) and collapse them
/// with the linear 1x1 to `cout`, without storing the gathered volume.
///
/// # Shapes
/// `out`: `cout x (R * P)`; `collapse.w`: `[cout, F * Z]`.
pub fn cylinder<O: Observer>(
    f: &Feats<'_>,
    cal: &Calibration<'_>,
    z: usize,
    collapse: &Conv<'_>,
    cout: usize,
    out: &mut [f32],
    obs: &mut O,
) {
    let cells = cal.cyl_mask.len() / z;
    let mut g = [0.0f32; 256];
    let mut o = [0.0f32; 64];
    let g = &mut g[..f.f * z];
    let o = &mut o[..cout];
    for cell in 0..cells {
        for iz in 0..z {
            let t = cell * z + iz;
            let (u, v) = (usize::from(cal.cyl_u[t]), usize::from(cal.cyl_v[t]));
            let on = cal.cyl_mask[t] == 1;
            for c in 0..f.f {
                g[c * z + iz] = if on { f.at(c, u, v) } else { 0.0 };
            }
        }
        obs.tensor(CYL_GATHER, g);
        linear(g, collapse.w, Some(collapse.b), Act::Identity, o);
        for (k, &val) in o.iter().enumerate() {
            out[k * cells + cell] = val;
        }
    }
}
