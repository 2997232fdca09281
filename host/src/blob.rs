//! Writing blobs in the container format of `o3n_core::blob` (`docs/FORMAT.md`), and loading
//! them into 16-byte-aligned memory so the core's zero-copy views work.

use std::path::Path;

use anyhow::{bail, Context, Result};
use o3n_core::blob::{self, Dtype, Kind, Precision, ALIGN, ENTRY_BYTES, HEADER_BYTES, NAME_BYTES};
use o3n_core::Preset;

/// A blob under construction: tensors are laid out in the order they are added.
pub struct BlobWriter {
    kind: Kind,
    precision: Precision,
    preset: Preset,
    tensors: Vec<(String, Dtype, Vec<usize>, Vec<u8>)>,
}

impl BlobWriter {
    /// An empty blob of `kind` for `preset`.
    pub fn new(kind: Kind, precision: Precision, preset: Preset) -> Self {
        BlobWriter { kind, precision, preset, tensors: Vec::new() }
    }

    /// Append a tensor of raw little-endian bytes.
    pub fn add_raw(
        &mut self,
        name: &str,
        dtype: Dtype,
        shape: &[usize],
        bytes: Vec<u8>,
    ) -> Result<()> {
        if name.is_empty() || name.len() >= NAME_BYTES || name.contains('\0') {
            bail!("tensor name {name:?} must be 1 to {} bytes without NUL", NAME_BYTES - 1);
        }
        if shape.len() > blob::MAX_RANK {
            bail!("tensor {name}: rank {} above {}", shape.len(), blob::MAX_RANK);
        }
        let n: usize = shape.iter().product();
        if n * dtype.size() != bytes.len() {
            bail!("tensor {name}: {} bytes for shape {shape:?}", bytes.len());
        }
        self.tensors.push((name.to_string(), dtype, shape.to_vec(), bytes));
        Ok(())
    }

    /// Append an f32 tensor.
    pub fn add_f32(&mut self, name: &str, shape: &[usize], data: &[f32]) -> Result<()> {
        self.add_raw(name, Dtype::F32, shape, data.iter().flat_map(|x| x.to_le_bytes()).collect())
    }
    /// Append an i32 tensor.
    pub fn add_i32(&mut self, name: &str, shape: &[usize], data: &[i32]) -> Result<()> {
        self.add_raw(name, Dtype::I32, shape, data.iter().flat_map(|x| x.to_le_bytes()).collect())
    }
    /// Append a u16 tensor.
    pub fn add_u16(&mut self, name: &str, shape: &[usize], data: &[u16]) -> Result<()> {
        self.add_raw(name, Dtype::U16, shape, data.iter().flat_map(|x| x.to_le_bytes()).collect())
    }
    /// Append an i16 tensor.
    pub fn add_i16(&mut self, name: &str, shape: &[usize], data: &[i16]) -> Result<()> {
        self.add_raw(name, Dtype::I16, shape, data.iter().flat_map(|x| x.to_le_bytes()).collect())
    }
    /// Append an i8 tensor.
    pub fn add_i8(&mut self, name: &str, shape: &[usize], data: &[i8]) -> Result<()> {
        self.add_raw(name, Dtype::I8, shape, data.iter().map(|&x| x as u8).collect())
    }
    /// Append a u8 tensor.
    pub fn add_u8(&mut self, name: &str, shape: &[usize], data: &[u8]) -> Result<()> {
        self.add_raw(name, Dtype::U8, shape, data.to_vec())
    }

    /// The finished blob: header, table, 16-aligned data, checksum.
    pub fn finish(self) -> Result<Vec<u8>> {
        let align = |x: usize| x.div_ceil(ALIGN) * ALIGN;
        let table_end = HEADER_BYTES + ENTRY_BYTES * self.tensors.len();
        let data_offset = align(table_end);
        let mut offsets = Vec::with_capacity(self.tensors.len());
        let mut at = data_offset;
        for t in &self.tensors {
            offsets.push(at);
            at = align(at + t.3.len());
        }
        let total = at;
        if u32::try_from(total).is_err() {
            bail!("blob of {total} bytes is larger than the format's 4 GiB");
        }
        let mut out = vec![0u8; total];
        out[..4].copy_from_slice(&self.kind.magic());
        out[4..6].copy_from_slice(&blob::VERSION.to_le_bytes());
        out[6..8].copy_from_slice(&(self.precision as u16).to_le_bytes());
        out[8..12].copy_from_slice(&self.preset.id.to_le_bytes());
        out[12..16].copy_from_slice(&self.preset.shape_hash().to_le_bytes());
        out[16..20].copy_from_slice(&(self.tensors.len() as u32).to_le_bytes());
        out[20..24].copy_from_slice(&(data_offset as u32).to_le_bytes());
        out[24..28].copy_from_slice(&(total as u32).to_le_bytes());
        for (i, ((name, dtype, shape, bytes), &off)) in
            self.tensors.iter().zip(&offsets).enumerate()
        {
            let e = HEADER_BYTES + i * ENTRY_BYTES;
            out[e..e + name.len()].copy_from_slice(name.as_bytes());
            out[e + 32] = *dtype as u8;
            out[e + 33] = shape.len() as u8;
            for (d, &dim) in shape.iter().enumerate() {
                let dim = u32::try_from(dim).context("dimension above u32")?;
                out[e + 36 + 4 * d..e + 40 + 4 * d].copy_from_slice(&dim.to_le_bytes());
            }
            out[e + 56..e + 60].copy_from_slice(&(off as u32).to_le_bytes());
            out[e + 60..e + 64].copy_from_slice(&(bytes.len() as u32).to_le_bytes());
            out[off..off + bytes.len()].copy_from_slice(bytes);
        }
        let crc = blob::checksum(&out);
        out[28..32].copy_from_slice(&crc.to_le_bytes());
        Ok(out)
    }
}

/// Bytes in 16-byte-aligned memory (blobs are parsed in place).
pub struct Aligned {
    words: Vec<u128>,
    len: usize,
}

impl Aligned {
    /// Copy `bytes` into aligned memory.
    pub fn from_bytes(bytes: &[u8]) -> Self {
        let mut words = vec![0u128; bytes.len().div_ceil(16)];
        bytemuck::cast_slice_mut::<u128, u8>(&mut words)[..bytes.len()].copy_from_slice(bytes);
        Aligned { words, len: bytes.len() }
    }

    /// Read a file into aligned memory.
    pub fn read(path: &Path) -> Result<Self> {
        let bytes =
            std::fs::read(path).with_context(|| format!("cannot read {}", path.display()))?;
        Ok(Self::from_bytes(&bytes))
    }

    /// The bytes.
    pub fn bytes(&self) -> &[u8] {
        &bytemuck::cast_slice::<u128, u8>(&self.words)[..self.len]
    }

    /// The bytes, mutable (tests corrupt blobs with this).
    pub fn bytes_mut(&mut self) -> &mut [u8] {
        &mut bytemuck::cast_slice_mut::<u128, u8>(&mut self.words)[..self.len]
    }
}

/// Write `bytes` to `path` atomically: a temporary file beside it, then a rename, so a failed
/// run never leaves a half-written blob.
pub fn write_atomic(path: &Path, bytes: &[u8]) -> Result<()> {
    let dir = path.parent().filter(|p| !p.as_os_str().is_empty()).unwrap_or(Path::new("."));
    let name = path.file_name().context("output path has no file name")?;
    let tmp = dir.join(format!(".{}.part", name.to_string_lossy()));
    std::fs::write(&tmp, bytes).with_context(|| format!("cannot write {}", tmp.display()))?;
    std::fs::rename(&tmp, path).with_context(|| format!("cannot write {}", path.display()))?;
    Ok(())
}
