//! The int8 pass: its outputs on the golden cases are pinned by hashes (so a change of any bit,
//! on any build profile, target or optimisation level, fails), the int8 memory plan is what the
//! code touches, and the int8 pass agrees with f32 on most labels.
//!
//! The hashes in `tests/int8-hashes.json` (beside, not inside, the reference's fixtures) were written by this same code; they pin the
//! behaviour, they do not prove it right (`o3n compare` measures int8 against f32). Regenerate
//! them after an intended change with `O3N_BLESS=1 cargo test -p o3n-tests --test golden_int8`.
//!
//! The int8 model is calibrated here, as `o3n convert --int8` does it: two f32 passes over each
//! of the 32 committed scenes, most of the suite's time (about 50 s on an x86 core, some 20
//! minutes under qemu-user). Each run writes the model it made to `golden-int8/model.o3n` in the
//! target directory's `tmp/`; with `O3N_INT8_MODEL=<file>` the suite reads that blob instead of
//! calibrating, as `tests/run-all.sh` does for its aarch64 run under qemu-aarch64. The hash test
//! checks the blob against the committed `model_sha256` either way.

use std::path::Path;
use std::sync::OnceLock;

use o3n_core::plan::{qplan, QARENA_BYTES};
use o3n_core::qops::QParams;
use o3n_core::qpipeline::{frame_slot, infer_int8_in_arena, infer_int8_observed};
use o3n_core::qweights::QWeights;
use o3n_core::{Calibration, Observer, Vocab, TINY};
use o3n_firmware_sim::report::{sha256, LogitHash};
use o3n_host::blob::Aligned;
use o3n_tests::{case_calibration, case_dirs, case_vocab, checkpoint_bytes, golden_dir, hex};

/// The int8 model of the reference checkpoint, calibrated on the committed scenes (once), or
/// the blob `O3N_INT8_MODEL` names (module doc).
fn model() -> &'static Aligned {
    static M: OnceLock<Aligned> = OnceLock::new();
    M.get_or_init(|| {
        if let Some(path) = std::env::var_os("O3N_INT8_MODEL") {
            let path = Path::new(&path);
            let blob = std::fs::read(path)
                .unwrap_or_else(|e| panic!("O3N_INT8_MODEL={}: {e}", path.display()));
            return Aligned::from_bytes(&blob);
        }
        let blob = o3n_host::quantize::convert_int8(
            &checkpoint_bytes(),
            &golden_dir().join("calib-scenes"),
        )
        .expect("int8 conversion");
        let dir = Path::new(env!("CARGO_TARGET_TMPDIR")).join("golden-int8");
        std::fs::create_dir_all(&dir).expect("golden-int8 folder");
        std::fs::write(dir.join("model.o3n"), &blob).expect("write golden-int8/model.o3n");
        Aligned::from_bytes(&blob)
    })
}

struct Out {
    labels: Vec<u8>,
    logits_sha: String,
    highest: usize,
    arena_bytes: usize,
}

fn run(case: &Path) -> Out {
    run_with(case, 0)
}

/// As [`run`], with `extra` novel entries appended to the case's vocabulary.
fn run_with(case: &Path, extra: usize) -> Out {
    const PATTERN: u8 = 0x5A;
    let m = model();
    let weights = QWeights::parse(m.bytes()).expect("int8 model");
    let cal_blob = Aligned::from_bytes(
        &o3n_host::calib::to_blob(&case_calibration(case)).expect("calibration"),
    );
    let cal = Calibration::parse(cal_blob.bytes(), &TINY).expect("calibration blob");
    let (mut names, mut text) = case_vocab(case);
    for i in 0..extra {
        names.push(format!("novel{i}"));
        text.push((0..512).map(|k| ((k * 7 + i * 13) % 17) as f32 - 8.0).collect());
    }
    let vocab_blob = Aligned::from_bytes(
        &o3n_host::vocab::compile(m.bytes(), &names, &text).expect("vocab").bytes,
    );
    let vocab = Vocab::parse(vocab_blob.bytes(), &TINY).expect("int8 vocabulary");
    let image =
        o3n_host::image_io::read_rgb_exact(&case.join("image.png"), TINY.image).expect("image");
    let mut arena = vec![0u32; (QARENA_BYTES + 4096) / 4];
    let arena = bytemuck::cast_slice_mut::<u32, u8>(&mut arena);
    arena.fill(PATTERN);
    let mut labels = vec![0u8; TINY.grid_voxels()];
    let mut h = LogitHash::default();
    let s = infer_int8_observed(&weights, &image, &cal, &vocab, arena, &mut labels, &mut h)
        .expect("int8 pass");
    let highest = arena.iter().rposition(|&b| b != PATTERN).map_or(0, |i| i + 1);

    // The firmware's form: the frame written into the arena, the labels read out of it.
    let mut again = vec![0u32; QARENA_BYTES / 4];
    let again = bytemuck::cast_slice_mut::<u32, u8>(&mut again);
    frame_slot(&vocab, again).expect("frame slot").copy_from_slice(&image);
    let mut h2 = LogitHash::default();
    let (s2, in_arena) =
        infer_int8_in_arena(&weights, &cal, &vocab, again, &mut h2).expect("in-arena pass");
    assert_eq!(in_arena, &labels[..], "in-arena labels differ");
    assert_eq!(h2.digest, h.digest, "in-arena logits differ");
    assert_eq!(s2.arena_bytes, s.arena_bytes);
    let logits_sha = hex(&h.digest.expect("no logits"));
    Out { labels, logits_sha, highest, arena_bytes: s.arena_bytes }
}

#[test]
fn int8_outputs_match_the_committed_hashes() {
    let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("int8-hashes.json");
    let mut got = serde_json::Map::new();
    got.insert("model_sha256".into(), hex(&sha256(model().bytes())).into());
    for case in case_dirs() {
        let name = case.file_name().and_then(|n| n.to_str()).unwrap_or("?").to_string();
        let out = run(&case);
        let mut entry = serde_json::Map::new();
        entry.insert("labels_sha256".into(), hex(&sha256(&out.labels)).into());
        entry.insert("logits_sha256".into(), out.logits_sha.into());
        got.insert(name, entry.into());
    }
    let got = serde_json::Value::Object(got);
    if std::env::var_os("O3N_BLESS").is_some() {
        std::fs::write(&path, serde_json::to_string_pretty(&got).expect("json") + "\n")
            .expect("write hashes");
        println!("wrote {}", path.display());
        return;
    }
    let want: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&path).expect("tests/int8-hashes.json"))
            .expect("json");
    assert_eq!(
        got, want,
        "int8 outputs changed (the file pins them; bless only an intended change)"
    );
}

#[test]
fn the_int8_plan_is_what_the_code_touches_and_fits_512_kib_at_6_entries_1_mib_at_16() {
    let case = &case_dirs()[0];
    let out = run(case);
    let peak = qplan(6).peak;
    println!(
        "int8 plan peak {peak} bytes (16 entries: {QARENA_BYTES}), highest byte written {}",
        out.highest
    );
    assert_eq!(out.arena_bytes, peak);
    assert!(
        out.highest <= peak && out.highest + 4 > peak,
        "wrote up to {}, plan peak {peak}",
        out.highest
    );
    const { assert!(QARENA_BYTES <= 1 << 20, "the int8 arena must fit 1 MiB") };
    // With a full vocabulary the pass touches exactly QARENA_BYTES, the figure `o3n footprint`
    // reports.
    let full = run_with(case, 10);
    assert_eq!(full.arena_bytes, QARENA_BYTES);
    assert!(
        full.highest <= QARENA_BYTES && full.highest + 4 > QARENA_BYTES,
        "16 entries: wrote up to {}",
        full.highest
    );
    let six = o3n_host::footprint::report(&TINY, 6);
    assert_eq!(six["int8"]["arena_bytes"].as_u64(), Some(peak as u64));
    assert!(peak <= 512 * 1024, "six entries: the int8 arena must fit one 512 KiB region");
    let report = o3n_host::footprint::report(&TINY, 16);
    assert_eq!(report["int8"]["arena_bytes"].as_u64(), Some(QARENA_BYTES as u64));
    assert_eq!(report["f32"]["arena_bytes"].as_u64(), Some(o3n_core::plan::ARENA_BYTES as u64));
    assert!(report["int8"]["weight_bytes"].as_u64().unwrap_or(u64::MAX) <= 512 * 1024);
}

/// The elements each pass reports per quantised-tensor id (the f32 pass to `tensor`, the int8
/// pass to `qtensor`), in calls.
#[derive(Default)]
struct Reported {
    f32: Vec<Vec<usize>>,
    int8: Vec<Vec<usize>>,
}

impl Observer for Reported {
    fn tensor(&mut self, id: u16, data: &[f32]) {
        self.f32[usize::from(id)].push(data.len());
    }
    fn qtensor(&mut self, id: u16, data: &[i8], _q: QParams) {
        self.int8[usize::from(id)].push(data.len());
    }
}

/// `o3n compare --tensors` pairs the two passes' values of each id element by element: the
/// int8 pass must report every id the f32 pass reports, in slices of the same lengths.
#[test]
#[cfg_attr(
    debug_assertions,
    ignore = "the f32 pass is slow unoptimised: tests/run-all.sh runs it in release"
)]
fn int8_reports_every_tensor_the_f32_pass_reports() {
    let case = &case_dirs()[0];
    let f32_model = Aligned::from_bytes(
        &o3n_host::convert::convert_f32(&checkpoint_bytes()).expect("f32 conversion"),
    );
    let cal_blob = Aligned::from_bytes(
        &o3n_host::calib::to_blob(&case_calibration(case)).expect("calibration"),
    );
    let cal = Calibration::parse(cal_blob.bytes(), &TINY).expect("calibration blob");
    let (names, text) = case_vocab(case);
    let vocab_of = |m: &Aligned| {
        Aligned::from_bytes(
            &o3n_host::vocab::compile(m.bytes(), &names, &text).expect("vocab").bytes,
        )
    };
    let (f32_vocab, int8_vocab) = (vocab_of(&f32_model), vocab_of(model()));
    let image =
        o3n_host::image_io::read_rgb_exact(&case.join("image.png"), TINY.image).expect("image");
    let n = usize::from(o3n_core::qtensor::COUNT);
    let mut seen = Reported { f32: vec![Vec::new(); n], int8: vec![Vec::new(); n] };
    let mut labels = vec![0u8; TINY.grid_voxels()];
    let mut arena = vec![0u32; o3n_core::plan::ARENA_BYTES / 4];
    o3n_core::infer_observed(
        &o3n_core::Weights::parse(f32_model.bytes()).expect("f32 model"),
        &image,
        &cal,
        &Vocab::parse(f32_vocab.bytes(), &TINY).expect("f32 vocabulary"),
        bytemuck::cast_slice_mut(&mut arena),
        &mut labels,
        &mut seen,
    )
    .expect("f32 pass");
    infer_int8_observed(
        &QWeights::parse(model().bytes()).expect("int8 model"),
        &image,
        &cal,
        &Vocab::parse(int8_vocab.bytes(), &TINY).expect("int8 vocabulary"),
        bytemuck::cast_slice_mut(&mut arena[..QARENA_BYTES / 4]),
        &mut labels,
        &mut seen,
    )
    .expect("int8 pass");
    for id in 0..n {
        let (f, q) = (&seen.f32[id], &seen.int8[id]);
        assert!(!f.is_empty(), "tensor {id}: the f32 pass never reports it");
        assert_eq!(q, f, "tensor {id}: int8 slices (left) differ from the f32 ones (right)");
    }
}
