//! Reading a vocabulary's text embeddings, as `o3n vocab`, `o3n convert --calib-texts` and
//! `o3n compare` take them: an `Nc x 512` `.npy` with a names file, or a `.safetensors` with one
//! 512-vector per tensor, named after its class.

use std::path::Path;

use anyhow::{bail, Context, Result};

/// Names and text rows from a `.npy` (with a names file) or a `.safetensors`.
///
/// # Errors
/// Unreadable or malformed files; a names file whose count differs from the rows.
pub fn read_texts(texts: &Path, names: Option<&Path>) -> Result<(Vec<String>, Vec<Vec<f32>>)> {
    let ext = texts.extension().and_then(|e| e.to_str()).unwrap_or("").to_ascii_lowercase();
    match ext.as_str() {
        "npy" => {
            let rows = read_npy_rows(texts)?;
            let names_path =
                names.map_or_else(|| texts.with_file_name("names.txt"), Path::to_path_buf);
            let names = read_names(&names_path)?;
            if names.len() != rows.len() {
                bail!(
                    "{} has {} names but {} has {} rows; give one name per row",
                    names_path.display(),
                    names.len(),
                    texts.display(),
                    rows.len()
                );
            }
            Ok((names, rows))
        }
        "safetensors" => {
            let order = names.map(read_names).transpose()?;
            read_safetensors_rows(texts, order)
        }
        _ => bail!("{}: texts must be a .npy or a .safetensors file", texts.display()),
    }
}

/// Names, one per line; surrounding whitespace and blank lines are dropped.
fn read_names(path: &Path) -> Result<Vec<String>> {
    let text = std::fs::read_to_string(path)
        .with_context(|| format!("cannot read names file {}", path.display()))?;
    Ok(text.lines().map(str::trim).filter(|l| !l.is_empty()).map(str::to_string).collect())
}

/// The rows of an `Nc x D` (or `D`, one row) f32 or f64 `.npy`.
fn read_npy_rows(path: &Path) -> Result<Vec<Vec<f32>>> {
    let bytes = std::fs::read(path).with_context(|| format!("cannot read {}", path.display()))?;
    let npy = npyz::NpyFile::new(&bytes[..])
        .with_context(|| format!("{}: not a .npy", path.display()))?;
    let shape: Vec<usize> = npy.shape().iter().map(|&d| d as usize).collect();
    let (n, d) = match shape[..] {
        [d] => (1, d),
        [n, d] => (n, d),
        _ => bail!("{}: shape {shape:?}; texts must be Nc x 512", path.display()),
    };
    let fortran = matches!(npy.order(), npyz::Order::Fortran);
    let descr = npy.dtype().descr();
    let data: Vec<f32> = match descr.trim_matches('\'') {
        "<f4" => npy.into_vec::<f32>(),
        "<f8" => npy.into_vec::<f64>().map(|v| v.into_iter().map(|x| x as f32).collect()),
        other => bail!("{}: dtype {other}; texts must be f32", path.display()),
    }
    .with_context(|| format!("cannot read {}", path.display()))?;
    let at = |l: usize, o: usize| if fortran { data[o * n + l] } else { data[l * d + o] };
    Ok((0..n).map(|l| (0..d).map(|o| at(l, o)).collect()).collect())
}

/// One row per tensor of a `.safetensors`, named after the tensor: all of them in file order,
/// or those of `order` in that order.
fn read_safetensors_rows(
    path: &Path,
    order: Option<Vec<String>>,
) -> Result<(Vec<String>, Vec<Vec<f32>>)> {
    use safetensors::{Dtype, SafeTensors};
    let bytes = std::fs::read(path).with_context(|| format!("cannot read {}", path.display()))?;
    let st = SafeTensors::deserialize(&bytes)
        .with_context(|| format!("{}: not a .safetensors file", path.display()))?;
    let names = match order {
        Some(o) => o,
        None => SafeTensors::read_metadata(&bytes)
            .with_context(|| format!("{}: not a .safetensors file", path.display()))?
            .1
            .offset_keys(),
    };
    let mut rows = Vec::with_capacity(names.len());
    for name in &names {
        let t = st
            .tensor(name)
            .with_context(|| format!("{}: no tensor named {name:?}", path.display()))?;
        let row: Vec<f32> = match t.dtype() {
            Dtype::F32 => t
                .data()
                .chunks_exact(4)
                .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
                .collect(),
            Dtype::F64 => t
                .data()
                .chunks_exact(8)
                .map(|c| {
                    let mut b = [0u8; 8];
                    b.copy_from_slice(c);
                    f64::from_le_bytes(b) as f32
                })
                .collect(),
            other => bail!("{}: tensor {name:?} is {other:?}; texts must be f32", path.display()),
        };
        if t.shape().iter().filter(|&&d| d != 1).count() > 1 {
            bail!(
                "{}: tensor {name:?} has shape {:?}; one 512-vector per class",
                path.display(),
                t.shape()
            );
        }
        rows.push(row);
    }
    Ok((names, rows))
}
