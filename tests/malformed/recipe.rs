//! The recipe interpreter of the malformed-input corpus (`tests/malformed/README.md`): applies a
//! case's ops to a valid base blob in a caller-owned buffer. It uses only `core` (no `std`, no
//! allocation, no o3n code), so the QEMU firmware can include it as it is
//! (`#[path = ".../tests/malformed/recipe.rs"] mod recipe;`) and run the same cases.
//!
//! Positions name bytes of the base blob as it was before any op: `end` is its length, and
//! `entry:NAME` / `data:NAME` the table entry and the data of its first tensor called NAME
//! (read from the header and table with plain little-endian loads, not by the parser under
//! test).

/// A recipe this interpreter cannot apply (a bug in the manifest, not a parser result).
pub type RecipeError = &'static str;

/// Bytes of buffer that [`apply`] needs for `ops` on a base of `base_len` bytes.
///
/// # Errors
/// A malformed op.
pub fn needed(ops: &str, base_len: usize) -> Result<usize, RecipeError> {
    let (mut shift, mut pad) = (0, 0);
    for op in split(ops) {
        if let Some(n) = op.strip_prefix("shift=") {
            shift = int(n)?;
        } else if let Some(rest) = op.strip_prefix("pad=") {
            pad += int(rest.split_once(':').ok_or("pad=N:BYTE")?.0)?;
        }
    }
    Ok(shift + base_len + pad)
}

/// Copy `base` into `buf` and apply `ops`; the case's bytes are `buf[range]`. `buf` should be
/// 16-byte aligned (the range then starts `shift` bytes past that) and hold [`needed`] bytes.
///
/// # Errors
/// A malformed op, an unknown tensor name, a position outside the bytes, a short buffer.
pub fn apply(
    ops: &str,
    base: &[u8],
    buf: &mut [u8],
) -> Result<core::ops::Range<usize>, RecipeError> {
    if buf.len() < needed(ops, base.len())? {
        return Err("buffer smaller than needed()");
    }
    let mut shift = 0;
    for op in split(ops) {
        if let Some(n) = op.strip_prefix("shift=") {
            shift = int(n)?;
        }
    }
    buf[shift..shift + base.len()].copy_from_slice(base);
    let mut len = base.len();
    for op in split(ops) {
        let b = &mut buf[shift..];
        if op == "crc" {
            let total = (le32(b, 24)? as usize).min(len);
            if total < 32 {
                return Err("crc on a blob shorter than its header");
            }
            let crc = crc32(crc32(0, &b[..28]), &b[32..total]);
            b[28..32].copy_from_slice(&crc.to_le_bytes());
            continue;
        }
        if op.starts_with("shift=") {
            continue;
        }
        if let Some(rest) = op.strip_prefix("pad=") {
            let (n, byte) = rest.split_once(':').ok_or("pad=N:BYTE")?;
            let (n, byte) = (int(n)?, hex_byte(byte)?);
            b[len..len + n].fill(byte);
            len += n;
            continue;
        }
        // Every other op acts on the bytes so far.
        let b = &mut b[..len];
        if let Some(p) = op.strip_prefix("cut@") {
            len = len.min(pos(p, base)?);
        } else if let Some(rest) = op.strip_prefix("fill@") {
            let (range, byte) = rest.rsplit_once('=').ok_or("fill@A..B=BYTE")?;
            let (a, z) = range.split_once("..").ok_or("fill@A..B=BYTE")?;
            let (a, z, byte) = (pos(a, base)?, pos(z, base)?, hex_byte(byte)?);
            b.get_mut(a..z.min(len)).ok_or("fill outside the bytes")?.fill(byte);
        } else if let Some(rest) = op.strip_prefix("set@") {
            let (p, value) = rest.split_once('=').ok_or("set@POS=VALUE")?;
            let at = pos(p, base)?;
            if let Some(v) = value.strip_prefix("u32:") {
                let v = u32::try_from(pos(v, base)?).map_err(|_| "u32 value above u32")?;
                b.get_mut(at..at.saturating_add(4))
                    .ok_or("set outside the bytes")?
                    .copy_from_slice(&v.to_le_bytes());
            } else {
                let dst = b
                    .get_mut(at..at.saturating_add(value.len() / 2))
                    .ok_or("set outside the bytes")?;
                hex_into(value, dst, false)?;
            }
        } else if let Some(rest) = op.strip_prefix("xor@") {
            let (p, value) = rest.split_once('=').ok_or("xor@POS=HEX")?;
            let at = pos(p, base)?;
            let dst =
                b.get_mut(at..at.saturating_add(value.len() / 2)).ok_or("xor outside the bytes")?;
            hex_into(value, dst, true)?;
        } else {
            return Err("unknown op");
        }
    }
    Ok(shift..shift + len)
}

fn split(ops: &str) -> impl Iterator<Item = &str> {
    ops.split_ascii_whitespace().filter(|op| *op != "-")
}

fn int(s: &str) -> Result<usize, RecipeError> {
    match s.strip_prefix("0x") {
        Some(h) => usize::from_str_radix(h, 16),
        None => s.parse(),
    }
    .map_err(|_| "bad integer")
}

fn le32(b: &[u8], at: usize) -> Result<u32, RecipeError> {
    let s = b.get(at..at + 4).ok_or("read outside the bytes")?;
    Ok(u32::from_le_bytes([s[0], s[1], s[2], s[3]]))
}

/// `ANCHOR(+N|-N)*`.
fn pos(s: &str, base: &[u8]) -> Result<usize, RecipeError> {
    let cut = s.find(['+', '-']).unwrap_or(s.len());
    let (anchor, mut rest) = s.split_at(cut);
    let mut at = if anchor == "end" {
        base.len()
    } else if let Some(name) = anchor.strip_prefix("entry:") {
        entry(base, name)?
    } else if let Some(name) = anchor.strip_prefix("data:") {
        le32(base, entry(base, name)? + 56)? as usize
    } else {
        int(anchor)?
    };
    while !rest.is_empty() {
        let sign = rest.as_bytes()[0];
        let body = &rest[1..];
        let n = body.find(['+', '-']).unwrap_or(body.len());
        let v = int(&body[..n])?;
        at = if sign == b'+' { at.checked_add(v) } else { at.checked_sub(v) }
            .ok_or("position out of range")?;
        rest = &body[n..];
    }
    Ok(at)
}

/// Offset of the table entry of the first tensor called `name` (docs/FORMAT.md: count at 16,
/// 64-byte entries from 32, each starting with its NUL-padded name).
fn entry(base: &[u8], name: &str) -> Result<usize, RecipeError> {
    let count = le32(base, 16)? as usize;
    for i in 0..count {
        let at = 32 + 64 * i;
        let field = base.get(at..at + 32).ok_or("table outside the bytes")?;
        let n = field.iter().position(|&c| c == 0).unwrap_or(32);
        if &field[..n] == name.as_bytes() {
            return Ok(at);
        }
    }
    Err("no tensor of that name in the base blob")
}

fn hex_byte(s: &str) -> Result<u8, RecipeError> {
    let mut b = [0u8];
    if s.len() != 2 {
        return Err("a byte is two hex digits");
    }
    hex_into(s, &mut b, false)?;
    Ok(b[0])
}

fn hex_into(s: &str, dst: &mut [u8], xor: bool) -> Result<(), RecipeError> {
    if s.len() != 2 * dst.len() {
        return Err("hex bytes: an even number of digits");
    }
    for (i, d) in dst.iter_mut().enumerate() {
        let v = u8::from_str_radix(s.get(2 * i..2 * i + 2).ok_or("hex")?, 16)
            .map_err(|_| "bad hex digit")?;
        *d = if xor { *d ^ v } else { v };
    }
    Ok(())
}

/// CRC-32 (IEEE, reflected, zlib's), bit by bit: a second implementation beside the core's.
fn crc32(crc: u32, data: &[u8]) -> u32 {
    let mut c = !crc;
    for &byte in data {
        c ^= u32::from(byte);
        for _ in 0..8 {
            c = if c & 1 != 0 { 0xEDB8_8320 ^ (c >> 1) } else { c >> 1 };
        }
    }
    !c
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn crc32_matches_zlib() {
        // zlib.crc32(b"123456789") == 0xCBF43926, the standard check value.
        assert_eq!(crc32(0, b"123456789"), 0xCBF4_3926);
        assert_eq!(crc32(crc32(0, b"1234"), b"56789"), 0xCBF4_3926);
    }

    #[test]
    fn positions_and_ops() {
        // A fake blob: count 1, one entry called "t" with data at 96.
        let mut base = [0u8; 112];
        base[16] = 1;
        base[32] = b't';
        base[88] = 96;
        assert_eq!(pos("data:t+4-2", &base), Ok(98));
        assert_eq!(pos("entry:t+0x10", &base), Ok(48));
        assert_eq!(pos("end-1", &base), Ok(111));
        assert!(pos("data:u", &base).is_err());
        let mut buf = [0u8; 112 + 3 + 8];
        let r = apply("shift=3 set@96=0102 xor@97=03 pad=8:ff cut@end", &base, &mut buf);
        assert_eq!(r, Ok(3..115));
        assert_eq!(&buf[99..101], &[1, 1]);
        assert_eq!(apply("set@data:t=u32:end fill@0..4=aa", &base, &mut buf), Ok(0..112));
        assert_eq!(&buf[96..100], &112u32.to_le_bytes());
        assert_eq!(&buf[..4], &[0xaa; 4]);
        assert!(apply("bogus", &base, &mut buf).is_err());
        assert!(apply("set@110=010203", &base, &mut buf).is_err());
    }
}
