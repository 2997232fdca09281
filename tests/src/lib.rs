//! Golden-output suites: the committed cases under `tests/golden/`, produced by the PyTorch
//! reference in `tests/reference/`, and the helpers that read them.
//!
//! A case is a folder (`tests/golden/cases/<name>/`) with `manifest.json`, `image.png`,
//! `calibration.json`, `tables/*.npy`, `vocab/` and `blocks/*.npy`; see
//! `tests/reference/README.md`.
#![deny(missing_docs)]

use std::fs;
use std::path::{Path, PathBuf};

use serde_json::Value;

/// The folder holding the committed fixtures.
pub fn golden_dir() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("golden")
}

/// Every committed case folder, sorted by name.
pub fn case_dirs() -> Vec<PathBuf> {
    let mut v: Vec<PathBuf> = fs::read_dir(golden_dir().join("cases"))
        .expect("tests/golden/cases is missing")
        .map(|e| e.expect("unreadable entry in tests/golden/cases").path())
        .filter(|p| p.join("manifest.json").is_file())
        .collect();
    v.sort();
    v
}

/// A case's manifest.
pub fn manifest(dir: &Path) -> Value {
    let text = fs::read_to_string(dir.join("manifest.json"))
        .unwrap_or_else(|e| panic!("{}: {e}", dir.join("manifest.json").display()));
    serde_json::from_str(&text).unwrap_or_else(|e| panic!("{}: {e}", dir.display()))
}

/// An `.npy` array: its shape and its elements, widened to `f64` (exact for every dtype the
/// fixtures use: u8, i32, f32, f64).
#[derive(Debug, Clone)]
pub struct Array {
    /// Dimensions, outermost first.
    pub shape: Vec<usize>,
    /// NumPy's dtype string, e.g. `<f4`, `|u1`, `<i4`.
    pub dtype: String,
    /// Elements in C order.
    pub data: Vec<f64>,
}

/// Read an `.npy` file of dtype u8, i32, f32 or f64.
pub fn read_npy(path: &Path) -> Array {
    let bytes = fs::read(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    let npy = npyz::NpyFile::new(&bytes[..]).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    let shape: Vec<usize> = npy.shape().iter().map(|&d| d as usize).collect();
    let dtype = npy.dtype().descr();
    let data: Vec<f64> = match dtype.trim_matches('\'') {
        "|u1" => npy.into_vec::<u8>().map(|v| v.into_iter().map(f64::from).collect()),
        "<i4" => npy.into_vec::<i32>().map(|v| v.into_iter().map(f64::from).collect()),
        "<f4" => npy.into_vec::<f32>().map(|v| v.into_iter().map(f64::from).collect()),
        "<f8" => npy.into_vec::<f64>(),
        other => panic!("{}: unsupported dtype {other}", path.display()),
    }
    .unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    Array { shape, dtype: dtype.trim_matches('\'').to_string(), data }
}

/// Hex SHA-256 of a file.
pub fn sha256_hex(path: &Path) -> String {
    use sha2::{Digest, Sha256};
    let bytes = fs::read(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    Sha256::digest(&bytes).iter().map(|b| format!("{b:02x}")).collect()
}
