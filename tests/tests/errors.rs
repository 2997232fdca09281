//! Every bad input gets its own error variant (the f32-core issue, deliverable 7), and the memory
//! plan is what the code touches (deliverable 2). Calibration-table errors are in
//! `calib_golden.rs`.

use o3n_core::blob::{checksum, Dtype, Kind, Precision, ENTRY_BYTES, HEADER_BYTES};
use o3n_core::plan::{plan, ARENA_BYTES};
use o3n_core::{infer, Calibration, Error, Vocab, Weights, TINY};
use o3n_host::blob::{Aligned, BlobWriter};
use o3n_tests::{case_dirs, case_vocab, checkpoint_bytes};

fn model() -> Vec<u8> {
    o3n_host::convert::convert_f32(&checkpoint_bytes()).expect("convert")
}

fn fix_checksum(b: &mut [u8]) {
    let c = checksum(b);
    b[28..32].copy_from_slice(&c.to_le_bytes());
}

fn weights_err(bytes: &[u8]) -> Error {
    Weights::parse(Aligned::from_bytes(bytes).bytes()).expect_err("the blob was accepted")
}

/// Offset of entry `i`'s data, read from the table.
fn data_offset(b: &[u8], i: usize) -> usize {
    let e = HEADER_BYTES + i * ENTRY_BYTES;
    u32::from_le_bytes([b[e + 56], b[e + 57], b[e + 58], b[e + 59]]) as usize
}

#[test]
fn the_converted_model_parses() {
    let m = model();
    assert!(Weights::parse(Aligned::from_bytes(&m).bytes()).is_ok());
}

#[test]
fn truncated_blob() {
    let m = model();
    for len in [0, 10, HEADER_BYTES, HEADER_BYTES + 5 * ENTRY_BYTES, m.len() / 2, m.len() - 1] {
        assert_eq!(weights_err(&m[..len]), Error::Truncated, "length {len}");
    }
}

#[test]
fn wrong_magic() {
    let mut m = model();
    m[..4].copy_from_slice(b"O3NV");
    assert_eq!(weights_err(&m), Error::BadMagic);
}

#[test]
fn wrong_version() {
    let mut m = model();
    m[4..6].copy_from_slice(&2u16.to_le_bytes());
    fix_checksum(&mut m);
    assert_eq!(weights_err(&m), Error::UnsupportedVersion);
}

#[test]
fn wrong_preset_and_shape_hash() {
    let mut m = model();
    m[8..12].copy_from_slice(&o3n_core::PAPER.id.to_le_bytes());
    fix_checksum(&mut m);
    assert_eq!(weights_err(&m), Error::WrongPreset);
    let mut m = model();
    m[12..16].copy_from_slice(&(TINY.shape_hash() ^ 1).to_le_bytes());
    fix_checksum(&mut m);
    assert_eq!(weights_err(&m), Error::ShapeHashMismatch);
}

#[test]
fn bad_checksum() {
    let mut m = model();
    let at = data_offset(&m, 3) + 2;
    m[at] ^= 0x40;
    assert_eq!(weights_err(&m), Error::BadChecksum);
}

#[test]
fn int8_precision_is_refused_by_the_f32_parser() {
    let mut m = model();
    m[6..8].copy_from_slice(&(Precision::Int8 as u16).to_le_bytes());
    fix_checksum(&mut m);
    assert_eq!(weights_err(&m), Error::WrongPrecision);
}

#[test]
fn non_finite_weight() {
    for bad in [f32::NAN, f32::INFINITY] {
        let mut m = model();
        let at = data_offset(&m, 10);
        m[at..at + 4].copy_from_slice(&bad.to_le_bytes());
        fix_checksum(&mut m);
        assert_eq!(weights_err(&m), Error::NonFiniteWeight);
    }
}

/// Rewrite the model with one tensor changed by `edit` (name, dtype, shape, bytes).
fn rewrite(
    edit: impl Fn(usize, &mut String, &mut Dtype, &mut Vec<usize>, &mut Vec<u8>),
) -> Vec<u8> {
    let m = Aligned::from_bytes(&model());
    let blob = o3n_core::blob::Blob::parse(m.bytes(), Kind::Weights, TINY.id, TINY.shape_hash())
        .expect("blob");
    let mut w = BlobWriter::new(Kind::Weights, Precision::F32, TINY);
    for i in 0..blob.len() {
        let e = blob.entry(i).expect("entry");
        let (mut name, mut dtype, mut shape, mut bytes) =
            (e.name.to_string(), e.dtype, e.shape().to_vec(), e.data.to_vec());
        edit(i, &mut name, &mut dtype, &mut shape, &mut bytes);
        w.add_raw(&name, dtype, &shape, bytes).expect("add");
    }
    w.finish().expect("finish")
}

#[test]
fn tensor_of_the_wrong_shape() {
    let m = rewrite(|i, _, _, shape, _| {
        if i == 2 {
            // enc.0.1.weight 16 x 16 x 3 x 3 -> 16 x 144
            *shape = vec![16, 144];
        }
    });
    assert_eq!(weights_err(&m), Error::WrongShape);
}

#[test]
fn tensor_of_the_wrong_dtype() {
    let m = rewrite(|i, _, dtype, _, _| {
        if i == 4 {
            *dtype = Dtype::I32;
        }
    });
    assert_eq!(weights_err(&m), Error::WrongDtype);
}

#[test]
fn tensor_missing_or_renamed() {
    let m = rewrite(|i, name, _, _, _| {
        if i == 7 {
            *name = "enc.9.9.weight".into();
        }
    });
    assert_eq!(weights_err(&m), Error::MissingTensor);
}

#[test]
fn overlapping_tensors_and_offsets_past_the_end() {
    let mut m = model();
    // Point tensor 5 at tensor 4's data.
    let e5 = HEADER_BYTES + 5 * ENTRY_BYTES;
    let off4 = data_offset(&m, 4) as u32;
    m[e5 + 56..e5 + 60].copy_from_slice(&off4.to_le_bytes());
    fix_checksum(&mut m);
    assert_eq!(weights_err(&m), Error::TensorOutOfBounds);
    let mut m = model();
    let last = HEADER_BYTES + 388 * ENTRY_BYTES;
    let past = (m.len() as u32 + 16) & !15;
    m[last + 56..last + 60].copy_from_slice(&past.to_le_bytes());
    fix_checksum(&mut m);
    assert_eq!(weights_err(&m), Error::TensorOutOfBounds);
}

#[test]
fn misaligned_offset_and_blob() {
    let mut m = model();
    let e = HEADER_BYTES + 3 * ENTRY_BYTES;
    let off = data_offset(&m, 3) as u32 + 4;
    m[e + 56..e + 60].copy_from_slice(&off.to_le_bytes());
    fix_checksum(&mut m);
    assert_eq!(weights_err(&m), Error::Misaligned);
    // The whole blob one byte off a 4-byte boundary.
    let m = model();
    let mut shifted = vec![0u8; m.len() + 1];
    shifted[1..].copy_from_slice(&m);
    let a = Aligned::from_bytes(&shifted);
    assert_eq!(Weights::parse(&a.bytes()[1..]).err(), Some(Error::Misaligned));
}

#[test]
fn huge_dimensions_overflow() {
    let mut m = model();
    let e = HEADER_BYTES;
    for d in 0..4 {
        m[e + 36 + 4 * d..e + 40 + 4 * d].copy_from_slice(&u32::MAX.to_le_bytes());
    }
    fix_checksum(&mut m);
    assert_eq!(weights_err(&m), Error::BadTensorEntry);
}

// ---- vocabulary ----

fn vocab_blob(names: &[&str], m_dim: usize, roles: Option<Vec<u8>>, nan: bool) -> Vec<u8> {
    let nc = names.len();
    let mut w = BlobWriter::new(Kind::Vocab, Precision::F32, TINY);
    let mut field = vec![0u8; nc * 32];
    for (i, n) in names.iter().enumerate() {
        field[i * 32..i * 32 + n.len()].copy_from_slice(n.as_bytes());
    }
    w.add_u8("names", &[nc, 32], &field).expect("names");
    w.add_u8("roles", &[nc], &roles.unwrap_or(vec![0; nc])).expect("roles");
    w.add_i32("model_checksum", &[1], &[0]).expect("crc");
    let mut m = vec![0.5f32; nc * m_dim];
    if nan {
        m[3] = f32::NAN;
    }
    w.add_f32("m", &[nc, m_dim], &m).expect("m");
    w.add_f32("t_b", &[nc], &vec![0.0; nc]).expect("t_b");
    w.add_f32("t_norm", &[nc], &vec![1.0; nc]).expect("t_norm");
    w.add_f32("gram", &[32, 32], &[0.0; 1024]).expect("gram");
    w.add_f32("g", &[32], &[0.0; 32]).expect("g");
    w.add_f32("b_sq", &[1], &[1.0]).expect("b_sq");
    w.add_f32("guidance", &[nc, 8], &vec![0.0; nc * 8]).expect("guidance");
    w.finish().expect("finish")
}

fn vocab_err(b: &[u8]) -> Error {
    Vocab::parse(Aligned::from_bytes(b).bytes(), &TINY).expect_err("accepted")
}

#[test]
fn vocabulary_errors() {
    assert!(Vocab::parse(
        Aligned::from_bytes(&vocab_blob(&["a", "b"], 32, None, false)).bytes(),
        &TINY
    )
    .is_ok());
    assert_eq!(vocab_err(&vocab_blob(&["a", "b"], 31, None, false)), Error::VocabDimension);
    let many: Vec<String> = (0..17).map(|i| format!("c{i}")).collect();
    let many: Vec<&str> = many.iter().map(String::as_str).collect();
    assert_eq!(vocab_err(&vocab_blob(&many, 32, None, false)), Error::VocabTooLarge);
    assert_eq!(
        vocab_err(&vocab_blob(&["a", "b"], 32, Some(vec![5, 0]), false)),
        Error::BadVocabEntry
    );
    assert_eq!(
        vocab_err(&vocab_blob(&["a", "b"], 32, Some(vec![1, 1]), false)),
        Error::BadVocabEntry
    );
    let mut bad_utf8 = vocab_blob(&["a", "b"], 32, None, false);
    let names_at = data_offset(&bad_utf8, 0);
    bad_utf8[names_at + 32] = 0xff;
    fix_checksum(&mut bad_utf8);
    assert_eq!(vocab_err(&bad_utf8), Error::BadVocabEntry);
    assert_eq!(vocab_err(&vocab_blob(&["a", "b"], 32, None, true)), Error::NonFiniteWeight);
    let mut weights_magic = vocab_blob(&["a"], 32, None, false);
    weights_magic[..4].copy_from_slice(b"O3NW");
    assert_eq!(vocab_err(&weights_magic), Error::BadMagic);
}

// ---- inference ----

struct Setup {
    model: Aligned,
    vocab: Aligned,
    calib: Aligned,
    image: Vec<u8>,
}

fn setup(extra_novel: usize) -> Setup {
    let model = Aligned::from_bytes(&model());
    let case = &case_dirs()[0];
    let (mut names, mut rows) = case_vocab(case);
    for i in 0..extra_novel {
        names.push(format!("novel{i}"));
        rows.push((0..512).map(|k| ((k * 7 + i * 13) % 17) as f32 - 8.0).collect());
    }
    let vocab = Aligned::from_bytes(
        &o3n_host::vocab::compile(model.bytes(), &names, &rows).expect("vocab").bytes,
    );
    let calib = Aligned::from_bytes(&o3n_host::calib::default_blob().expect("calib"));
    let image =
        o3n_host::image_io::read_rgb_exact(&case.join("image.png"), TINY.image).expect("image");
    Setup { model, vocab, calib, image }
}

fn run(
    s: &Setup,
    image: &[u8],
    arena: &mut [u8],
    labels: &mut [u8],
) -> Result<o3n_core::Summary, Error> {
    let w = Weights::parse(s.model.bytes())?;
    let v = Vocab::parse(s.vocab.bytes(), &TINY)?;
    let c = Calibration::parse(s.calib.bytes(), &TINY)?;
    infer(&w, image, &c, &v, arena, labels)
}

#[test]
fn inference_input_errors() {
    let s = setup(0);
    let nc = 6;
    let need = plan(nc).peak;
    let mut arena = vec![0u32; need / 4 + 1];
    let arena = bytemuck::cast_slice_mut::<u32, u8>(&mut arena);
    let mut labels = vec![0u8; TINY.grid_voxels()];
    assert_eq!(run(&s, &s.image[1..], &mut arena[..need], &mut labels), Err(Error::WrongImageSize));
    assert_eq!(
        run(&s, &s.image, &mut arena[..need], &mut labels[1..]),
        Err(Error::WrongOutputSize)
    );
    assert_eq!(run(&s, &s.image, &mut arena[..need - 1], &mut labels), Err(Error::ArenaTooSmall));
    assert_eq!(
        run(&s, &s.image, &mut arena[1..need + 1], &mut labels),
        Err(Error::ArenaMisaligned)
    );
    // A vocabulary folded with another model.
    let other = Aligned::from_bytes(&vocab_blob(&["a", "b"], 32, None, false));
    let w = Weights::parse(s.model.bytes()).expect("w");
    let v = Vocab::parse(other.bytes(), &TINY).expect("v");
    let c = Calibration::parse(s.calib.bytes(), &TINY).expect("c");
    assert_eq!(
        infer(&w, &s.image, &c, &v, &mut arena[..need], &mut labels),
        Err(Error::VocabModelMismatch)
    );
    // Exactly the plan's bytes are enough.
    assert_eq!(run(&s, &s.image, &mut arena[..need], &mut labels).map(|x| x.arena_bytes), Ok(need));
}

/// Fill the arena with a pattern, run, and find the highest byte the pass wrote.
fn highest_written(s: &Setup, nc: usize) -> usize {
    const PATTERN: u8 = 0xA5;
    let mut arena = vec![0u32; (ARENA_BYTES + 4096) / 4];
    let arena = bytemuck::cast_slice_mut::<u32, u8>(&mut arena);
    arena.fill(PATTERN);
    let mut labels = vec![0u8; TINY.grid_voxels()];
    let summary = run(s, &s.image, arena, &mut labels).expect("inference");
    assert_eq!(summary.arena_bytes, plan(nc).peak);
    arena.iter().rposition(|&b| b != PATTERN).map_or(0, |i| i + 1)
}

#[test]
fn the_plan_is_what_the_code_touches() {
    for extra in [0, 10] {
        let s = setup(extra);
        let nc = 6 + extra;
        let peak = plan(nc).peak;
        let top = highest_written(&s, nc);
        println!("nc {nc}: plan peak {peak} bytes, highest byte written {top}");
        // The last f32 of the peak buffer is written; a byte of it may equal the pattern.
        assert!(top <= peak && top + 4 > peak, "nc {nc}: wrote up to {top}, plan peak {peak}");
    }
    assert_eq!(plan(16).peak, ARENA_BYTES);
}
