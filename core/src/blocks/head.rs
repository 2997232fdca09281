//! Block 9: the occupancy head, and the argmax the merge reads.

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
