//! Calibration tables: the host's f64 tables (`o3n_host::calib`) equal the reference's
//! (`tests/reference/o3n_ref/tables.py`) exactly on every golden case; the blob round-trips
//! through the core's `Calibration::parse`; the parser refuses corrupted blobs, each with its
//! own error.

use std::path::Path;

use o3n_core::blob::{checksum, Kind, ENTRY_BYTES, HEADER_BYTES, NAME_BYTES};
use o3n_core::{Calibration, Error, TINY};
use o3n_host::blob::Aligned;
use o3n_host::calib::{self, rad, CalibParams, Tables};
use o3n_tests::{case_dirs, manifest, read_npy};
use serde_json::Value;

fn numbers<const N: usize>(v: &Value, key: &str) -> [f64; N] {
    let a = v[key].as_array().unwrap_or_else(|| panic!("calibration: {key} is not a list"));
    assert_eq!(a.len(), N, "calibration: {key} needs {N} numbers");
    std::array::from_fn(|i| a[i].as_f64().unwrap_or_else(|| panic!("calibration: {key}[{i}]")))
}

fn number(v: &Value, key: &str) -> f64 {
    v[key].as_f64().unwrap_or_else(|| panic!("calibration: {key} is not a number"))
}

fn params_from_json(v: &Value) -> CalibParams {
    CalibParams {
        band_deg: numbers(v, "band_deg"),
        fov_deg: number(v, "fov_deg"),
        rotation_deg: numbers(v, "rotation_deg"),
        translation: numbers(v, "translation"),
        z_min: number(v, "z_min"),
        height: number(v, "height") as usize,
        width: number(v, "width") as usize,
    }
}

/// A case's `calibration.json`, as host parameters.
fn case_params(case: &Path) -> CalibParams {
    let path = case.join("calibration.json");
    let text = std::fs::read_to_string(&path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    let v: Value =
        serde_json::from_str(&text).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    params_from_json(&v)
}

fn case_name(case: &Path) -> String {
    case.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default()
}

/// Compare one computed table with the reference's `.npy`; a message on any difference.
fn compare(case: &Path, file: &str, dims: [usize; 3], got: &[f64]) -> Option<String> {
    let path = case.join("tables").join(format!("{file}.npy"));
    let want = read_npy(&path);
    if want.shape != dims {
        return Some(format!("{file}: reference shape {:?}, host {dims:?}", want.shape));
    }
    let bad: Vec<usize> = (0..got.len()).filter(|&i| got[i] != want.data[i]).collect();
    if bad.is_empty() {
        return None;
    }
    let show: Vec<String> = bad
        .iter()
        .take(5)
        .map(|&i| format!("#{i}: host {} ref {}", got[i], want.data[i]))
        .collect();
    Some(format!("{file}: {} of {} entries differ ({})", bad.len(), got.len(), show.join(", ")))
}

fn wide<T: Copy + Into<f64>>(v: &[T]) -> Vec<f64> {
    v.iter().map(|&x| x.into()).collect()
}

/// Every table of `t` against the case's fixtures; the list of differences.
fn mismatches(case: &Path, t: &Tables) -> Vec<String> {
    let checks: [(&str, [usize; 3], Vec<f64>); 10] = [
        ("flosp_cube_u", t.cube.dims, wide(&t.cube.u)),
        ("flosp_cube_v", t.cube.dims, wide(&t.cube.v)),
        ("flosp_cube_mask", t.cube.dims, wide(&t.cube.mask)),
        ("flosp_cyl_u", t.cyl.dims, wide(&t.cyl.u)),
        ("flosp_cyl_v", t.cyl.dims, wide(&t.cyl.v)),
        ("flosp_cyl_mask", t.cyl.dims, wide(&t.cyl.mask)),
        ("p2c_l2_cell", t.p2c_l2.dims, wide(&t.p2c_l2.cell)),
        ("p2c_l2_slot", t.p2c_l2.dims, wide(&t.p2c_l2.slot)),
        ("p2c_l3_cell", t.p2c_l3.dims, wide(&t.p2c_l3.cell)),
        ("p2c_l3_slot", t.p2c_l3.dims, wide(&t.p2c_l3.slot)),
    ];
    checks.iter().filter_map(|(file, dims, got)| compare(case, file, *dims, got)).collect()
}

#[test]
fn tables_equal_the_reference_exactly_on_every_case() {
    let cases = case_dirs();
    assert!(cases.len() >= 3, "only {} golden cases", cases.len());
    let mut failures = Vec::new();
    for case in &cases {
        let m = manifest(case);
        assert_eq!(m["tolerance"]["tables"]["class"], "exact", "{}", case.display());
        let params = case_params(case);
        assert_eq!(params_from_json(&m["calibration"]), params, "{}: manifest", case.display());
        let t = calib::tables(&params).unwrap_or_else(|e| panic!("{}: {e:#}", case.display()));
        for msg in mismatches(case, &t) {
            failures.push(format!("{}: {msg}", case_name(case)));
        }
    }
    assert!(failures.is_empty(), "tables differ from the reference:\n{}", failures.join("\n"));
}

#[test]
fn cases_cover_rotation_fov_translation_and_z_min() {
    let all: Vec<CalibParams> = case_dirs().iter().map(|c| case_params(c)).collect();
    assert!(all.contains(&CalibParams::default()), "no case has the default calibration");
    assert!(all.iter().any(|p| p.fov_deg < 360.0), "no case with a narrow field of view");
    assert!(all.iter().any(|p| p.rotation_deg.iter().all(|&a| a != 0.0)), "no case rotated");
    assert!(all.iter().any(|p| p.translation != [0.0; 3]), "no case translated");
    assert!(all.iter().any(|p| p.z_min != -1.2), "no case with another z range");
}

/// The rotation written out as `tables.py` (and docs/ARCHITECTURE.md) writes it.
fn reference_rotation([yaw, pitch, roll]: [f64; 3]) -> [[f64; 3]; 3] {
    let (yaw, pitch, roll) = (rad(yaw), rad(pitch), rad(roll));
    let (sr, cr) = (roll.sin(), roll.cos());
    let (sp, cp) = (pitch.sin(), pitch.cos());
    let (sy, cy) = (yaw.sin(), yaw.cos());
    [
        [cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
        [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
        [-sp, cp * sr, cp * cr],
    ]
}

#[test]
fn nalgebra_rotation_is_the_reference_formula_bit_for_bit() {
    let mut angles: Vec<[f64; 3]> =
        case_dirs().iter().map(|c| case_params(c).rotation_deg).collect();
    for yaw in [-180.0, -97.5, -15.0, 0.0, 33.3, 90.0, 179.0] {
        for pitch in [-45.0, -4.0, 0.0, 7.25, 60.0] {
            for roll in [-30.0, -3.0, 0.0, 2.5, 12.0] {
                angles.push([yaw, pitch, roll]);
            }
        }
    }
    for a in angles {
        let p = CalibParams { rotation_deg: a, ..CalibParams::default() };
        let got = p.rotation();
        let want = reference_rotation(a);
        for (i, row) in want.iter().enumerate() {
            for (j, w) in row.iter().enumerate() {
                let g = got.matrix()[(i, j)];
                assert_eq!(g.to_bits(), w.to_bits(), "angles {a:?}: R[{i}][{j}] {g:e} vs {w:e}");
            }
        }
    }
}

/// `bytes` in aligned memory, parsed by the core.
fn parse(bytes: &[u8]) -> Result<(), Error> {
    let a = Aligned::from_bytes(bytes);
    Calibration::parse(a.bytes(), &TINY).map(|_| ())
}

#[test]
fn the_blob_parses_back_to_the_computed_tables() {
    for case in case_dirs() {
        let params = case_params(&case);
        let t = calib::tables(&params).expect("tables");
        let bytes = calib::to_blob(&params).expect("blob");
        let a = Aligned::from_bytes(&bytes);
        let c = Calibration::parse(a.bytes(), &TINY)
            .unwrap_or_else(|e| panic!("{}: core refuses the blob: {e}", case.display()));
        let name = case.display();
        assert_eq!(c.params, &params.to_f32()[..], "{name}: params");
        assert_eq!(c.cube_u, &t.cube.u[..], "{name}: cube.u");
        assert_eq!(c.cube_v, &t.cube.v[..], "{name}: cube.v");
        assert_eq!(c.cube_mask, &t.cube.mask[..], "{name}: cube.mask");
        assert_eq!(c.cyl_u, &t.cyl.u[..], "{name}: cyl.u");
        assert_eq!(c.cyl_v, &t.cyl.v[..], "{name}: cyl.v");
        assert_eq!(c.cyl_mask, &t.cyl.mask[..], "{name}: cyl.mask");
        assert_eq!(c.p2c_l2_cell, &t.p2c_l2.cell[..], "{name}: p2c_l2.cell");
        assert_eq!(c.p2c_l2_slot, &t.p2c_l2.slot[..], "{name}: p2c_l2.slot");
        assert_eq!(c.p2c_l3_cell, &t.p2c_l3.cell[..], "{name}: p2c_l3.cell");
        assert_eq!(c.p2c_l3_slot, &t.p2c_l3.slot[..], "{name}: p2c_l3.slot");
    }
}

#[test]
fn default_blob_is_the_default_case() {
    let case = case_dirs()
        .into_iter()
        .find(|c| case_params(c) == CalibParams::default())
        .expect("a case with the default calibration");
    assert_eq!(
        calib::default_blob().expect("default blob"),
        calib::to_blob(&case_params(&case)).expect("blob")
    );
}

#[test]
fn the_cli_writes_the_blob_of_its_flags() {
    let dir = std::env::temp_dir().join(format!("o3n-calib-golden-{}", std::process::id()));
    std::fs::create_dir_all(&dir).expect("temp dir");
    let out = dir.join("b.o3c");
    let args = o3n_host::cmd::calib::Args {
        band: Some([-55.0, 35.0]),
        fov: Some(220.0),
        rotation: Some([15.0, 4.0, -3.0]),
        translation: Some([0.2, -0.1, 0.0]),
        z_min: None,
        out: out.clone(),
    };
    let params = args.params();
    o3n_host::cmd::calib::run(args).expect("o3n calib");
    let written = std::fs::read(&out).expect("written blob");
    assert_eq!(written, calib::to_blob(&params).expect("blob"));
    assert!(!dir.join(".b.o3c.part").exists(), "temporary file left behind");
    std::fs::remove_dir_all(&dir).ok();
    let b = case_dirs().into_iter().find(|c| case_params(c).fov_deg == 220.0).expect("case b");
    assert_eq!(params, case_params(&b));
}

#[test]
fn invalid_parameters_are_refused_with_a_message() {
    let d = CalibParams::default();
    let bad = [
        (CalibParams { band_deg: [-60.0, 100.0], ..d }, "band"),
        (CalibParams { band_deg: [-95.0, 30.0], ..d }, "band"),
        (CalibParams { band_deg: [30.0, 30.0], ..d }, "band"),
        (CalibParams { band_deg: [f64::NAN, 30.0], ..d }, "band"),
        (CalibParams { fov_deg: 0.0, ..d }, "field of view"),
        (CalibParams { fov_deg: 361.0, ..d }, "field of view"),
        (CalibParams { fov_deg: f64::INFINITY, ..d }, "field of view"),
        (CalibParams { rotation_deg: [0.0, f64::NAN, 0.0], ..d }, "rotation"),
        (CalibParams { translation: [0.0, 0.0, f64::INFINITY], ..d }, "translation"),
        (CalibParams { z_min: f64::NAN, ..d }, "z_min"),
        (CalibParams { width: 383, ..d }, "image size"),
        (CalibParams { height: 48, ..d }, "image size"),
    ];
    for (p, what) in bad {
        let e = calib::to_blob(&p).expect_err(&format!("{p:?} accepted"));
        assert!(format!("{e:#}").contains(what), "{p:?}: message {e:#} does not name {what}");
    }
    let edge = CalibParams { band_deg: [-90.0, 90.0], fov_deg: 360.0, ..d };
    assert!(calib::to_blob(&edge).is_ok());
    let narrow = CalibParams { fov_deg: 1e-3, ..d };
    assert!(calib::to_blob(&narrow).is_ok());
}

// Corruptions of a valid blob.

/// The default blob in aligned memory.
fn default_aligned() -> Aligned {
    Aligned::from_bytes(&calib::default_blob().expect("default blob"))
}

/// Byte offset of the data of tensor `name`.
fn data_offset(bytes: &[u8], name: &str) -> usize {
    let word = |at: usize| u32::from_le_bytes(bytes[at..at + 4].try_into().unwrap()) as usize;
    let count = word(16);
    for i in 0..count {
        let e = HEADER_BYTES + i * ENTRY_BYTES;
        let raw = &bytes[e..e + NAME_BYTES];
        let len = raw.iter().position(|&b| b == 0).unwrap_or(NAME_BYTES);
        if &raw[..len] == name.as_bytes() {
            return word(e + 56);
        }
    }
    panic!("no tensor {name} in the blob");
}

/// Store a new checksum so only the intended corruption remains.
fn fix_checksum(bytes: &mut [u8]) {
    let crc = checksum(bytes);
    bytes[28..32].copy_from_slice(&crc.to_le_bytes());
}

/// Overwrite the first element of tensor `name` with `value` (little-endian) and fix the
/// checksum.
fn patch(name: &str, value: &[u8]) -> Result<(), Error> {
    let mut a = default_aligned();
    let b = a.bytes_mut();
    let at = data_offset(b, name);
    b[at..at + value.len()].copy_from_slice(value);
    fix_checksum(b);
    Calibration::parse(a.bytes(), &TINY).map(|_| ())
}

#[test]
fn the_unpatched_default_blob_parses() {
    let a = default_aligned();
    assert!(Calibration::parse(a.bytes(), &TINY).is_ok());
    // Patching in a legal value keeps it valid: the corruption tests test only their change.
    assert_eq!(patch("p2c_l2.cell", &(-1i16).to_le_bytes()), Ok(()));
    assert_eq!(patch("cube.u", &383u16.to_le_bytes()), Ok(()));
}

#[test]
fn a_polar_cell_out_of_range_is_refused() {
    let cells = (TINY.cyl1[0] * TINY.cyl1[1]) as i16;
    assert_eq!(patch("p2c_l2.cell", &cells.to_le_bytes()), Err(Error::CalibrationIndexOutOfRange));
    assert_eq!(
        patch("p2c_l2.cell", &(-2i16).to_le_bytes()),
        Err(Error::CalibrationIndexOutOfRange)
    );
    let cells2 = (TINY.cyl2[0] * TINY.cyl2[1]) as i16;
    assert_eq!(patch("p2c_l3.cell", &cells2.to_le_bytes()), Err(Error::CalibrationIndexOutOfRange));
}

#[test]
fn a_height_slot_out_of_range_is_refused() {
    assert_eq!(patch("p2c_l2.slot", &[2]), Err(Error::CalibrationIndexOutOfRange));
    assert_eq!(patch("p2c_l3.slot", &[1]), Err(Error::CalibrationIndexOutOfRange));
}

#[test]
fn a_pixel_off_the_image_is_refused() {
    assert_eq!(patch("cube.u", &384u16.to_le_bytes()), Err(Error::CalibrationIndexOutOfRange));
    assert_eq!(patch("cyl.u", &384u16.to_le_bytes()), Err(Error::CalibrationIndexOutOfRange));
    assert_eq!(patch("cube.v", &96u16.to_le_bytes()), Err(Error::CalibrationIndexOutOfRange));
}

#[test]
fn a_mask_of_two_is_refused() {
    assert_eq!(patch("cube.mask", &[2]), Err(Error::CalibrationIndexOutOfRange));
    assert_eq!(patch("cyl.mask", &[2]), Err(Error::CalibrationIndexOutOfRange));
}

#[test]
fn a_wrong_image_size_is_refused() {
    let size = |h: u16, w: u16| [h.to_le_bytes(), w.to_le_bytes()].concat();
    assert_eq!(patch("image_size", &size(96, 383)), Err(Error::WrongImageSize));
    assert_eq!(patch("image_size", &size(48, 384)), Err(Error::WrongImageSize));
}

#[test]
fn a_truncated_blob_is_refused() {
    let bytes = calib::default_blob().expect("default blob");
    assert_eq!(parse(&bytes[..bytes.len() - 1]), Err(Error::Truncated));
    assert_eq!(parse(&bytes[..HEADER_BYTES + 7]), Err(Error::Truncated));
    assert_eq!(parse(&bytes[..HEADER_BYTES - 1]), Err(Error::Truncated));
    // Longer is fine (a flash partition).
    let mut longer = bytes.clone();
    longer.extend_from_slice(&[0xff; 64]);
    assert_eq!(parse(&longer), Ok(()));
}

#[test]
fn a_flipped_byte_is_a_bad_checksum() {
    let mut a = default_aligned();
    let b = a.bytes_mut();
    let at = data_offset(b, "cyl.v") + 100;
    b[at] ^= 0x01;
    assert_eq!(Calibration::parse(a.bytes(), &TINY).map(|_| ()), Err(Error::BadChecksum));
}

#[test]
fn a_weights_or_vocab_magic_is_refused() {
    for kind in [Kind::Weights, Kind::Vocab] {
        let mut a = default_aligned();
        let b = a.bytes_mut();
        b[..4].copy_from_slice(&kind.magic());
        fix_checksum(b);
        assert_eq!(
            Calibration::parse(a.bytes(), &TINY).map(|_| ()),
            Err(Error::BadMagic),
            "{kind:?}"
        );
    }
}
