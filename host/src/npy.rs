//! Writing and reading `.npy` arrays (NumPy's format, via npyz).

use std::io::BufWriter;
use std::path::Path;

use anyhow::{bail, Context, Result};
use npyz::WriterBuilder;

fn write<T: npyz::Serialize + npyz::AutoSerialize + Copy>(
    path: &Path,
    shape: &[usize],
    data: &[T],
) -> Result<()> {
    let n: usize = shape.iter().product();
    if n != data.len() {
        bail!("{}: {} values for shape {shape:?}", path.display(), data.len());
    }
    let file =
        std::fs::File::create(path).with_context(|| format!("cannot create {}", path.display()))?;
    let dims: Vec<u64> = shape.iter().map(|&d| d as u64).collect();
    let mut w = npyz::WriteOptions::new()
        .default_dtype()
        .shape(&dims)
        .writer(BufWriter::new(file))
        .begin_nd()
        .with_context(|| format!("cannot write {}", path.display()))?;
    w.extend(data.iter().copied()).with_context(|| format!("cannot write {}", path.display()))?;
    w.finish().with_context(|| format!("cannot write {}", path.display()))?;
    Ok(())
}

/// Write an f32 array (C order).
///
/// # Errors
/// A shape that does not match the data, or an I/O failure.
pub fn write_f32(path: &Path, shape: &[usize], data: &[f32]) -> Result<()> {
    write(path, shape, data)
}

/// Write a u8 array (C order).
///
/// # Errors
/// As [`write_f32`].
pub fn write_u8(path: &Path, shape: &[usize], data: &[u8]) -> Result<()> {
    write(path, shape, data)
}

/// Read an f32 (or f64, narrowed) array: its shape and values.
///
/// # Errors
/// An unreadable file or another dtype.
pub fn read_f32(path: &Path) -> Result<(Vec<usize>, Vec<f32>)> {
    let bytes = std::fs::read(path).with_context(|| format!("cannot read {}", path.display()))?;
    let npy = npyz::NpyFile::new(&bytes[..])
        .with_context(|| format!("{}: not an .npy file", path.display()))?;
    let shape: Vec<usize> = npy.shape().iter().map(|&d| d as usize).collect();
    let descr = npy.dtype().descr();
    let data = match descr.trim_matches('\'') {
        "<f4" => npy.into_vec::<f32>()?,
        "<f8" => npy.into_vec::<f64>()?.into_iter().map(|x| x as f32).collect(),
        other => bail!("{}: dtype {other}; expected float32 or float64", path.display()),
    };
    Ok((shape, data))
}

/// Stage a folder of outputs next to `out` and move it into place only when complete, so a
/// failed run leaves no half-written folder.
pub struct StagedDir {
    tmp: std::path::PathBuf,
    out: std::path::PathBuf,
}

impl StagedDir {
    /// Start staging `out` (created, or replaced when it exists, on [`StagedDir::commit`]).
    ///
    /// # Errors
    /// The staging folder cannot be created.
    pub fn new(out: &Path) -> Result<Self> {
        let name = out.file_name().context("output folder has no name")?;
        let parent = out.parent().filter(|p| !p.as_os_str().is_empty()).unwrap_or(Path::new("."));
        let tmp = parent.join(format!(".{}.part", name.to_string_lossy()));
        if tmp.exists() {
            std::fs::remove_dir_all(&tmp)
                .with_context(|| format!("cannot clear {}", tmp.display()))?;
        }
        std::fs::create_dir_all(&tmp)
            .with_context(|| format!("cannot create {}", tmp.display()))?;
        Ok(StagedDir { tmp, out: out.to_path_buf() })
    }

    /// Where to write the files meanwhile.
    pub fn path(&self) -> &Path {
        &self.tmp
    }

    /// Move the staged folder to its place.
    ///
    /// # Errors
    /// The rename fails.
    pub fn commit(self) -> Result<()> {
        if self.out.exists() {
            std::fs::remove_dir_all(&self.out)
                .with_context(|| format!("cannot replace {}", self.out.display()))?;
        }
        std::fs::rename(&self.tmp, &self.out)
            .with_context(|| format!("cannot write {}", self.out.display()))?;
        Ok(())
    }
}

impl Drop for StagedDir {
    fn drop(&mut self) {
        // Only an uncommitted stage is still there.
        let _ = std::fs::remove_dir_all(&self.tmp);
    }
}
