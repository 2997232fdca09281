//! The vocabulary compiler against the reference: NMA (closed form and walk) against
//! `tests/golden/nma/`, every case's aligned text, the folded cosine of SPEC section 6 against
//! the reference's explicit 512-d cost, and the refusals.

use std::path::{Path, PathBuf};

use o3n_core::{Role, Vocab, TINY};
use o3n_host::blob::Aligned;
use o3n_host::nma::{self, DMatrix, NmaError, Params};
use o3n_host::vocab::{self, VocabError};
use o3n_tests::{case_dirs, golden_dir, manifest, read_npy, Array};

/// An `.npy` of rank 2 as an f64 matrix.
fn matrix(a: &Array) -> DMatrix<f64> {
    assert_eq!(a.shape.len(), 2, "expected a matrix, got shape {:?}", a.shape);
    DMatrix::from_row_slice(a.shape[0], a.shape[1], &a.data)
}

/// The checkpoint a case (or the NMA fixture) was made with.
fn checkpoint_of(case: &Path) -> PathBuf {
    let m = manifest(case);
    let rel = m["checkpoint"]["file"].as_str().expect("manifest without checkpoint.file");
    case.join(rel)
}

/// A model blob holding the host tensors of `checkpoint`, in aligned memory.
fn model_blob(checkpoint: &Path) -> Aligned {
    let bytes =
        std::fs::read(checkpoint).unwrap_or_else(|e| panic!("{}: {e}", checkpoint.display()));
    Aligned::from_bytes(&o3n_host::convert::convert_f32(&bytes).expect("host model blob"))
}

fn default_model() -> Aligned {
    model_blob(&golden_dir().join("checkpoints/seed-7.safetensors"))
}

/// A case's names and text rows (f32).
fn case_vocab(case: &Path) -> (Vec<String>, Vec<Vec<f32>>) {
    let names: Vec<String> = std::fs::read_to_string(case.join("vocab/names.txt"))
        .expect("names.txt")
        .lines()
        .filter(|l| !l.is_empty())
        .map(str::to_string)
        .collect();
    let t = read_npy(&case.join("vocab/text.npy"));
    assert_eq!(t.dtype, "<f4");
    let rows = t.data.chunks(t.shape[1]).map(|r| r.iter().map(|&x| x as f32).collect()).collect();
    (names, rows)
}

fn max_abs_diff(a: &DMatrix<f64>, b: &DMatrix<f64>) -> f64 {
    assert_eq!(a.shape(), b.shape());
    (a - b).amax()
}

fn nma_fixture() -> (DMatrix<f64>, DMatrix<f64>, serde_json::Value) {
    let dir = golden_dir().join("nma");
    let m: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("manifest.json")).unwrap()).unwrap();
    (matrix(&read_npy(&dir.join("text.npy"))), matrix(&read_npy(&dir.join("prototypes.npy"))), m)
}

fn manifest_f64s(m: &serde_json::Value, key: &str) -> Vec<f64> {
    m[key]
        .as_array()
        .unwrap_or_else(|| panic!("{key}"))
        .iter()
        .map(|v| v.as_f64().unwrap())
        .collect()
}

// (a) NMA against tests/golden/nma.

#[test]
fn nma_closed_form_matches_reference() {
    let (t, p, m) = nma_fixture();
    let params =
        Params { beta: m["beta"].as_f64().unwrap(), lambda: m["lambda"].as_f64().unwrap() };
    assert_eq!(params, Params::default(), "the fixture uses the SPEC's constants");
    let aligned = matrix(&read_npy(&golden_dir().join("nma/aligned.npy")));
    let ours = nma::closed_form(&t, &p, params).unwrap();
    let d = max_abs_diff(&ours, &aligned);
    println!("NMA closed form vs aligned.npy: max |diff| = {d:.3e}");
    assert!(d <= 1e-9, "closed form differs from the reference by {d:e}");
    let rho = nma::spectral_radius(&t, &p, params).unwrap();
    let want = m["spectral_radius"].as_f64().unwrap();
    println!("spectral radius {rho} (reference {want})");
    assert!((rho - want).abs() <= 1e-12);
}

#[test]
fn nma_walk_matches_reference_iteration_and_closed_form() {
    let (t, p, _) = nma_fixture();
    let iterated = matrix(&read_npy(&golden_dir().join("nma/iterated.npy")));
    let closed = nma::closed_form(&t, &p, Params::default()).unwrap();
    let walk = nma::iterate(&t, &p, Params::default(), 200).unwrap();
    let d_closed_ref = max_abs_diff(&closed, &iterated);
    let d_walk_ref = max_abs_diff(&walk, &iterated);
    let d_walk_closed = max_abs_diff(&walk, &closed);
    println!(
        "closed vs iterated.npy {d_closed_ref:.3e}; walk vs iterated.npy {d_walk_ref:.3e}; \
         walk vs closed {d_walk_closed:.3e}"
    );
    assert!(d_closed_ref <= 1e-6);
    assert!(d_walk_ref <= 1e-6);
    assert!(d_walk_closed <= 1e-6);
}

#[test]
fn nma_cosines_match_manifest() {
    let (t, p, m) = nma_fixture();
    let aligned = nma::closed_form(&t, &p, Params::default()).unwrap();
    let before = nma::row_cosines(&t, &p);
    let after = nma::row_cosines(&aligned, &p);
    for (ours, key) in
        [(&before, "cos_text_prototype_before"), (&after, "cos_text_prototype_after")]
    {
        let want = manifest_f64s(&m, key);
        assert_eq!(ours.len(), want.len());
        for (a, b) in ours.iter().zip(&want) {
            assert!((a - b).abs() <= 1e-9, "{key}: {a} vs {b}");
        }
    }
    // The compiler's report measures the same cosines (the fixture's texts are the default
    // vocabulary's: the six prototype classes, in prototype order).
    let names: Vec<String> =
        m["names"].as_array().unwrap().iter().map(|v| v.as_str().unwrap().to_string()).collect();
    assert_eq!(names, vocab::PROTOTYPE_ROWS);
    let rows: Vec<Vec<f32>> = t.row_iter().map(|r| r.iter().map(|&x| x as f32).collect()).collect();
    let model = default_model();
    let c = vocab::compile(model.bytes(), &names, &rows).unwrap();
    for (i, e) in c.entries.iter().enumerate() {
        assert!(e.own_class && e.prototype == i, "{e:?}");
        assert!((e.cos_before - before[i]).abs() <= 1e-9 && (e.cos_after - after[i]).abs() <= 1e-9);
    }
}

// (b) every case's aligned text.

#[test]
fn compiled_aligned_text_matches_every_case() {
    let cases = case_dirs();
    assert!(!cases.is_empty());
    for case in cases {
        let (names, rows) = case_vocab(&case);
        let model = model_blob(&checkpoint_of(&case));
        let c = vocab::compile(model.bytes(), &names, &rows)
            .unwrap_or_else(|e| panic!("{}: {e}", case.display()));
        let want = matrix(&read_npy(&case.join("vocab/aligned.npy")));
        assert_eq!(c.aligned.shape(), want.shape());
        let d = max_abs_diff(&c.aligned, &want);
        // aligned.npy is the f64 result rounded to f32: each element within half an f32 ulp
        // (6e-8 relative); allow 1e-6 relative.
        let rel = c
            .aligned
            .iter()
            .zip(want.iter())
            .map(|(a, b)| (a - b).abs() / b.abs().max(f64::MIN_POSITIVE))
            .fold(0.0, f64::max);
        println!(
            "{}: T~ max |diff| = {d:.3e}, max relative {rel:.3e}; {}",
            case.file_name().unwrap().to_string_lossy(),
            c.entries
                .iter()
                .map(|e| format!("{} {:.4}->{:.4}", e.name, e.cos_before, e.cos_after))
                .collect::<Vec<_>>()
                .join(", ")
        );
        assert!(rel <= 1e-6, "{}: T~ differs by {rel:e} relative", case.display());

        // The blob is what the core reads, with the manifest's names and roles.
        let blob = Aligned::from_bytes(&c.bytes);
        let v = Vocab::parse(blob.bytes(), &TINY).expect("core refuses the blob");
        let roles = manifest(&case)["vocab"]["roles"].clone();
        for (i, name) in names.iter().enumerate() {
            assert_eq!(v.name(i), name);
            let want = roles[i].as_u64().unwrap() as u8;
            let got = match v.role(i) {
                Role::Novel => 0,
                Role::Base(k) => k,
            };
            assert_eq!(got, want, "{}: role of {name}", case.display());
        }
        assert_eq!(v.model_checksum, c.model_checksum);
        let header = u32::from_le_bytes(model.bytes()[28..32].try_into().unwrap());
        assert_eq!(v.model_checksum, header);
    }
}

// (c) the folded cosine against the reference's explicit 512-d cost.

/// SPEC section 6 in f32, as the core computes it.
fn folded_cosine(v: &Vocab<'_>, h: &[f32], l: usize) -> f32 {
    let n = h.len();
    let m = &v.m[l * n..(l + 1) * n];
    let dot = h.iter().zip(m).map(|(a, b)| a * b).sum::<f32>() + v.t_b[l];
    let mut quad = 0.0f32;
    for i in 0..n {
        let row = &v.gram[i * n..(i + 1) * n];
        quad += h[i] * row.iter().zip(h).map(|(a, b)| a * b).sum::<f32>();
    }
    let gh = v.g.iter().zip(h).map(|(a, b)| a * b).sum::<f32>();
    let vv = (quad + 2.0 * gh + v.b_sq).max(0.0);
    dot / (vv.sqrt().max(1e-8) * v.t_norm[l].max(1e-8))
}

#[test]
fn folded_cosine_matches_reference_cost() {
    for case in case_dirs() {
        let (names, rows) = case_vocab(&case);
        let model = model_blob(&checkpoint_of(&case));
        let c = vocab::compile(model.bytes(), &names, &rows).unwrap();
        let blob = Aligned::from_bytes(&c.bytes);
        let v = Vocab::parse(blob.bytes(), &TINY).unwrap();
        let hid = read_npy(&case.join("blocks/10_distiller_hidden.npy"));
        let cost = read_npy(&case.join("blocks/11_cost.npy"));
        let ch = TINY.dist_hidden;
        assert_eq!(hid.shape[0], ch);
        let voxels: usize = hid.shape[1..].iter().product();
        assert_eq!(cost.shape[0], names.len());
        assert_eq!(cost.shape[1..], hid.shape[1..]);
        let (mut max_diff, mut max_ref) = (0.0f64, 0.0f64);
        let mut h = vec![0.0f32; ch];
        for s in 0..voxels {
            for (i, x) in h.iter_mut().enumerate() {
                *x = hid.data[i * voxels + s] as f32;
            }
            for l in 0..names.len() {
                let ours = f64::from(folded_cosine(&v, &h, l));
                let want = cost.data[l * voxels + s];
                max_diff = max_diff.max((ours - want).abs());
                max_ref = max_ref.max(want.abs());
            }
        }
        println!(
            "{}: folded cosine vs 11_cost.npy: max |diff| = {max_diff:.3e}, max |ref| = {max_ref:.4}, \
             ratio {:.3e}",
            case.file_name().unwrap().to_string_lossy(),
            max_diff / max_ref
        );
        assert!(
            max_diff <= 1e-4 * max_ref,
            "{}: folded cosine off by {max_diff:e}",
            case.display()
        );
    }
}

// (d) refusals.

fn default_names_rows() -> (Vec<String>, Vec<Vec<f32>>) {
    case_vocab(&golden_dir().join("cases/a-default"))
}

#[test]
fn refuses_seventeen_entries() {
    let (_, rows) = default_names_rows();
    let names: Vec<String> = (0..17).map(|i| format!("class {i}")).collect();
    let rows: Vec<Vec<f32>> = (0..17).map(|i| rows[i % rows.len()].clone()).collect();
    let model = default_model();
    let e = vocab::compile(model.bytes(), &names, &rows).unwrap_err();
    println!("{e}");
    assert_eq!(e, VocabError::Count(17));
    assert!(e.to_string().contains("17 entries"), "{e}");
    // Sixteen is fine.
    assert!(vocab::compile(model.bytes(), &names[..16], &rows[..16]).is_ok());
}

#[test]
fn refuses_duplicate_names() {
    let (mut names, rows) = default_names_rows();
    names[3] = names[0].clone();
    let e = vocab::compile(default_model().bytes(), &names, &rows).unwrap_err();
    println!("{e}");
    assert!(matches!(e, VocabError::DuplicateName(ref n) if n == "vehicle"), "{e:?}");
    assert!(e.to_string().contains("duplicate") && e.to_string().contains("vehicle"), "{e}");
}

#[test]
fn refuses_nan_in_text() {
    let (names, mut rows) = default_names_rows();
    rows[2][100] = f32::NAN;
    let e = vocab::compile(default_model().bytes(), &names, &rows).unwrap_err();
    println!("{e}");
    assert!(matches!(e, VocabError::NonFinite { element: 100, .. }), "{e:?}");
    assert!(e.to_string().contains("NaN") && e.to_string().contains("road"), "{e}");
}

#[test]
fn refuses_wrong_dimension() {
    let (names, mut rows) = default_names_rows();
    rows[1].truncate(511);
    let e = vocab::compile(default_model().bytes(), &names, &rows).unwrap_err();
    println!("{e}");
    assert!(matches!(e, VocabError::Dimension { got: 511, want: 512, .. }), "{e:?}");
    assert!(e.to_string().contains("dimension 511"), "{e}");
}

#[test]
fn refuses_divergent_nma() {
    // Sixteen identical texts against the six prototypes with lambda 10: the radius of
    // beta^2 A is 0.01 * 100 * 16 * |cos(t, P0)|^2, far above 1.
    let (_, p, _) = nma_fixture();
    let t = DMatrix::from_fn(16, p.ncols(), |_, j| p[(0, j)]);
    let params = Params { beta: 0.1, lambda: 10.0 };
    let rho = nma::spectral_radius(&t, &p, params).unwrap();
    assert!(rho >= 1.0, "radius {rho}");
    let e = nma::closed_form(&t, &p, params).unwrap_err();
    println!("{e}");
    assert!(matches!(e, NmaError::Diverges { radius } if (radius - rho).abs() < 1e-12));
    assert!(e.to_string().contains("diverges"), "{e}");
    // The SPEC's constants converge on the same texts (the radius is at most
    // beta^2 Nt Np = 0.96 for 16 entries and 6 prototypes).
    assert!(nma::closed_form(&t, &p, Params::default()).is_ok());

    // The compiler refuses with the same cause.
    let names: Vec<String> = (0..16).map(|i| format!("copy {i}")).collect();
    let rows: Vec<Vec<f32>> =
        (0..16).map(|_| p.row(0).iter().map(|&x| x as f32).collect()).collect();
    let e = vocab::compile_with(default_model().bytes(), &names, &rows, params).unwrap_err();
    println!("{e}");
    assert!(matches!(e, VocabError::Nma(NmaError::Diverges { .. })), "{e:?}");
    assert!(e.to_string().contains("diverges"), "{e}");
}
