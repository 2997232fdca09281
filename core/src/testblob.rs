//! Test-only: a blob written by hand from `docs/FORMAT.md` (header, tensor table, data at
//! 16-aligned offsets, the CRC), for tests that need a parser's input without the host.

use crate::blob::{checksum, ENTRY_BYTES, HEADER_BYTES};
use crate::preset::TINY;
use std::vec;
use std::vec::Vec;

/// One tensor of a blob: name, dtype code, dims, little-endian bytes.
pub(crate) type Tensor<'a> = (&'a str, u8, Vec<u32>, Vec<u8>);

/// The blob of kind `magic` (version 1, the `tiny` preset) holding `t` in order, as 4-aligned
/// words (so its f32 views are zero-copy).
pub(crate) fn words(magic: &[u8; 4], t: &[Tensor<'_>]) -> Vec<u32> {
    let data = (HEADER_BYTES + ENTRY_BYTES * t.len()).div_ceil(16) * 16;
    let total = data + t.iter().map(|x| x.3.len().div_ceil(16) * 16).sum::<usize>();
    let mut b = vec![0u8; total];
    b[..4].copy_from_slice(magic);
    b[4] = 1;
    b[8..12].copy_from_slice(&TINY.id.to_le_bytes());
    b[12..16].copy_from_slice(&TINY.shape_hash().to_le_bytes());
    for (at, v) in [(16, t.len()), (20, data), (24, total)] {
        b[at..at + 4].copy_from_slice(&(v as u32).to_le_bytes());
    }
    let mut off = data;
    for (i, (name, dtype, dims, bytes)) in t.iter().enumerate() {
        let e = HEADER_BYTES + ENTRY_BYTES * i;
        b[e..e + name.len()].copy_from_slice(name.as_bytes());
        b[e + 32] = *dtype;
        b[e + 33] = dims.len() as u8;
        for (k, d) in dims.iter().enumerate() {
            b[e + 36 + 4 * k..e + 40 + 4 * k].copy_from_slice(&d.to_le_bytes());
        }
        b[e + 56..e + 60].copy_from_slice(&(off as u32).to_le_bytes());
        b[e + 60..e + 64].copy_from_slice(&(bytes.len() as u32).to_le_bytes());
        b[off..off + bytes.len()].copy_from_slice(bytes);
        off += bytes.len().div_ceil(16) * 16;
    }
    let crc = checksum(&b);
    b[28..32].copy_from_slice(&crc.to_le_bytes());
    b.chunks_exact(4).map(|w| u32::from_le_bytes([w[0], w[1], w[2], w[3]])).collect()
}
