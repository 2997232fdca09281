//! The blob container shared by the weights, vocabulary and calibration blobs
//! (`docs/FORMAT.md`): a 32-byte header, a table of 64-byte tensor entries, then the tensor
//! data, each tensor 16-byte aligned. All integers little-endian.
//!
//! [`Blob::parse`] validates the header, the checksum and every table entry once; a [`Cursor`]
//! then walks the table in order, checking each entry's name, dtype and shape against what the
//! model expects, and hands out zero-copy typed slices.

use crate::error::Error;

/// Size of the header in bytes.
pub const HEADER_BYTES: usize = 32;
/// Size of one tensor-table entry in bytes.
pub const ENTRY_BYTES: usize = 64;
/// Bytes of a tensor name field (UTF-8, NUL-padded; at most 31 bytes of text).
pub const NAME_BYTES: usize = 32;
/// Alignment of every tensor's offset.
pub const ALIGN: usize = 16;
/// The format version this core reads and the host writes.
pub const VERSION: u16 = 1;
/// Highest tensor rank.
pub const MAX_RANK: usize = 5;

/// Which blob: each kind has its own magic.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
pub enum Kind {
    /// Model weights, `O3NW`.
    Weights,
    /// A compiled vocabulary, `O3NV`.
    Vocab,
    /// Calibration tables, `O3NC`.
    Calibration,
}

impl Kind {
    /// The four magic bytes.
    pub const fn magic(self) -> [u8; 4] {
        match self {
            Kind::Weights => *b"O3NW",
            Kind::Vocab => *b"O3NV",
            Kind::Calibration => *b"O3NC",
        }
    }
}

/// Numeric precision of a blob (header field `precision`).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
pub enum Precision {
    /// f32 weights and activations.
    F32 = 0,
    /// int8 weights and activations (SPEC section 10).
    Int8 = 1,
}

/// Element type of a tensor.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
pub enum Dtype {
    /// 32-bit float.
    F32 = 0,
    /// Signed byte.
    I8 = 1,
    /// 32-bit signed integer.
    I32 = 2,
    /// Unsigned byte.
    U8 = 3,
    /// 16-bit unsigned integer.
    U16 = 4,
    /// 16-bit signed integer.
    I16 = 5,
}

impl Dtype {
    /// The dtype of a code, if known.
    pub const fn from_code(c: u8) -> Option<Dtype> {
        match c {
            0 => Some(Dtype::F32),
            1 => Some(Dtype::I8),
            2 => Some(Dtype::I32),
            3 => Some(Dtype::U8),
            4 => Some(Dtype::U16),
            5 => Some(Dtype::I16),
            _ => None,
        }
    }
    /// Bytes per element.
    pub const fn size(self) -> usize {
        match self {
            Dtype::F32 | Dtype::I32 => 4,
            Dtype::U16 | Dtype::I16 => 2,
            Dtype::I8 | Dtype::U8 => 1,
        }
    }
}

/// The decoded header.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Header {
    /// Format version.
    pub version: u16,
    /// Precision of the blob.
    pub precision: u16,
    /// Preset id (`crate::preset::Preset::id`).
    pub preset: u32,
    /// Shape hash of the preset.
    pub shape_hash: u32,
    /// Number of tensor-table entries.
    pub count: u32,
    /// Offset of the data section (16-aligned, after the table).
    pub data_offset: u32,
    /// Total length of the blob in bytes.
    pub total_len: u32,
    /// CRC-32 of bytes `0..28` followed by `32..total_len`.
    pub checksum: u32,
}

fn u16_at(b: &[u8], at: usize) -> Result<u16, Error> {
    match b.get(at..at + 2) {
        Some(s) => Ok(u16::from_le_bytes([s[0], s[1]])),
        None => Err(Error::Truncated),
    }
}

fn u32_at(b: &[u8], at: usize) -> Result<u32, Error> {
    match b.get(at..at + 4) {
        Some(s) => Ok(u32::from_le_bytes([s[0], s[1], s[2], s[3]])),
        None => Err(Error::Truncated),
    }
}

/// CRC-32 as zlib's `crc32` (IEEE 802.3, reflected; `crc` crate's `CRC_32_ISO_HDLC`), its
/// 1 KiB table built at compile time.
const CRC32: crc::Crc<u32> = crc::Crc::<u32>::new(&crc::CRC_32_ISO_HDLC);

/// The checksum a blob of these bytes must carry (CRC-32 of `0..28` then `32..`).
pub fn checksum(blob: &[u8]) -> u32 {
    let head = blob.get(..28).unwrap_or(&[]);
    let body = blob.get(HEADER_BYTES..).unwrap_or(&[]);
    let mut crc = CRC32.digest();
    crc.update(head);
    crc.update(body);
    crc.finalize()
}

/// A tensor-table entry, validated.
#[derive(Clone, Copy, Debug)]
pub struct Entry<'a> {
    /// The tensor's name.
    pub name: &'a str,
    /// Its element type.
    pub dtype: Dtype,
    /// Its rank (at most [`MAX_RANK`]).
    pub rank: usize,
    /// Its dimensions; entries past `rank` are 1.
    pub dims: [usize; MAX_RANK],
    /// Its bytes.
    pub data: &'a [u8],
}

impl<'a> Entry<'a> {
    /// The dimensions as a slice.
    pub fn shape(&self) -> &[usize] {
        self.dims.get(..self.rank).unwrap_or(&self.dims)
    }
    /// Number of elements.
    pub fn len(&self) -> usize {
        self.data.len() / self.dtype.size()
    }
    /// True for a tensor with no elements.
    pub fn is_empty(&self) -> bool {
        self.data.is_empty()
    }
    /// The data as `f32`, zero-copy.
    ///
    /// # Errors
    /// [`Error::WrongDtype`] unless the dtype is f32; [`Error::Misaligned`] if the bytes are not
    /// 4-byte aligned in memory.
    pub fn f32s(&self) -> Result<&'a [f32], Error> {
        if self.dtype != Dtype::F32 {
            return Err(Error::WrongDtype);
        }
        bytemuck::try_cast_slice(self.data).map_err(|_| Error::Misaligned)
    }
    /// The data as `i32`, zero-copy (errors as [`Entry::f32s`]).
    pub fn i32s(&self) -> Result<&'a [i32], Error> {
        if self.dtype != Dtype::I32 {
            return Err(Error::WrongDtype);
        }
        bytemuck::try_cast_slice(self.data).map_err(|_| Error::Misaligned)
    }
    /// The data as `u16`, zero-copy (errors as [`Entry::f32s`]).
    pub fn u16s(&self) -> Result<&'a [u16], Error> {
        if self.dtype != Dtype::U16 {
            return Err(Error::WrongDtype);
        }
        bytemuck::try_cast_slice(self.data).map_err(|_| Error::Misaligned)
    }
    /// The data as `i16`, zero-copy (errors as [`Entry::f32s`]).
    pub fn i16s(&self) -> Result<&'a [i16], Error> {
        if self.dtype != Dtype::I16 {
            return Err(Error::WrongDtype);
        }
        bytemuck::try_cast_slice(self.data).map_err(|_| Error::Misaligned)
    }
    /// The data as `i8` (errors: [`Error::WrongDtype`]).
    pub fn i8s(&self) -> Result<&'a [i8], Error> {
        if self.dtype != Dtype::I8 {
            return Err(Error::WrongDtype);
        }
        Ok(bytemuck::cast_slice(self.data))
    }
    /// The data as `u8` (errors: [`Error::WrongDtype`]).
    pub fn u8s(&self) -> Result<&'a [u8], Error> {
        if self.dtype != Dtype::U8 {
            return Err(Error::WrongDtype);
        }
        Ok(self.data)
    }
}

/// A blob whose header, checksum and tensor table have been validated.
#[derive(Clone, Copy, Debug)]
pub struct Blob<'a> {
    bytes: &'a [u8],
    /// The decoded header.
    pub header: Header,
}

impl<'a> Blob<'a> {
    /// Validate a blob of `kind` for the preset with `preset_id` and `shape_hash`. `bytes` may
    /// be longer than the blob (a flash partition); only the header's `total_len` is read.
    ///
    /// # Errors
    /// [`Error::Truncated`], [`Error::BadMagic`], [`Error::UnsupportedVersion`],
    /// [`Error::WrongPreset`], [`Error::ShapeHashMismatch`], [`Error::BadChecksum`],
    /// [`Error::BadTensorEntry`], [`Error::TensorOutOfBounds`], [`Error::Misaligned`].
    pub fn parse(
        bytes: &'a [u8],
        kind: Kind,
        preset_id: u32,
        shape_hash: u32,
    ) -> Result<Self, Error> {
        if bytes.len() < HEADER_BYTES {
            return Err(Error::Truncated);
        }
        if bytes[..4] != kind.magic() {
            return Err(Error::BadMagic);
        }
        let header = Header {
            version: u16_at(bytes, 4)?,
            precision: u16_at(bytes, 6)?,
            preset: u32_at(bytes, 8)?,
            shape_hash: u32_at(bytes, 12)?,
            count: u32_at(bytes, 16)?,
            data_offset: u32_at(bytes, 20)?,
            total_len: u32_at(bytes, 24)?,
            checksum: u32_at(bytes, 28)?,
        };
        if header.version != VERSION {
            return Err(Error::UnsupportedVersion);
        }
        let total = header.total_len as usize;
        if total < HEADER_BYTES || bytes.len() < total {
            return Err(Error::Truncated);
        }
        let bytes = &bytes[..total];
        if checksum(bytes) != header.checksum {
            return Err(Error::BadChecksum);
        }
        if header.preset != preset_id {
            return Err(Error::WrongPreset);
        }
        if header.shape_hash != shape_hash {
            return Err(Error::ShapeHashMismatch);
        }
        if header.precision > 1 {
            return Err(Error::WrongPrecision);
        }
        let count = header.count as usize;
        let table_end = count
            .checked_mul(ENTRY_BYTES)
            .and_then(|t| t.checked_add(HEADER_BYTES))
            .ok_or(Error::TensorOutOfBounds)?;
        let data_offset = header.data_offset as usize;
        if table_end > data_offset || data_offset > total {
            return Err(Error::TensorOutOfBounds);
        }
        if data_offset % ALIGN != 0 {
            return Err(Error::Misaligned);
        }
        // The blob's first byte must be 4-aligned in memory so f32 views are zero-copy.
        if bytemuck::try_cast_slice::<u8, u32>(&bytes[..HEADER_BYTES]).is_err() {
            return Err(Error::Misaligned);
        }
        let blob = Blob { bytes, header };
        let mut end = data_offset;
        for i in 0..count {
            let e = blob.raw_entry(i)?;
            let off = e.1;
            if off < end {
                return Err(Error::TensorOutOfBounds);
            }
            end = off + e.0.data.len();
        }
        Ok(blob)
    }

    /// Precision field of the header.
    pub fn precision(&self) -> Precision {
        if self.header.precision == 1 {
            Precision::Int8
        } else {
            Precision::F32
        }
    }

    /// Number of tensors.
    pub fn len(&self) -> usize {
        self.header.count as usize
    }

    /// True for a blob without tensors.
    pub fn is_empty(&self) -> bool {
        self.header.count == 0
    }

    /// Entry `i` and its offset, validated.
    fn raw_entry(&self, i: usize) -> Result<(Entry<'a>, usize), Error> {
        let at = HEADER_BYTES + i * ENTRY_BYTES;
        let e = self.bytes.get(at..at + ENTRY_BYTES).ok_or(Error::Truncated)?;
        let name_field = &e[..NAME_BYTES];
        let name_len = name_field.iter().position(|&c| c == 0).ok_or(Error::BadTensorEntry)?;
        if name_len == 0 || name_field[name_len..].iter().any(|&c| c != 0) {
            return Err(Error::BadTensorEntry);
        }
        let name =
            core::str::from_utf8(&name_field[..name_len]).map_err(|_| Error::BadTensorEntry)?;
        let dtype = Dtype::from_code(e[32]).ok_or(Error::BadTensorEntry)?;
        let rank = e[33] as usize;
        if rank > MAX_RANK || e[34] != 0 || e[35] != 0 {
            return Err(Error::BadTensorEntry);
        }
        let mut dims = [1usize; MAX_RANK];
        let mut n: usize = 1;
        for (d, dim) in dims.iter_mut().enumerate() {
            let v = u32_at(e, 36 + 4 * d)? as usize;
            if d < rank {
                *dim = v;
                n = n.checked_mul(v).ok_or(Error::BadTensorEntry)?;
            } else if v != 0 {
                return Err(Error::BadTensorEntry);
            }
        }
        let off = u32_at(e, 56)? as usize;
        let len = u32_at(e, 60)? as usize;
        if n.checked_mul(dtype.size()) != Some(len) {
            return Err(Error::BadTensorEntry);
        }
        if off % ALIGN != 0 {
            return Err(Error::Misaligned);
        }
        let end = off.checked_add(len).ok_or(Error::TensorOutOfBounds)?;
        if off < self.header.data_offset as usize || end > self.bytes.len() {
            return Err(Error::TensorOutOfBounds);
        }
        Ok((Entry { name, dtype, rank, dims, data: &self.bytes[off..end] }, off))
    }

    /// Entry `i` (validated by [`Blob::parse`]).
    ///
    /// # Errors
    /// [`Error::MissingTensor`] past the end of the table.
    pub fn entry(&self, i: usize) -> Result<Entry<'a>, Error> {
        if i >= self.len() {
            return Err(Error::MissingTensor);
        }
        self.raw_entry(i).map(|e| e.0)
    }

    /// The first entry called `name` (host tools; the core walks the table with a [`Cursor`]).
    ///
    /// # Errors
    /// [`Error::MissingTensor`] when there is none.
    pub fn find(&self, name: &str) -> Result<Entry<'a>, Error> {
        for i in 0..self.len() {
            let e = self.entry(i)?;
            if e.name == name {
                return Ok(e);
            }
        }
        Err(Error::MissingTensor)
    }

    /// A cursor at the first entry.
    pub fn cursor(&self) -> Cursor<'a> {
        Cursor { blob: *self, next: 0 }
    }
}

/// Walks a blob's table in order, checking each entry against what the reader expects.
#[derive(Clone, Copy, Debug)]
pub struct Cursor<'a> {
    blob: Blob<'a>,
    next: usize,
}

/// A tensor name given in dot-separated parts, compared without building a string.
#[derive(Clone, Copy, Debug)]
pub struct Name<'n> {
    /// The parts, joined with `.`; numeric parts may be given as [`Part::Index`].
    pub parts: &'n [Part<'n>],
}

/// One part of a [`Name`].
#[derive(Clone, Copy, Debug)]
pub enum Part<'n> {
    /// Literal text.
    Text(&'n str),
    /// A decimal index.
    Index(usize),
}

impl Name<'_> {
    /// Does `s` spell this name?
    pub fn matches(&self, s: &str) -> bool {
        let mut rest = s.as_bytes();
        for (i, p) in self.parts.iter().enumerate() {
            if i > 0 {
                match rest.split_first() {
                    Some((b'.', r)) => rest = r,
                    _ => return false,
                }
            }
            match *p {
                Part::Text(t) => match rest.strip_prefix(t.as_bytes()) {
                    Some(r) => rest = r,
                    None => return false,
                },
                Part::Index(n) => {
                    let mut digits = [0u8; 20];
                    let mut k = digits.len();
                    let mut v = n;
                    loop {
                        k -= 1;
                        digits[k] = b'0' + (v % 10) as u8;
                        v /= 10;
                        if v == 0 {
                            break;
                        }
                    }
                    match rest.strip_prefix(&digits[k..]) {
                        Some(r) => rest = r,
                        None => return false,
                    }
                }
            }
        }
        rest.is_empty()
    }

    /// Write the name with `.` separators (for host tools and messages).
    ///
    /// # Errors
    /// Whatever the writer returns.
    pub fn write_to(&self, w: &mut impl core::fmt::Write) -> core::fmt::Result {
        for (i, p) in self.parts.iter().enumerate() {
            if i > 0 {
                w.write_char('.')?;
            }
            match *p {
                Part::Text(t) => w.write_str(t)?,
                Part::Index(n) => write!(w, "{n}")?,
            }
        }
        Ok(())
    }
}

impl<'a> Cursor<'a> {
    /// The next entry, which must be called `name` with `dtype` and `shape`.
    ///
    /// # Errors
    /// [`Error::MissingTensor`] for another name or the end of the table,
    /// [`Error::WrongDtype`], [`Error::WrongShape`].
    pub fn take(
        &mut self,
        name: Name<'_>,
        dtype: Dtype,
        shape: &[usize],
    ) -> Result<Entry<'a>, Error> {
        let e = self.blob.entry(self.next)?;
        if !name.matches(e.name) {
            return Err(Error::MissingTensor);
        }
        if e.dtype != dtype {
            return Err(Error::WrongDtype);
        }
        if e.shape() != shape {
            return Err(Error::WrongShape);
        }
        self.next += 1;
        Ok(e)
    }

    /// The next entry, which must be called `name` (one part) with `dtype` and `shape`.
    ///
    /// # Errors
    /// As [`Cursor::take`].
    pub fn take_named(
        &mut self,
        name: &str,
        dtype: Dtype,
        shape: &[usize],
    ) -> Result<Entry<'a>, Error> {
        self.take(Name { parts: &[Part::Text(name)] }, dtype, shape)
    }

    /// The next entry, which must be called `name` with `dtype`; its shape is the caller's to
    /// check.
    ///
    /// # Errors
    /// [`Error::MissingTensor`], [`Error::WrongDtype`].
    pub fn take_any(&mut self, name: &str, dtype: Dtype) -> Result<Entry<'a>, Error> {
        let e = self.blob.entry(self.next)?;
        if e.name != name {
            return Err(Error::MissingTensor);
        }
        if e.dtype != dtype {
            return Err(Error::WrongDtype);
        }
        self.next += 1;
        Ok(e)
    }

    /// True when every entry has been taken.
    pub fn at_end(&self) -> bool {
        self.next == self.blob.len()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn checksum_is_zlibs_crc32_without_the_checksum_field() {
        assert_eq!(CRC32.checksum(b"123456789"), 0xCBF4_3926);
        let mut b = [0u8; 40];
        for (i, x) in b.iter_mut().enumerate() {
            *x = i as u8;
        }
        // zlib.crc32(bytes(range(28)) + bytes(range(32, 40))).
        assert_eq!(checksum(&b), 0x64D3_7D87);
        b[28..32].fill(0xFF);
        assert_eq!(checksum(&b), 0x64D3_7D87);
    }
}
