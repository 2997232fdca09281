//! The little frame protocol between the camera and the MCU (SPI, the MCU is the controller).
//!
//! One frame is two kinds of SPI transaction, each with chip select held for its whole length:
//!
//! 1. `CAPTURE`: the MCU writes [`CMD_CAPTURE`] and reads the [`HEADER_BYTES`]-byte header.
//! 2. `ROW r`, for `r = 0 .. height` in order: the MCU writes [`CMD_ROW`] and `r` (u16 LE), then
//!    reads the row's `width x 3` bytes (RGB888, left to right, R G B per pixel).
//!
//! The header, little-endian:
//!
//! | bytes | field | value |
//! |---|---|---|
//! | 0..4 | magic | `O3NF` |
//! | 4..6 | version | 1 |
//! | 6..8 | pixel format | 1 = RGB888 |
//! | 8..10 | width | pixels (384 for the `tiny` preset) |
//! | 10..12 | height | rows (96) |
//! | 12..16 | payload length | `width x height x 3` |
//! | 16..20 | payload checksum | CRC-32 of the rows, in order |
//! | 20..24 | header checksum | CRC-32 of bytes 0..20 |
//!
//! CRC-32 is the IEEE 802.3 one (reflected polynomial `0xEDB88320`, initial value and final
//! XOR `0xFFFF_FFFF`; `crc32(b"123456789") == 0xCBF4_3926`). The receiver checks the header
//! checksum first (a corrupt header is reported as such, whatever its fields), then magic,
//! version, format and size, and the payload checksum once the last row is in.

use core::fmt;

/// The command byte that latches a frame and returns its header.
pub const CMD_CAPTURE: u8 = 0x01;
/// The command byte that returns one row; the row index follows as u16 LE.
pub const CMD_ROW: u8 = 0x02;
/// Bytes in a header.
pub const HEADER_BYTES: usize = 24;
/// The header's first four bytes.
pub const MAGIC: [u8; 4] = *b"O3NF";
/// The protocol version this crate speaks.
pub const VERSION: u16 = 1;
/// Pixel format 1: 8-bit R, G, B per pixel.
pub const FORMAT_RGB888: u16 = 1;
/// Bytes per pixel of [`FORMAT_RGB888`].
pub const BYTES_PER_PIXEL: usize = 3;

/// What is wrong with a header.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
#[non_exhaustive]
#[cfg_attr(target_os = "none", derive(defmt::Format))]
pub enum HeaderError {
    /// The header checksum does not match bytes 0..20.
    HeaderChecksum,
    /// The first four bytes are not `O3NF`.
    BadMagic,
    /// A protocol version other than [`VERSION`].
    UnsupportedVersion,
    /// A pixel format other than [`FORMAT_RGB888`].
    UnsupportedFormat,
    /// The payload length is not `width x height x 3`.
    InconsistentLength,
}

impl HeaderError {
    /// One line saying what is wrong.
    pub const fn message(self) -> &'static str {
        match self {
            HeaderError::HeaderChecksum => "frame header checksum mismatch",
            HeaderError::BadMagic => "not a frame header (bad magic)",
            HeaderError::UnsupportedVersion => "frame protocol version not supported",
            HeaderError::UnsupportedFormat => "pixel format not supported (RGB888 only)",
            HeaderError::InconsistentLength => "frame payload length is not width x height x 3",
        }
    }
}

impl fmt::Display for HeaderError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.message())
    }
}

impl core::error::Error for HeaderError {}

/// A frame header, decoded and checked.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
#[cfg_attr(target_os = "none", derive(defmt::Format))]
pub struct Header {
    /// Pixels per row.
    pub width: u16,
    /// Rows.
    pub height: u16,
    /// CRC-32 of the rows.
    pub payload_crc: u32,
}

impl Header {
    /// Bytes in one row.
    pub const fn row_bytes(&self) -> usize {
        self.width as usize * BYTES_PER_PIXEL
    }

    /// Bytes in all rows.
    pub const fn payload_bytes(&self) -> usize {
        self.row_bytes() * self.height as usize
    }

    /// The header of a frame of `width x height` RGB888 pixels (`rows` row-major).
    ///
    /// # Errors
    /// [`HeaderError::InconsistentLength`] if `rows` is not `width x height x 3` bytes.
    pub fn for_rows(width: u16, height: u16, rows: &[u8]) -> Result<Header, HeaderError> {
        let h = Header { width, height, payload_crc: crc32(rows) };
        if rows.len() != h.payload_bytes() {
            return Err(HeaderError::InconsistentLength);
        }
        Ok(h)
    }

    /// The header's wire form.
    pub fn encode(&self) -> [u8; HEADER_BYTES] {
        let mut b = [0u8; HEADER_BYTES];
        b[0..4].copy_from_slice(&MAGIC);
        b[4..6].copy_from_slice(&VERSION.to_le_bytes());
        b[6..8].copy_from_slice(&FORMAT_RGB888.to_le_bytes());
        b[8..10].copy_from_slice(&self.width.to_le_bytes());
        b[10..12].copy_from_slice(&self.height.to_le_bytes());
        // A payload length that overflows u32 cannot come from u16 dimensions.
        b[12..16].copy_from_slice(&(self.payload_bytes() as u32).to_le_bytes());
        b[16..20].copy_from_slice(&self.payload_crc.to_le_bytes());
        let hc = crc32(&b[0..20]);
        b[20..24].copy_from_slice(&hc.to_le_bytes());
        b
    }

    /// Decode and check a header's wire form.
    ///
    /// # Errors
    /// Every [`HeaderError`] but none other; checks in the order the module doc gives.
    pub fn decode(b: &[u8; HEADER_BYTES]) -> Result<Header, HeaderError> {
        let u16_at = |i: usize| u16::from_le_bytes([b[i], b[i + 1]]);
        let u32_at = |i: usize| u32::from_le_bytes([b[i], b[i + 1], b[i + 2], b[i + 3]]);
        if crc32(&b[0..20]) != u32_at(20) {
            return Err(HeaderError::HeaderChecksum);
        }
        if b[0..4] != MAGIC {
            return Err(HeaderError::BadMagic);
        }
        if u16_at(4) != VERSION {
            return Err(HeaderError::UnsupportedVersion);
        }
        if u16_at(6) != FORMAT_RGB888 {
            return Err(HeaderError::UnsupportedFormat);
        }
        let h = Header { width: u16_at(8), height: u16_at(10), payload_crc: u32_at(16) };
        if u32_at(12) as usize != h.payload_bytes() {
            return Err(HeaderError::InconsistentLength);
        }
        Ok(h)
    }
}

/// CRC-32 as zlib's (the `crc` crate's `CRC_32_ISO_HDLC`), its table built at compile time:
/// 1 KiB of flash.
pub(crate) const CRC32: crc::Crc<u32> = crc::Crc::<u32>::new(&crc::CRC_32_ISO_HDLC);

/// CRC-32 (IEEE 802.3) of `data`.
pub fn crc32(data: &[u8]) -> u32 {
    CRC32.checksum(data)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn crc32_check_value() {
        assert_eq!(crc32(b"123456789"), 0xCBF4_3926);
        assert_eq!(crc32(b""), 0);
        let mut c = CRC32.digest();
        c.update(b"1234");
        c.update(b"56789");
        assert_eq!(c.finalize(), 0xCBF4_3926);
    }

    #[test]
    fn header_round_trip() {
        let rows = [7u8; 4 * 2 * 3];
        let h = Header::for_rows(4, 2, &rows).unwrap();
        assert_eq!(h.payload_bytes(), 24);
        assert_eq!(Header::decode(&h.encode()), Ok(h));
        assert_eq!(Header::for_rows(4, 3, &rows), Err(HeaderError::InconsistentLength));
    }

    /// Re-seal a mutated header with a correct header checksum.
    fn reseal(mut b: [u8; HEADER_BYTES]) -> [u8; HEADER_BYTES] {
        let hc = crc32(&b[0..20]);
        b[20..24].copy_from_slice(&hc.to_le_bytes());
        b
    }

    #[test]
    fn every_bad_header_field_is_named() {
        let good = Header::for_rows(4, 2, &[0u8; 24]).unwrap().encode();
        let mut flipped = good;
        flipped[9] ^= 1;
        assert_eq!(Header::decode(&flipped), Err(HeaderError::HeaderChecksum));
        let mut b = good;
        b[0] = b'X';
        assert_eq!(Header::decode(&reseal(b)), Err(HeaderError::BadMagic));
        let mut b = good;
        b[4] = 2;
        assert_eq!(Header::decode(&reseal(b)), Err(HeaderError::UnsupportedVersion));
        let mut b = good;
        b[6] = 9;
        assert_eq!(Header::decode(&reseal(b)), Err(HeaderError::UnsupportedFormat));
        let mut b = good;
        b[12] = 25;
        assert_eq!(Header::decode(&reseal(b)), Err(HeaderError::InconsistentLength));
    }
}
