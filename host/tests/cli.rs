//! The `o3n` binary end to end (`std::process::Command` on `CARGO_BIN_EXE_o3n`): the demo on a
//! fresh folder, `run` on one image and on a folder, `eval` against the reference's own labels,
//! `run` and `eval` of an int8 model against the core's int8 pass called here, `--help`
//! everywhere, and every refusal as one line that leaves no output behind.

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

use o3n_core::blob::{checksum, Kind, Precision, ENTRY_BYTES, HEADER_BYTES};
use o3n_core::qweights::QWeights;
use o3n_core::{Calibration, Vocab, TINY};
use o3n_host::blob::{Aligned, BlobWriter};
use o3n_host::eval::{pct, quadocc_map, Confusion};

const EXE: &str = env!("CARGO_BIN_EXE_o3n");

fn golden() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../tests/golden")
}

fn case(name: &str) -> PathBuf {
    golden().join("cases").join(name)
}

/// The demo's bundle: the trained model's int8 blob and the held-out samples.
fn bundle() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("demo")
}

fn sample(name: &str) -> PathBuf {
    bundle().join("samples").join(name)
}

/// A fresh scratch folder of this test.
fn scratch(tag: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("o3n-cli-{tag}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

fn o3n(dir: &Path, args: &[&str]) -> Output {
    Command::new(EXE).args(args).current_dir(dir).output().expect("o3n runs")
}

fn stdout(o: &Output) -> String {
    String::from_utf8_lossy(&o.stdout).into_owned()
}

fn stderr(o: &Output) -> String {
    String::from_utf8_lossy(&o.stderr).into_owned()
}

/// Exit 0, or fail the test with what the command said.
fn ok(o: Output) -> Output {
    assert!(o.status.success(), "o3n failed: {}{}", stdout(&o), stderr(&o));
    o
}

/// A non-zero exit with exactly one line on stderr, `o3n: error: ...`, containing `want`.
fn refused(o: &Output, want: &str) {
    let e = stderr(o);
    assert!(!o.status.success(), "expected a refusal, got success: {}", stdout(o));
    assert_eq!(e.lines().count(), 1, "not one line: {e:?}");
    assert!(e.starts_with("o3n: error: "), "{e:?}");
    assert!(e.contains(want), "{e:?} lacks {want:?}");
    assert!(!e.contains("panicked") && !e.contains("RUST_BACKTRACE"), "{e:?}");
}

/// `model.o3n` and `vocab.o3v` (the six QuadOcc names of case a-default) in `dir`, made with
/// `o3n convert` and `o3n vocab`.
fn blobs(dir: &Path) -> (PathBuf, PathBuf) {
    let ckpt = golden().join("checkpoints/seed-7.safetensors");
    ok(o3n(dir, &["convert", "--checkpoint", ckpt.to_str().unwrap(), "--out", "model.o3n"]));
    let texts = case("a-default").join("vocab/text.npy");
    ok(o3n(
        dir,
        &[
            "vocab",
            "--model",
            "model.o3n",
            "--texts",
            texts.to_str().unwrap(),
            "--out",
            "vocab.o3v",
        ],
    ));
    (dir.join("model.o3n"), dir.join("vocab.o3v"))
}

fn read_u8(path: &Path) -> (Vec<u64>, Vec<u8>) {
    let bytes = std::fs::read(path).unwrap();
    let npy = npyz::NpyFile::new(&bytes[..]).unwrap();
    let shape = npy.shape().to_vec();
    (shape, npy.into_vec::<u8>().unwrap())
}

fn read_f32(path: &Path) -> (Vec<u64>, Vec<f32>) {
    let bytes = std::fs::read(path).unwrap();
    let npy = npyz::NpyFile::new(&bytes[..]).unwrap();
    let shape = npy.shape().to_vec();
    (shape, npy.into_vec::<f32>().unwrap())
}

/// Check one output folder of `run` or `demo`: every file, its shape, and that the pictures and
/// the point cloud agree with the labels.
fn check_outputs(dir: &Path) -> Vec<u8> {
    for f in ["labels.npy", "scores.npy", "bev.png", "overlay.png", "occupancy.ply"] {
        assert!(dir.join(f).is_file(), "{} missing", dir.join(f).display());
    }
    let (shape, labels) = read_u8(&dir.join("labels.npy"));
    assert_eq!(shape, [64, 64, 8]);
    assert!(labels.iter().all(|&l| !(6..254).contains(&l)));
    let (shape, scores) = read_f32(&dir.join("scores.npy"));
    assert_eq!(shape, [64, 64, 8]);
    // The probability of the chosen class of 5 is at least 1/5.
    assert!(scores.iter().all(|&s| (0.2 - 1e-6..=1.0 + 1e-6).contains(&s)));
    let bev = image::open(dir.join("bev.png")).unwrap();
    assert!(bev.width() >= 512 && bev.height() >= 512);
    let overlay = image::open(dir.join("overlay.png")).unwrap();
    assert_eq!(overlay.width(), 384 * 3);
    let ply = std::fs::read_to_string(dir.join("occupancy.ply")).unwrap();
    let occupied = labels.iter().filter(|&&l| l != 255).count();
    assert!(ply.starts_with("ply\nformat ascii 1.0\n"));
    assert!(ply.contains(&format!("element vertex {occupied}\n")));
    let body = ply.split("end_header\n").nth(1).unwrap();
    assert_eq!(body.lines().count(), occupied);
    labels
}

#[test]
fn every_subcommand_has_help() {
    let dir = scratch("help");
    for sub in ["convert", "vocab", "calib", "run", "eval", "trace", "compare", "footprint", "demo"]
    {
        let o = ok(o3n(&dir, &[sub, "--help"]));
        assert!(stdout(&o).contains(&format!("Usage: o3n {sub}")), "{sub}: {}", stdout(&o));
    }
    let run = stdout(&ok(o3n(&dir, &["run", "--help"])));
    assert!(run.contains("aspect 4:1") && run.contains("aspect 2:1") && run.contains("Triangle"));
    let eval = stdout(&ok(o3n(&dir, &["eval", "--help"])));
    assert!(eval.contains("DIR/<frame>/image.png") && eval.contains("labels.npy"));
    let top = stdout(&ok(o3n(&dir, &["--help"])));
    for sub in ["run", "eval", "demo"] {
        assert!(top.contains(sub));
    }
    // A usage error is one line too.
    refused(&o3n(&dir, &["run", "--model", "m"]), "required arguments");
    refused(&o3n(&dir, &["runn"]), "unrecognized subcommand");
    std::fs::remove_dir_all(dir).ok();
}

/// The bundled samples, by name.
fn samples() -> Vec<String> {
    let mut v: Vec<String> = std::fs::read_dir(bundle().join("samples"))
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .collect();
    v.sort();
    v
}

#[test]
fn demo_on_a_fresh_folder_runs_the_int8_model_and_scores_every_sample() {
    let dir = scratch("demo");
    let o = ok(o3n(&dir, &["demo"]));
    let text = stdout(&o);
    assert!(text.contains("05_psm_stage1") && text.contains("arena:"), "{text}");
    assert!(text.contains("the int8 pass") && text.contains("QARENA_BYTES"), "{text}");
    let names = samples();
    assert_eq!(names.len(), 8);
    let out = dir.join("o3n-demo");
    for sample in &names {
        // Its run line and its row of the IoU table.
        assert_eq!(text.lines().filter(|l| l.contains(sample.as_str())).count(), 2, "{text}");
        check_outputs(&out.join(sample));
        // The ground truth's map, drawn as the prediction's (the legend's width follows its
        // counts).
        let truth = image::open(out.join(sample).join("truth.png")).unwrap();
        let bev = image::open(out.join(sample).join("bev.png")).unwrap();
        assert!(truth.height() == bev.height() && truth.width() >= 512);
        assert!(truth.to_rgb8() != bev.to_rgb8());
    }
    assert!(!dir.join(".o3n-demo.part").exists());
    // The blobs it leaves are the int8 model and vocabulary, and `o3n eval` with them on a
    // sample gives the demo's row of that sample (one sample: each pass costs seconds in a
    // debug build).
    assert!(out.join("model.o3n").is_file() && out.join("vocab.o3v").is_file());
    let name = "900005-night";
    // Its table row (its run line, before, starts with its name too).
    let demo_row = text.lines().rev().find(|l| l.trim_start().starts_with(name)).unwrap();
    let demo_row: Vec<&str> = demo_row.split_whitespace().collect();
    let data = dir.join("data");
    std::fs::create_dir_all(data.join(name)).unwrap();
    for f in ["image.png", "labels.npy"] {
        std::fs::copy(sample(name).join(f), data.join(name).join(f)).unwrap();
    }
    let (m, v) = (out.join("model.o3n"), out.join("vocab.o3v"));
    let eval = stdout(&ok(o3n(
        &dir,
        &["eval", "--model", m.to_str().unwrap(), "--vocab", v.to_str().unwrap(), "--data", "data"],
    )));
    let row = eval.lines().find(|l| l.starts_with("| o3n-tiny int8")).expect("int8 row");
    let cells: Vec<&str> = row.split('|').map(str::trim).collect();
    // eval: mIoU, vehicle, road, building, novel, person, vegetation, terrain, base;
    // demo: mIoU, novel, base, vehicle, road, building, person, vegetation, terrain.
    let from_eval = [3, 7, 11, 4, 5, 6, 8, 9, 10].map(|i| cells[i]);
    assert_eq!(demo_row[1..10], from_eval, "demo {demo_row:?} against eval {row}");
    assert!(text.lines().any(|l| l.trim_start().starts_with("all 8")), "{text}");
    std::fs::remove_dir_all(dir).ok();
}

#[test]
fn run_writes_one_folder_per_image_and_crops_a_full_panorama_to_the_band() {
    let dir = scratch("run");
    let (model, vocab) = blobs(&dir);
    // A batch: the band itself, and a 2:1 panorama holding it at rows 64..160 of 192
    // (-60..30 degrees), which the crop must give back exactly.
    let images = dir.join("images");
    std::fs::create_dir_all(&images).unwrap();
    let band = image::open(case("a-default").join("image.png")).unwrap().into_rgb8();
    band.save(images.join("band.png")).unwrap();
    let mut full = image::RgbImage::from_pixel(384, 192, image::Rgb([90, 90, 200]));
    image::imageops::replace(&mut full, &band, 0, 64);
    full.save(images.join("full.png")).unwrap();
    let args = [
        "run",
        "--model",
        model.to_str().unwrap(),
        "--vocab",
        vocab.to_str().unwrap(),
        "--image",
        "images",
        "--out",
        "out",
    ];
    let o = ok(o3n(&dir, &args));
    let text = stdout(&o);
    assert!(text.contains("2 images") && text.contains("rows 64..160"), "{text}");
    let a = check_outputs(&dir.join("out/band"));
    let b = check_outputs(&dir.join("out/full"));
    assert_eq!(a, b, "the cropped panorama must give the band's labels");
    // The f32 core matches the reference's labels (up to its documented near-ties).
    let (_, want) = read_u8(&case("a-default").join("blocks/13_labels.npy"));
    let same = a.iter().zip(&want).filter(|(x, y)| x == y).count();
    assert!(same as f64 >= 0.999 * want.len() as f64, "{same} of {} labels agree", want.len());

    // An existing o3n output folder is replaced (here by one image's outputs); a folder with
    // other files is not.
    let mut single = args;
    single[6] = "images/band.png";
    ok(o3n(&dir, &single));
    assert!(dir.join("out/labels.npy").is_file() && !dir.join("out/band").exists());
    std::fs::write(dir.join("out/notes.txt"), "mine").unwrap();
    refused(&o3n(&dir, &args), "holds files o3n did not write");
    assert!(dir.join("out/notes.txt").is_file());
    std::fs::remove_dir_all(dir).ok();
}

/// The refusals of `o3n vocab`: a truncated model, a NaN in the texts, 17 entries.
#[test]
fn vocab_refusals_are_one_line_and_write_nothing() {
    let dir = scratch("vocab");
    let (model, _) = blobs(&dir);
    let bytes = std::fs::read(&model).unwrap();
    std::fs::write(dir.join("truncated.o3n"), &bytes[..bytes.len() / 2]).unwrap();
    let texts = case("a-default").join("vocab/text.npy");
    let t = texts.to_str().unwrap();
    let vocab = |model: &str, texts: &str| {
        o3n(&dir, &["vocab", "--model", model, "--texts", texts, "--out", "v.o3v"])
    };
    refused(&vocab("truncated.o3n", t), "truncated.o3n");
    assert!(!dir.join("v.o3v").exists());

    let (_, rows) = read_f32(&texts);
    let mut nan = rows.clone();
    nan[3 * 512 + 100] = f32::NAN;
    o3n_host::npy::write_f32(&dir.join("nan.npy"), &[6, 512], &nan).unwrap();
    std::fs::copy(case("a-default").join("vocab/names.txt"), dir.join("names.txt")).unwrap();
    refused(&vocab("model.o3n", "nan.npy"), "building");
    assert!(!dir.join("v.o3v").exists());

    let many: Vec<f32> =
        (0..17).flat_map(|i| rows[(i % 6) * 512..(i % 6 + 1) * 512].to_vec()).collect();
    let many_dir = dir.join("many");
    std::fs::create_dir_all(&many_dir).unwrap();
    o3n_host::npy::write_f32(&many_dir.join("texts.npy"), &[17, 512], &many).unwrap();
    let names: String = (0..17).map(|i| format!("class{i}\n")).collect();
    std::fs::write(many_dir.join("names.txt"), names).unwrap();
    refused(&vocab("model.o3n", "many/texts.npy"), "17 entries");
    assert!(!dir.join("v.o3v").exists());
    std::fs::remove_dir_all(dir).ok();
}

/// A vocabulary blob with `n` entries of zeros (the container is valid; the content may not be).
fn vocab_blob(n: usize) -> Vec<u8> {
    let mut b = BlobWriter::new(Kind::Vocab, Precision::F32, TINY);
    let mut names = vec![0u8; n * 32];
    for i in 0..n {
        names[i * 32] = b'a' + (i % 26) as u8;
        names[i * 32 + 1] = b'0' + (i / 26) as u8;
    }
    b.add_u8("names", &[n, 32], &names).unwrap();
    b.add_u8("roles", &[n], &vec![0; n]).unwrap();
    b.add_i32("model_checksum", &[1], &[0]).unwrap();
    b.add_f32("m", &[n, 32], &vec![0.0; n * 32]).unwrap();
    for t in ["t_b", "t_norm"] {
        b.add_f32(t, &[n], &vec![1.0; n]).unwrap();
    }
    b.add_f32("gram", &[32, 32], &[0.0; 32 * 32]).unwrap();
    b.add_f32("g", &[32], &[0.0; 32]).unwrap();
    b.add_f32("b_sq", &[1], &[0.0]).unwrap();
    b.add_f32("guidance", &[n, 8], &vec![0.0; n * 8]).unwrap();
    b.finish().unwrap()
}

/// Set the first value of tensor `name` of a blob to NaN and fix the checksum.
fn poison(blob: &mut [u8], name: &str) {
    let count = u32::from_le_bytes(blob[16..20].try_into().unwrap()) as usize;
    let e = (0..count)
        .map(|i| HEADER_BYTES + i * ENTRY_BYTES)
        .find(|&e| blob[e..e + 32].split(|&b| b == 0).next() == Some(name.as_bytes()))
        .expect("tensor in blob");
    let off = u32::from_le_bytes(blob[e + 56..e + 60].try_into().unwrap()) as usize;
    blob[off..off + 4].copy_from_slice(&f32::NAN.to_le_bytes());
    let crc = checksum(blob);
    blob[28..32].copy_from_slice(&crc.to_le_bytes());
}

/// The refusals of `o3n run`: a truncated model, a vocabulary holding NaN, a vocabulary of 17
/// entries, a 10 x 10 image; and a text file where a vocabulary blob belongs.
#[test]
fn run_refusals_are_one_line_and_write_nothing() {
    let dir = scratch("refuse");
    let (model, vocab) = blobs(&dir);
    let bytes = std::fs::read(&model).unwrap();
    std::fs::write(dir.join("truncated.o3n"), &bytes[..bytes.len() - 1000]).unwrap();
    let mut nan = std::fs::read(&vocab).unwrap();
    poison(&mut nan, "m");
    std::fs::write(dir.join("nan.o3v"), nan).unwrap();
    std::fs::write(dir.join("17.o3v"), vocab_blob(17)).unwrap();
    image::RgbImage::from_pixel(10, 10, image::Rgb([1, 2, 3])).save(dir.join("small.png")).unwrap();
    let image = case("a-default").join("image.png");
    let image = image.to_str().unwrap();
    let run = |model: &str, vocab: &str, image: &str| {
        o3n(&dir, &["run", "--model", model, "--vocab", vocab, "--image", image, "--out", "out"])
    };
    for (o, want) in [
        (run("truncated.o3n", "vocab.o3v", image), "truncated.o3n: not a usable model blob"),
        (run("model.o3n", "nan.o3v", image), "NaN"),
        (run("model.o3n", "17.o3v", image), "1 to 16 entries"),
        (run("model.o3n", "vocab.o3v", "small.png"), "image is 10 x 10"),
        (run("model.o3n", "names.txt", image), "names.txt"),
        (run("model.o3n", "vocab.o3v", "missing.png"), "missing.png"),
    ] {
        refused(&o, want);
        assert!(!dir.join("out").exists(), "{want}: output left behind");
        assert!(!dir.join(".out.part").exists(), "{want}: staging folder left behind");
    }
    // In a batch, one bad image among good ones leaves nothing either.
    let images = dir.join("images");
    std::fs::create_dir_all(&images).unwrap();
    std::fs::copy(image, images.join("a.png")).unwrap();
    std::fs::copy(dir.join("small.png"), images.join("b.png")).unwrap();
    refused(&run("model.o3n", "vocab.o3v", "images"), "b.png: image is 10 x 10");
    assert!(!dir.join("out").exists() && !dir.join(".out.part").exists());
    std::fs::remove_dir_all(dir).ok();
}

/// An eval folder of one frame: the case's image and, as ground truth, the reference's own
/// labels (`blocks/13_labels.npy`) mapped to QuadOcc ids through the case's vocabulary names
/// (255 empty -> 0; 254 unnamed -> 255 ignored).
fn eval_folder(case_name: &str, data: &Path) {
    let c = case(case_name);
    let frame = data.join(case_name);
    std::fs::create_dir_all(&frame).unwrap();
    std::fs::copy(c.join("image.png"), frame.join("image.png")).unwrap();
    let names = std::fs::read_to_string(c.join("vocab/names.txt")).unwrap();
    let names: Vec<&str> = names.lines().filter(|l| !l.is_empty()).collect();
    let classes = o3n_host::eval::CLASSES;
    let (_, labels) = read_u8(&c.join("blocks/13_labels.npy"));
    let gt: Vec<u8> = labels
        .iter()
        .map(|&l| match l {
            255 => 0,
            254 => 255,
            i => classes
                .iter()
                .position(|c| *c == names[usize::from(i)])
                .map_or(255, |k| k as u8 + 1),
        })
        .collect();
    o3n_host::npy::write_u8(&frame.join("labels.npy"), &[64, 64, 8], &gt).unwrap();
}

/// The mIoU column of the paper's table row.
fn miou(text: &str) -> f64 {
    let row = text.lines().find(|l| l.starts_with("| o3n-tiny")).expect("table row");
    row.split('|').nth(3).unwrap().trim().parse().unwrap()
}

#[test]
fn eval_scores_the_reference_labels_near_100_and_restricts_the_view() {
    let dir = scratch("eval");
    let (model, vocab) = blobs(&dir);
    let (m, v) = (model.to_str().unwrap(), vocab.to_str().unwrap());
    eval_folder("a-default", &dir.join("data"));
    let o = ok(o3n(&dir, &["eval", "--model", m, "--vocab", v, "--data", "data"]));
    let text = stdout(&o);
    assert!(text.contains("| method | input | mIoU | vehicle | road | building | novel mIoU |"));
    assert!(miou(&text) >= 99.0, "{text}");

    // The rotated, 220-degree camera of case b, with its calibration blob.
    eval_folder("b-rotated-fov", &dir.join("data-b"));
    let calib = [
        "calib",
        "--band",
        "-55,35",
        "--fov",
        "220",
        "--rotation",
        "15,4,-3",
        "--translation",
        "0.2,-0.1,0",
        "--out",
        "b.o3c",
    ];
    ok(o3n(&dir, &calib));
    let o = ok(o3n(
        &dir,
        &["eval", "--model", m, "--vocab", v, "--data", "data-b", "--calib", "b.o3c"],
    ));
    assert!(miou(&stdout(&o)) >= 99.0, "{}", stdout(&o));

    // A forward 90-degree view with sectors: eight sector rows, fewer voxels scored.
    let args = ["eval", "--model", m, "--vocab", v, "--data", "data", "--sectors", "--fov", "90"];
    let text = stdout(&ok(o3n(&dir, &args)));
    let sectors: Vec<&str> =
        text.lines().filter(|l| l.starts_with("| 0 ") || l.starts_with("| 7 ")).collect();
    assert_eq!(sectors.len(), 2, "{text}");
    assert!(text.contains("| 4 back |") && text.contains("field of view 90 deg"), "{text}");
    // Out of a 90-degree view, the back sector has no voxel to score.
    let back = text.lines().find(|l| l.starts_with("| 4 back |")).unwrap();
    assert!(back.ends_with("| - | - | - | 0 |"), "{back}");

    refused(&o3n(&dir, &["eval", "--model", m, "--vocab", v, "--data", "nowhere"]), "nowhere");
    refused(
        &o3n(&dir, &["eval", "--model", m, "--vocab", v, "--data", "data", "--fov", "0"]),
        "--fov 0",
    );
    std::fs::remove_dir_all(dir).ok();
}

/// The six-name text embeddings of the demo's vocabulary as `texts6/{text.npy, names.txt}`.
fn six_texts(dir: &Path) -> PathBuf {
    let (names, rows) = o3n_host::cmd::demo::default_vocabulary().unwrap();
    let t = dir.join("texts6");
    std::fs::create_dir_all(&t).unwrap();
    let flat: Vec<f32> = rows.concat();
    o3n_host::npy::write_f32(&t.join("text.npy"), &[names.len(), 512], &flat).unwrap();
    std::fs::write(t.join("names.txt"), names.join("\n") + "\n").unwrap();
    t.join("text.npy")
}

/// `int8.o3n` (the demo's blob of the trained model) and `f32.o3n` (its checkpoint converted),
/// each with the six-name vocabulary compiled for it (`int8.o3v`, `f32.o3v`).
fn trained_blobs(dir: &Path) {
    std::fs::copy(bundle().join("o3n-tiny-int8.o3n"), dir.join("int8.o3n")).unwrap();
    let ckpt = Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../tests/reference/trained/o3n-tiny.safetensors");
    ok(o3n(dir, &["convert", "--checkpoint", ckpt.to_str().unwrap(), "--out", "f32.o3n"]));
    let texts = six_texts(dir);
    for m in ["int8", "f32"] {
        let (model, vocab) = (format!("{m}.o3n"), format!("{m}.o3v"));
        let t = texts.to_str().unwrap();
        ok(o3n(dir, &["vocab", "--model", &model, "--texts", t, "--out", &vocab]));
    }
}

/// The labels of the core's int8 pass, called here, on a 384 x 96 PNG with the default
/// calibration.
fn int8_labels(model: &Path, vocab: &Path, image: &Path) -> Vec<u8> {
    let (m, v) = (Aligned::read(model).unwrap(), Aligned::read(vocab).unwrap());
    let c = Aligned::from_bytes(&o3n_host::calib::default_blob().unwrap());
    let w = QWeights::parse(m.bytes()).unwrap();
    let v = Vocab::parse(v.bytes(), &TINY).unwrap();
    let c = Calibration::parse(c.bytes(), &TINY).unwrap();
    let rgb = image::open(image).unwrap().into_rgb8().into_raw();
    let mut arena = vec![0u128; o3n_core::plan::QARENA_BYTES.div_ceil(16)];
    let mut labels = vec![0u8; TINY.grid_voxels()];
    o3n_core::qpipeline::infer_int8(
        &w,
        &rgb,
        &c,
        &v,
        bytemuck::cast_slice_mut(&mut arena),
        &mut labels,
    )
    .unwrap();
    labels
}

#[test]
fn run_takes_an_int8_model_and_gives_the_int8_pass_labels() {
    let dir = scratch("run-int8");
    trained_blobs(&dir);
    let image = sample("900002-day").join("image.png");
    let image = image.to_str().unwrap();
    let run = |m: &str, out: &str| {
        let (model, vocab) = (format!("{m}.o3n"), format!("{m}.o3v"));
        ok(o3n(
            &dir,
            &["run", "--model", &model, "--vocab", &vocab, "--image", image, "--out", out],
        ))
    };
    let text = stdout(&run("int8", "out-int8"));
    assert!(
        text.contains("(int8 pass)") && text.contains("the int8 core's QARENA_BYTES"),
        "{text}"
    );
    let got = check_outputs(&dir.join("out-int8"));
    let want = int8_labels(&dir.join("int8.o3n"), &dir.join("int8.o3v"), Path::new(image));
    assert!(got == want, "o3n run's int8 labels are not the core's int8 pass");
    // The f32 pass of the same checkpoint labels some voxels otherwise (int8 and f32 agree on
    // about 99 % of them): the run above did not fall back to f32.
    let text = stdout(&run("f32", "out-f32"));
    assert!(text.contains("(f32 pass)") && text.contains("ARENA_BYTES"), "{text}");
    let f32_labels = check_outputs(&dir.join("out-f32"));
    let differ = got.iter().zip(&f32_labels).filter(|(a, b)| a != b).count();
    assert!(differ > 0 && differ < got.len() / 20, "{differ} labels differ from f32");
    std::fs::remove_dir_all(dir).ok();
}

#[test]
fn trace_takes_an_int8_model_and_writes_the_int8_pass_dequantised() {
    let dir = scratch("trace-int8");
    trained_blobs(&dir);
    let image = sample("900002-day").join("image.png");
    let image = image.to_str().unwrap();
    let trace = |m: &str| {
        let (model, vocab, out) = (format!("{m}.o3n"), format!("{m}.o3v"), format!("trace-{m}"));
        let o = ok(o3n(
            &dir,
            &["trace", "--model", &model, "--vocab", &vocab, "--image", image, "--out", &out],
        ));
        assert!(stdout(&o).contains(&format!("of the {m} pass")), "{}", stdout(&o));
        let mut names: Vec<String> = std::fs::read_dir(dir.join(&out))
            .unwrap()
            .map(|e| e.unwrap().file_name().into_string().unwrap())
            .collect();
        names.sort();
        names
    };
    let (n8, n32) = (trace("int8"), trace("f32"));
    assert_eq!(n8, n32, "the int8 trace names its files as the f32 one");
    assert_eq!(n8.len(), 20, "{n8:?}");
    let (shape, labels) = read_u8(&dir.join("trace-int8/13_labels.npy"));
    assert_eq!(shape, [64, 64, 8]);
    let want = int8_labels(&dir.join("int8.o3n"), &dir.join("int8.o3v"), Path::new(image));
    assert!(labels == want, "the int8 trace's labels are not the core's int8 pass");
    // Dequantised: the int8 logits take at most 256 distinct values, the f32 ones far more.
    let distinct = |m: &str| {
        let (_, v) = read_f32(&dir.join(format!("trace-{m}/09_occupancy_logits.npy")));
        v.iter().map(|x| x.to_bits()).collect::<std::collections::BTreeSet<_>>().len()
    };
    assert!(
        distinct("int8") <= 256 && distinct("f32") > 256,
        "{} {}",
        distinct("int8"),
        distinct("f32")
    );
    std::fs::remove_dir_all(dir).ok();
}

/// `--novel-score cosine` against the pass's own outputs as `o3n trace` writes them: an
/// unknown voxel (occupancy argmax 4, the first maximum) takes the novel entry of the largest
/// cost at its half-resolution cell, every other voxel keeps the plain run's label; both
/// passes, and some voxels change (OCA's p does decide some).
#[test]
fn novel_score_cosine_names_unknown_voxels_by_the_cost_alone() {
    let dir = scratch("novel-score");
    trained_blobs(&dir);
    let image = sample("900002-day").join("image.png");
    let image = image.to_str().unwrap();
    let (names, _) = o3n_host::cmd::demo::default_vocabulary().unwrap();
    let novel: Vec<usize> = (0..names.len())
        .filter(|&l| ["vehicle", "road", "building"].contains(&names[l].as_str()))
        .collect();
    assert_eq!(novel.len(), 3, "{names:?}");
    for m in ["int8", "f32"] {
        let (model, vocab) = (format!("{m}.o3n"), format!("{m}.o3v"));
        let run = |out: &str, extra: &[&str]| {
            let mut a = vec!["run", "--model", &model, "--vocab", &vocab, "--image", image];
            a.extend(["--out", out].iter().chain(extra));
            ok(o3n(&dir, &a))
        };
        run(&format!("plain-{m}"), &[]);
        let text = stdout(&run(&format!("cos-{m}"), &["--novel-score", "cosine"]));
        assert!(text.contains("novel entries by the cosine alone"), "{text}");
        let trace = format!("trace-{m}");
        ok(o3n(
            &dir,
            &["trace", "--model", &model, "--vocab", &vocab, "--image", image, "--out", &trace],
        ));
        let (_, logits) = read_f32(&dir.join(&trace).join("09_occupancy_logits.npy"));
        let (_, cost) = read_f32(&dir.join(&trace).join("11_cost.npy"));
        let plain = check_outputs(&dir.join(format!("plain-{m}")));
        let got = check_outputs(&dir.join(format!("cos-{m}")));
        let (n, half) = (64 * 64 * 8, 32 * 32 * 4);
        assert_eq!((logits.len(), cost.len()), (5 * n, names.len() * half));
        let mut changed = 0;
        for i in 0..n {
            let y =
                (1..5).fold(0, |b, c| if logits[c * n + i] > logits[b * n + i] { c } else { b });
            let want = if y == 4 {
                let (x, yy, z) = (i / 512, (i / 8) % 64, i % 8);
                let j = ((x / 2) * 32 + yy / 2) * 4 + z / 2;
                let best = novel.iter().copied().fold(novel[0], |b, l| {
                    if cost[l * half + j] > cost[b * half + j] {
                        l
                    } else {
                        b
                    }
                });
                best as u8
            } else {
                plain[i]
            };
            assert_eq!(got[i], want, "{m}: voxel {i} (occupancy {y})");
            changed += usize::from(got[i] != plain[i]);
        }
        assert!(changed > 0, "{m}: p decides no voxel of this frame");
    }
    std::fs::remove_dir_all(dir).ok();
}

/// The rows of eval's per-class table (`| class | group | IoU | TP | FP | FN |`).
fn class_rows(text: &str) -> Vec<String> {
    let start = text.lines().position(|l| l.starts_with("| class | group |")).expect("table");
    text.lines().skip(start + 2).take(7).map(str::to_string).collect()
}

#[test]
fn eval_scores_an_int8_model_with_the_int8_pass() {
    let dir = scratch("eval-int8");
    trained_blobs(&dir);
    let data = dir.join("data");
    let frames = ["900005-night"];
    let map = quadocc_map(&o3n_host::eval::CLASSES);
    let mut want = Confusion::default();
    for f in frames {
        let d = data.join(f);
        std::fs::create_dir_all(&d).unwrap();
        for file in ["image.png", "labels.npy"] {
            std::fs::copy(sample(f).join(file), d.join(file)).unwrap();
        }
        let gt = o3n_host::eval::read_ground_truth(&d.join("labels.npy")).unwrap();
        let labels =
            int8_labels(&dir.join("int8.o3n"), &dir.join("int8.o3v"), &d.join("image.png"));
        want.add_frame(&gt, &labels, &map);
    }
    let eval = |m: &str| {
        let (model, vocab) = (format!("{m}.o3n"), format!("{m}.o3v"));
        stdout(&ok(o3n(&dir, &["eval", "--model", &model, "--vocab", &vocab, "--data", "data"])))
    };
    let text = eval("int8");
    assert!(text.contains("model int8.o3n (int8 pass)"), "{text}");
    let row = text.lines().find(|l| l.starts_with("| o3n-tiny int8 (int8.o3n) |")).expect("row");
    let cells: Vec<&str> = row.split('|').map(str::trim).collect();
    assert_eq!(cells[3], pct(want.miou_all()), "{row}");
    assert_eq!(cells[7], pct(want.miou(&o3n_host::eval::NOVEL)), "{row}");
    assert_eq!(cells[11], pct(want.miou(&o3n_host::eval::BASE)), "{row}");
    let rows = class_rows(&text);
    for (k, r) in rows.iter().take(6).enumerate() {
        let c: Vec<&str> = r.split('|').map(str::trim).collect();
        let n = |x: u64| o3n_host::console::thousands(x as usize);
        let k = k + 1;
        assert_eq!(c[4..7], [n(want.tp[k]), n(want.fp[k]), n(want.fn_[k])], "{r}");
    }
    // The f32 pass of the same checkpoint counts otherwise.
    let f32_text = eval("f32");
    assert!(f32_text.contains("| o3n-tiny f32 (f32.o3n) |"), "{f32_text}");
    assert_ne!(class_rows(&f32_text), rows);
    std::fs::remove_dir_all(dir).ok();
}

/// Overwrite the first bytes of tensor `name` of a blob with `bytes` and fix the checksum.
fn patch(blob: &mut [u8], name: &str, bytes: &[u8]) {
    let count = u32::from_le_bytes(blob[16..20].try_into().unwrap()) as usize;
    let e = (0..count)
        .map(|i| HEADER_BYTES + i * ENTRY_BYTES)
        .find(|&e| blob[e..e + 32].split(|&b| b == 0).next() == Some(name.as_bytes()))
        .expect("tensor in blob");
    let off = u32::from_le_bytes(blob[e + 56..e + 60].try_into().unwrap()) as usize;
    blob[off..off + bytes.len()].copy_from_slice(bytes);
    let crc = checksum(blob);
    blob[28..32].copy_from_slice(&crc.to_le_bytes());
}

/// An int8 model with a vocabulary of the f32 model, or with an f32 vocabulary that claims
/// the int8 model's checksum: refused in one line, by `run` and by `eval`.
#[test]
fn int8_models_refuse_f32_vocabularies() {
    let dir = scratch("int8-refuse");
    trained_blobs(&dir);
    let int8 = std::fs::read(dir.join("int8.o3n")).unwrap();
    let mut forged = std::fs::read(dir.join("f32.o3v")).unwrap();
    patch(&mut forged, "model_checksum", &int8[28..32]);
    std::fs::write(dir.join("forged.o3v"), forged).unwrap();
    let image = sample("900002-day").join("image.png");
    let image = image.to_str().unwrap();
    for (vocab, want) in [
        ("f32.o3v", "compiled for another model than int8.o3n"),
        ("forged.o3v", "an f32 vocabulary for the int8 model int8.o3n"),
    ] {
        let o = o3n(
            &dir,
            &["run", "--model", "int8.o3n", "--vocab", vocab, "--image", image, "--out", "out"],
        );
        refused(&o, want);
        assert!(!dir.join("out").exists());
        let data = bundle().join("samples");
        let o = o3n(
            &dir,
            &["eval", "--model", "int8.o3n", "--vocab", vocab, "--data", data.to_str().unwrap()],
        );
        refused(&o, want);
    }
    std::fs::remove_dir_all(dir).ok();
}

#[test]
fn footprint_reports_the_int8_targets_as_json() {
    let dir = scratch("footprint");
    let o = ok(o3n(&dir, &["footprint", "--preset", "tiny", "--json"]));
    let v: serde_json::Value = serde_json::from_str(&stdout(&o)).expect("json");
    for mode in ["f32", "int8"] {
        for key in ["arena_bytes", "weight_bytes", "macs"] {
            assert!(v[mode][key].as_u64().is_some(), "{mode}.{key} missing");
        }
    }
    assert!(v["int8"]["arena_bytes"].as_u64().unwrap_or(u64::MAX) <= 1 << 20);
    assert!(v["int8"]["weight_bytes"].as_u64().unwrap_or(u64::MAX) <= 512 * 1024);
    let table = stdout(&ok(o3n(&dir, &["footprint", "--preset", "paper"])));
    assert!(table.contains("12_oca") && table.contains("without buffer reuse"));
    let bad = o3n(&dir, &["footprint", "--preset", "huge"]);
    assert!(!bad.status.success());
}
