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

/// Lower-case hex of bytes (a digest).
pub fn hex(bytes: &[u8]) -> String {
    bytes.iter().map(|b| format!("{b:02x}")).collect()
}

/// Hex SHA-256 of a file.
pub fn sha256_hex(path: &Path) -> String {
    use sha2::{Digest, Sha256};
    let bytes = fs::read(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    hex(&Sha256::digest(&bytes))
}

/// A case's `calibration.json` as host calibration parameters.
pub fn case_calibration(dir: &Path) -> o3n_host::calib::CalibParams {
    let path = dir.join("calibration.json");
    let text = fs::read_to_string(&path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    let v: Value =
        serde_json::from_str(&text).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    let num = |k: &str| v[k].as_f64().unwrap_or_else(|| panic!("{}: {k}", path.display()));
    let arr = |k: &str| -> [f64; 3] {
        let a: Vec<f64> = v[k]
            .as_array()
            .unwrap_or_else(|| panic!("{k}"))
            .iter()
            .map(|x| x.as_f64().unwrap_or(f64::NAN))
            .collect();
        [a[0], a[1], *a.get(2).unwrap_or(&0.0)]
    };
    let band = arr("band_deg");
    o3n_host::calib::CalibParams {
        band_deg: [band[0], band[1]],
        fov_deg: num("fov_deg"),
        rotation_deg: arr("rotation_deg"),
        translation: arr("translation"),
        z_min: num("z_min"),
        height: num("height") as usize,
        width: num("width") as usize,
    }
}

/// A case's vocabulary: its names and text rows (f32, Nc x 512).
pub fn case_vocab(dir: &Path) -> (Vec<String>, Vec<Vec<f32>>) {
    let names: Vec<String> = fs::read_to_string(dir.join("vocab/names.txt"))
        .expect("vocab/names.txt")
        .lines()
        .filter(|l| !l.is_empty())
        .map(str::to_string)
        .collect();
    let t = read_npy(&dir.join("vocab/text.npy"));
    let rows = t.data.chunks(t.shape[1]).map(|r| r.iter().map(|&x| x as f32).collect()).collect();
    (names, rows)
}

/// The reference checkpoint's bytes.
pub fn checkpoint_bytes() -> Vec<u8> {
    let path = golden_dir().join("checkpoints/seed-7.safetensors");
    fs::read(&path).unwrap_or_else(|e| panic!("{}: {e}", path.display()))
}

/// A case's tolerance for the f32 pass, as its manifest's `tolerance` names it.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Tolerance {
    /// Per block, max |rust - ref| <= `rtol` x max |ref| (`tolerance.float32.rtol_of_max_abs`,
    /// class `close`).
    pub rtol: f64,
    /// Labels may differ only where the reference's top-two scores are closer than this
    /// (`tolerance.uint8.near_tie_gap`, the gap below which the manifest's `near_ties` are
    /// counted; its `except` says the same in words).
    pub tie: f64,
}

/// A case's [`Tolerance`], read from its `manifest.json`.
///
/// # Errors
/// A manifest without `tolerance.float32.rtol_of_max_abs` or `tolerance.uint8.near_tie_gap`,
/// or with one that is not a finite number >= 0, or a float32 class other than `close`: the
/// message names the manifest and the key.
pub fn case_tolerance(case: &Path) -> Result<Tolerance, String> {
    let m = manifest(case);
    let path = case.join("manifest.json");
    let t = &m["tolerance"];
    let class = &t["float32"]["class"];
    if class != "close" {
        return Err(format!(
            "{}: tolerance.float32.class is {class}; the f32 runner compares class \"close\" \
             (rtol_of_max_abs)",
            path.display()
        ));
    }
    let number = |section: &str, key: &str| match t[section][key].as_f64() {
        Some(x) if x.is_finite() && x >= 0.0 => Ok(x),
        _ => Err(format!(
            "{}: no tolerance.{section}.{key} (a finite number >= 0), found {}",
            path.display(),
            t[section][key]
        )),
    };
    Ok(Tolerance {
        rtol: number("float32", "rtol_of_max_abs")?,
        tie: number("uint8", "near_tie_gap")?,
    })
}

/// `max |want - got| / max |want|` (the absolute difference when `want` is all zero).
pub fn relative_diff(want: &[f64], got: &[f32]) -> f64 {
    let scale = want.iter().fold(0.0f64, |m, x| m.max(x.abs()));
    let diff = want.iter().zip(got).fold(0.0f64, |m, (w, &g)| m.max((w - f64::from(g)).abs()));
    if want.len() != got.len() {
        return f64::INFINITY;
    }
    if scale > 0.0 {
        diff / scale
    } else {
        diff
    }
}

/// Top-two gap at flat position `i` over the `rows` of a `k x n` array.
fn gap(a: &Array, i: usize, rows: &[usize]) -> f64 {
    let n = a.data.len() / a.shape[0];
    let mut v: Vec<f64> = rows.iter().map(|&r| a.data[r * n + i]).collect();
    v.sort_by(|x, y| y.total_cmp(x));
    if v.len() < 2 {
        f64::INFINITY
    } else {
        v[0] - v[1]
    }
}

/// Compare labels with a case's `13_labels.npy`: `Ok((differing, near_ties))` when every
/// difference is at a voxel whose reference top-two occupancy logits, or (for unknown voxels)
/// top-two novel scores `cost + p` at its half-resolution cell, are closer than `tie`
/// ([`Tolerance::tie`]); `Err(message)` for the first that is not.
pub fn compare_labels(
    case: &Path,
    roles: &[u64],
    labels: &[u8],
    tie: f64,
) -> Result<(usize, usize), String> {
    let want = read_npy(&case.join("blocks/13_labels.npy"));
    let logits = read_npy(&case.join("blocks/09_occupancy_logits.npy"));
    let cost = read_npy(&case.join("blocks/11_cost.npy"));
    let p = read_npy(&case.join("blocks/12_oca.npy"));
    let novel: Vec<usize> =
        roles.iter().enumerate().filter(|(_, &r)| r == 0).map(|(i, _)| i).collect();
    let score = Array {
        shape: cost.shape.clone(),
        dtype: cost.dtype.clone(),
        data: cost.data.iter().zip(&p.data).map(|(a, b)| a + b).collect(),
    };
    if labels.len() != want.data.len() {
        return Err(format!("{} labels, the reference has {}", labels.len(), want.data.len()));
    }
    let (mut differ, mut ties) = (0, 0);
    for (i, &got) in labels.iter().enumerate() {
        if f64::from(got) == want.data[i] {
            continue;
        }
        differ += 1;
        let (ix, iy, iz) = (i / 512, (i / 8) % 64, i % 8);
        let half = ((ix / 2) * 32 + iy / 2) * 4 + iz / 2;
        if gap(&logits, i, &[0, 1, 2, 3, 4]) < tie || gap(&score, half, &novel) < tie {
            ties += 1;
        } else {
            return Err(format!(
                "voxel {i}: label {got}, reference {}, not a near tie (gap < {tie})",
                want.data[i]
            ));
        }
    }
    Ok((differ, ties))
}

/// The roles of a case's vocabulary (0 novel, 1..3 base).
pub fn case_roles(case: &Path) -> Vec<u64> {
    manifest(case)["vocab"]["roles"]
        .as_array()
        .map(|a| a.iter().filter_map(Value::as_u64).collect())
        .unwrap_or_default()
}

/// The repository's root folder.
pub fn repo_dir() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).parent().expect("repository root").to_path_buf()
}

/// A QEMU board the firmware suites run on.
pub struct Board {
    /// The core, for messages.
    pub name: &'static str,
    /// QEMU's `-machine`.
    pub machine: &'static str,
    /// The Rust target the firmware is built for.
    pub target: &'static str,
}

/// The two boards: the Cortex-M7 (`mps2-an500`) and the Cortex-M55 (`mps3-an547`).
pub const BOARDS: [Board; 2] = [
    Board { name: "Cortex-M7", machine: "mps2-an500", target: "thumbv7em-none-eabihf" },
    Board { name: "Cortex-M55", machine: "mps3-an547", target: "thumbv8m.main-none-eabihf" },
];

/// One line of the malformed-input corpus' manifest (`tests/malformed/MANIFEST.tsv`).
#[derive(Debug, Clone)]
pub struct MalformedCase {
    /// The case's name (a file case's bytes are `<name>.bin`).
    pub name: String,
    /// `file`, or the valid blob the recipe edits.
    pub base: String,
    /// The recipe (`-` for none).
    pub ops: String,
    /// The parser the bytes go to.
    pub parser: String,
    /// The `o3n_core::Error` variant it must give, or `Ok`.
    pub expect: String,
    /// What the case is.
    pub why: String,
}

/// Every case of `tests/malformed/MANIFEST.tsv`, in its order (panics on a malformed line).
pub fn malformed_manifest() -> Vec<MalformedCase> {
    let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("malformed/MANIFEST.tsv");
    let text = fs::read_to_string(&path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    let mut lines = text.lines().filter(|l| !l.starts_with('#') && !l.is_empty());
    assert_eq!(lines.next(), Some("case\tbase\tops\tparser\texpect\twhy"), "manifest header");
    lines
        .map(|l| {
            let f: Vec<&str> = l.split('\t').collect();
            assert_eq!(f.len(), 6, "manifest line {l:?}: 6 tab-separated fields");
            MalformedCase {
                name: f[0].into(),
                base: f[1].into(),
                ops: f[2].into(),
                parser: f[3].into(),
                expect: f[4].into(),
                why: f[5].into(),
            }
        })
        .collect()
}
