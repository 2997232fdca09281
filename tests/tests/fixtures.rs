//! The committed fixtures are whole and consistent: every file a manifest lists exists with
//! its sha256, dtype and shape; block shapes follow the SPEC table; tables index in range;
//! every case names the tolerance its f32 runner reads. (These run without PyTorch;
//! `tests/reference/regen.sh --check` regenerates them.)

use o3n_tests::{case_dirs, case_tolerance, golden_dir, manifest, read_npy, sha256_hex, Tolerance};

/// The SPEC section-3 table for Nc vocabulary entries (mirrors tests/reference/o3n_ref/spec.py).
fn spec_shape(name: &str, nc: usize) -> Option<Vec<usize>> {
    Some(match name {
        "00_input" => vec![3, 96, 384],
        "01_encoder_1_2" => vec![16, 48, 192],
        "01_encoder_1_4" => vec![24, 24, 96],
        "01_encoder_1_8" => vec![32, 12, 48],
        "01_encoder_1_16" => vec![48, 6, 24],
        "02_decoder_1_2" => vec![16, 48, 192],
        "02_decoder_1_4" => vec![16, 24, 96],
        "02_decoder_1_8" => vec![16, 12, 48],
        "03_flosp_cube" | "08_unet" => vec![16, 32, 32, 4],
        "04_flosp_cylinder" | "05_psm_stage1" => vec![16, 32, 90],
        "06_psm_stage2" => vec![32, 16, 45],
        "07_voxelise_l2" => vec![32, 16, 16, 2],
        "07_voxelise_l3" => vec![64, 8, 8, 1],
        "09_occupancy_logits" => vec![5, 64, 64, 8],
        "10_distiller_hidden" => vec![32, 32, 32, 4],
        "11_cost" | "12_oca" => vec![nc, 32, 32, 4],
        "13_labels" => vec![64, 64, 8],
        _ => return None,
    })
}

#[test]
fn at_least_three_cases_and_one_full_trace() {
    let cases = case_dirs();
    assert!(cases.len() >= 3, "only {} golden cases", cases.len());
    let full = cases.iter().filter(|c| manifest(c)["trace"] == "full").count();
    assert!(full >= 1, "no case keeps a full trace");
}

#[test]
fn every_case_names_its_f32_tolerance_and_a_manifest_without_one_is_refused() {
    for case in case_dirs() {
        // Today every case is `close` at 1e-4, ties below 1e-4 (the `except` text's figure).
        let t = case_tolerance(&case).unwrap_or_else(|e| panic!("{e}"));
        assert_eq!(t, Tolerance { rtol: 1e-4, tie: 1e-4 }, "{}", case.display());
    }
    let dir = std::path::Path::new(env!("CARGO_TARGET_TMPDIR")).join("tolerance-missing");
    std::fs::create_dir_all(&dir).expect("temporary case folder");
    let write = |tolerance: &str| {
        let text = format!("{{\"tolerance\": {tolerance}}}");
        std::fs::write(dir.join("manifest.json"), text).expect("manifest");
        case_tolerance(&dir).expect_err("a tolerance without its figure")
    };
    let e = write(r#"{"float32": {"class": "close"}, "uint8": {"near_tie_gap": 1e-4}}"#);
    assert!(e.contains("manifest.json: no tolerance.float32.rtol_of_max_abs"), "{e}");
    let e = write(r#"{"float32": {"class": "close", "rtol_of_max_abs": 1e-4}, "uint8": {}}"#);
    assert!(e.contains("manifest.json: no tolerance.uint8.near_tie_gap"), "{e}");
    let e = write(r#"{"float32": {"class": "exact"}, "uint8": {"near_tie_gap": 1e-4}}"#);
    assert!(e.contains("tolerance.float32.class is \"exact\""), "{e}");
}

#[test]
fn every_listed_file_matches_its_hash_dtype_and_shape() {
    let mut checked = 0;
    for case in case_dirs() {
        let m = manifest(&case);
        let files = m["files"].as_object().expect("manifest without files");
        for (rel, meta) in files {
            let path = case.join(rel);
            assert_eq!(
                sha256_hex(&path),
                meta["sha256"].as_str().unwrap_or_default(),
                "{}: sha256 differs from the manifest",
                path.display()
            );
            if rel.ends_with(".npy") {
                let a = read_npy(&path);
                let shape: Vec<usize> = meta["shape"]
                    .as_array()
                    .expect("shape")
                    .iter()
                    .map(|d| d.as_u64().expect("dim") as usize)
                    .collect();
                assert_eq!(a.shape, shape, "{}", path.display());
                assert!(a.data.iter().all(|x| x.is_finite()), "{}: non-finite", path.display());
            }
            checked += 1;
        }
        let ckpt = case.join(m["checkpoint"]["file"].as_str().expect("checkpoint file"));
        assert_eq!(sha256_hex(&ckpt), m["checkpoint"]["sha256"].as_str().unwrap_or_default());
    }
    assert!(checked > 30, "only {checked} files checked");
}

#[test]
fn block_shapes_follow_the_spec_table() {
    for case in case_dirs() {
        let m = manifest(&case);
        let nc = m["vocab"]["names"].as_array().expect("names").len();
        let mut blocks = 0;
        for entry in std::fs::read_dir(case.join("blocks")).expect("blocks/") {
            let path = entry.expect("entry").path();
            let name = path.file_stem().and_then(|s| s.to_str()).expect("name").to_string();
            let want = spec_shape(&name, nc)
                .unwrap_or_else(|| panic!("{}: not a row of the SPEC table", path.display()));
            assert_eq!(read_npy(&path).shape, want, "{}", path.display());
            blocks += 1;
        }
        let expect = if m["trace"] == "full" { 20 } else { 7 };
        assert_eq!(blocks, expect, "{}: {blocks} block files", case.display());
    }
}

#[test]
fn tables_index_inside_their_grids() {
    for case in case_dirs() {
        let t = |n: &str| read_npy(&case.join("tables").join(format!("{n}.npy")));
        for grid in ["cube", "cyl"] {
            let (u, v, m) = (
                t(&format!("flosp_{grid}_u")),
                t(&format!("flosp_{grid}_v")),
                t(&format!("flosp_{grid}_mask")),
            );
            for i in 0..m.data.len() {
                assert!(m.data[i] == 0.0 || m.data[i] == 1.0);
                assert!((0.0..384.0).contains(&u.data[i]) && (0.0..96.0).contains(&v.data[i]));
            }
            let in_view = m.data.iter().filter(|&&x| x == 1.0).count();
            assert!(in_view > m.data.len() / 3, "{}: {grid} mostly out of view", case.display());
        }
        for (lvl, cells) in [("l2", 32 * 90), ("l3", 16 * 45)] {
            let c = t(&format!("p2c_{lvl}_cell"));
            assert!(c.data.iter().all(|&x| x >= -1.0 && x < cells as f64));
        }
    }
}

#[test]
fn labels_are_vocabulary_ids_or_the_two_codes() {
    for case in case_dirs() {
        let m = manifest(&case);
        let nc = m["vocab"]["names"].as_array().expect("names").len() as f64;
        let l = read_npy(&case.join("blocks/13_labels.npy"));
        assert!(l.data.iter().all(|&x| x < nc || x == 254.0 || x == 255.0));
        // A random network still labels several classes: the fixture exercises the merge.
        let distinct = (0..=255u8).filter(|&k| l.data.contains(&f64::from(k))).count();
        assert!(distinct >= 4, "{}: only {distinct} label values", case.display());
    }
}

#[test]
fn nma_case_closed_form_matches_the_walk() {
    let dir = golden_dir().join("nma");
    let a = read_npy(&dir.join("aligned.npy"));
    let b = read_npy(&dir.join("iterated.npy"));
    assert_eq!(a.shape, vec![6, 512]);
    let gap = a.data.iter().zip(&b.data).map(|(x, y)| (x - y).abs()).fold(0.0, f64::max);
    assert!(gap < 1e-6, "closed form and iteration differ by {gap}");
}
