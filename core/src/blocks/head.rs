//! Block 9: the occupancy head (conv3x3x3 R, ASPP-dw, the transposed up conv, the 1x1 to the
//! occupancy classes) and the argmax the merge reads.

use super::unet::{aspp, conv333, pw, up};
use crate::observer::Observer;
use crate::ops::Act;
use crate::qtensor as qt;
use crate::schedule::{Volume, HEAD_UP_PLANES};
use crate::weights::Model;

/// The head's buffers.
pub struct Buffers<'b> {
    /// `F x cube`: V3D, the input.
    pub v3d: &'b [f32],
    /// `F x cube`: the conv3x3x3.
    pub conv: &'b mut [f32],
    /// `F x cube`: the ASPP's output.
    pub aspp: &'b mut [f32],
    /// The ASPP's two temporaries, `F x cube`.
    pub temps: [&'b mut [f32]; 2],
    /// `F/2 x grid`: the up conv.
    pub up: &'b mut [f32],
    /// `classes x grid`: the logits.
    pub logits: &'b mut [f32],
}

/// The occupancy logits of V3D (`level`: F channels over the cube); the grid is the cube
/// doubled on every axis.
pub fn occupancy<O: Observer>(
    m: &Model<'_>,
    level: Volume,
    classes: usize,
    b: Buffers<'_>,
    obs: &mut O,
) {
    let Volume { c, size } = level;
    let Buffers { v3d, conv, aspp: acc, temps, up: hu, logits } = b;
    conv333(&m.head_conv, c, c, size, Act::Relu, v3d, conv);
    obs.tensor(qt::HEAD_CONV, conv);
    aspp(&m.head_aspp, level, conv, acc, temps, obs, qt::HEAD_ASPP);
    up(&m.head_up, c, c / 2, size, acc, hu);
    // The int8 pass computes the up conv a slab of planes at a time: report it so.
    let (ox, plane) = (2 * size[0], 4 * size[1] * size[2]);
    for x0 in (0..ox).step_by(HEAD_UP_PLANES) {
        let x1 = (x0 + HEAD_UP_PLANES).min(ox);
        for ch in hu.chunks_exact(ox * plane) {
            obs.tensor(qt::HEAD_UP, &ch[x0 * plane..x1 * plane]);
        }
    }
    pw(&m.head_cls, c / 2, classes, 8 * level.voxels(), Act::Identity, hu, logits);
    obs.tensor(qt::HEAD_LOGITS, logits);
}

/// Per voxel of `logits` (`k x n`), the first index of the largest value.
pub fn argmax(logits: &[f32], k: usize, out: &mut [u8]) {
    let n = out.len();
    for (i, o) in out.iter_mut().enumerate() {
        let mut best = 0;
        let mut bv = logits[i];
        for c in 1..k {
            let v = logits[c * n + i];
            if v > bv {
                bv = v;
                best = c;
            }
        }
        *o = best as u8;
    }
}

/// The argmax against a naive first-maximum loop.
#[cfg(test)]
mod tests {
    use super::*;
    use crate::qops::testutil::Rng;
    use std::vec;
    use std::vec::Vec;

    #[test]
    #[cfg_attr(miri, ignore = "slow under Miri (tests/miri.sh)")]
    fn argmax_takes_the_first_maximum() {
        let mut rng = Rng::new(901);
        for case in 0..300 {
            let (k, n) = (rng.range(1, 7), rng.range(1, 40));
            // Few distinct values: many ties.
            let logits: Vec<f32> = (0..k * n).map(|_| rng.int(-2, 1) as f32 * 0.5).collect();
            let mut got = vec![0xFFu8; n];
            argmax(&logits, k, &mut got);
            for (i, &g) in got.iter().enumerate() {
                let mut first = 0;
                for c in 0..k {
                    if logits[c * n + i] > logits[first * n + i] {
                        first = c;
                    }
                }
                assert_eq!(usize::from(g), first, "case {case} voxel {i}");
            }
        }
    }

    #[test]
    fn argmax_by_hand() {
        // Three classes over two voxels (class-major): voxel 0 ties classes 1 and 2, voxel 1
        // has its maximum in class 0.
        let logits = [0.0, 5.0, 3.0, -1.0, 3.0, 2.0];
        let mut out = [9u8; 2];
        argmax(&logits, 3, &mut out);
        assert_eq!(out, [1, 0]);
        argmax(&[f32::NEG_INFINITY, -1e30], 2, &mut out[..1]);
        assert_eq!(out[0], 1);
    }
}
