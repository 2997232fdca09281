//! The passes through the C API, called as C calls them, against the core called from Rust on
//! the same blobs (the demo's int8 model, the reference checkpoint's f32 model, the first
//! golden case): the same labels and logits, every block reported once and in order, and each
//! bad buffer of a real call refused with its status.

#![allow(unsafe_code)] // calls the C entry points as C does (each block says why it is sound)
#![deny(clippy::undocumented_unsafe_blocks)]

use std::ffi::{c_void, CStr};
use std::ops::ControlFlow;
use std::ptr::{null, null_mut};
use std::sync::OnceLock;

use o3n_capi::*;
use o3n_core::qops::QParams;
use o3n_core::{Calibration, Observer, Vocab, TINY};
use o3n_host::blob::Aligned;
use o3n_tests::{case_calibration, case_dirs, case_vocab, checkpoint_bytes};

/// The blobs of the first golden case, made once.
struct Blobs {
    int8: Aligned,
    f32: Aligned,
    cal: Aligned,
    vocab: Aligned,
    vocab_f32: Aligned,
    image: Vec<u8>,
}

fn blobs() -> &'static Blobs {
    static B: OnceLock<Blobs> = OnceLock::new();
    B.get_or_init(|| {
        let dir = &case_dirs()[0];
        // The committed demo model (no calibration run here: this suite stays quick).
        let demo = o3n_tests::repo_dir().join("host/demo/o3n-tiny-int8.o3n");
        let int8 = std::fs::read(&demo).expect("host/demo/o3n-tiny-int8.o3n");
        let f32 = o3n_host::convert::convert_f32(&checkpoint_bytes()).expect("f32 conversion");
        let (names, text) = case_vocab(dir);
        let vocab = o3n_host::vocab::compile(&int8, &names, &text).expect("vocab").bytes;
        let vocab_f32 = o3n_host::vocab::compile(&f32, &names, &text).expect("vocab").bytes;
        let cal = o3n_host::calib::to_blob(&case_calibration(dir)).expect("calibration");
        Blobs {
            int8: Aligned::from_bytes(&int8),
            f32: Aligned::from_bytes(&f32),
            cal: Aligned::from_bytes(&cal),
            vocab: Aligned::from_bytes(&vocab),
            vocab_f32: Aligned::from_bytes(&vocab_f32),
            image: o3n_host::image_io::read_rgb_exact(&dir.join("image.png"), TINY.image)
                .expect("image"),
        }
    })
}

fn zeroed<T>() -> Box<T> {
    // SAFETY: every handle struct is an array of u64, for which all-zero bytes are valid.
    unsafe { Box::new(std::mem::zeroed()) }
}

/// The three handles of the int8 pass, opened through the C API.
struct Open {
    model: Box<O3nModel>,
    cal: Box<O3nCalibration>,
    vocab: Box<O3nVocab>,
}

fn open() -> Open {
    let b = blobs();
    let mut o = Open { model: zeroed(), cal: zeroed(), vocab: zeroed() };
    // SAFETY: live handles; the blobs are 'static.
    unsafe {
        let (m, c, v) = (b.int8.bytes(), b.cal.bytes(), b.vocab.bytes());
        assert_eq!(o3n_model_open(&mut *o.model, m.as_ptr(), m.len()), O3nStatus::Ok);
        assert_eq!(o3n_calibration_open(&mut *o.cal, c.as_ptr(), c.len()), O3nStatus::Ok);
        assert_eq!(o3n_vocab_open(&mut *o.vocab, v.as_ptr(), v.len()), O3nStatus::Ok);
    }
    o
}

fn arena(bytes: usize) -> Vec<u128> {
    vec![0u128; bytes.div_ceil(16)]
}

/// The core's int8 pass from Rust: labels and logits.
fn core_int8() -> (Vec<u8>, Vec<i8>) {
    struct Keep(Vec<i8>);
    impl Observer for Keep {
        fn qblock(
            &mut self,
            n: &'static str,
            _: &[usize],
            d: &[i8],
            _: QParams,
        ) -> ControlFlow<()> {
            if n == "09_occupancy_logits" {
                self.0 = d.to_vec();
            }
            ControlFlow::Continue(())
        }
    }
    let b = blobs();
    let w = o3n_core::qweights::QWeights::parse(b.int8.bytes()).unwrap();
    let c = Calibration::parse(b.cal.bytes(), &TINY).unwrap();
    let v = Vocab::parse(b.vocab.bytes(), &TINY).unwrap();
    let mut a = arena(O3N_ARENA_BYTES);
    let mut labels = vec![0u8; O3N_LABELS_BYTES];
    let mut keep = Keep(Vec::new());
    o3n_core::qpipeline::infer_int8_observed(
        &w,
        &b.image,
        &c,
        &v,
        bytemuck::cast_slice_mut(&mut a),
        &mut labels,
        &mut keep,
    )
    .unwrap();
    (labels, keep.0)
}

/// What the callback saw: (id, name, elements, dtype) per block.
#[derive(Default)]
struct Seen {
    blocks: Vec<(u32, String, usize, O3nDtype)>,
    stop_at: Option<u32>,
}

unsafe extern "C" fn on_block(user: *mut c_void, block: *const O3nBlock) -> i32 {
    // SAFETY: `user` is the &mut Seen the test passed; `block` is valid during the call.
    let (seen, b) = unsafe { (&mut *user.cast::<Seen>(), &*block) };
    // SAFETY: the name is a static C string.
    let name = unsafe { CStr::from_ptr(b.name) }.to_str().unwrap().to_string();
    seen.blocks.push((b.id, name, b.len, b.dtype));
    i32::from(seen.stop_at == Some(b.id))
}

#[test]
fn the_int8_pass_gives_the_cores_bits_and_reports_every_block_in_order() {
    let b = blobs();
    let h = open();
    let (want_labels, want_logits) = core_int8();
    let mut a = arena(O3N_ARENA_BYTES);
    let a = bytemuck::cast_slice_mut::<u128, u8>(&mut a);
    let mut labels = vec![0u8; O3N_LABELS_BYTES];
    let mut logits = vec![0i8; O3N_LOGITS_LEN];
    let mut report = O3nRunReport::default();
    let mut seen = Seen::default();
    let opts = O3nRunOptions {
        on_block: Some(on_block),
        user: (&raw mut seen).cast(),
        logits: logits.as_mut_ptr().cast(),
        logits_len: logits.len(),
        report: &mut report,
    };
    // SAFETY: live, disjoint buffers of the sizes passed.
    let s = unsafe {
        o3n_run(
            &*h.model,
            &*h.cal,
            &*h.vocab,
            b.image.as_ptr(),
            b.image.len(),
            a.as_mut_ptr(),
            a.len(),
            labels.as_mut_ptr(),
            labels.len(),
            &opts,
        )
    };
    assert_eq!(s, O3nStatus::Ok);
    assert_eq!(labels, want_labels);
    assert_eq!(logits, want_logits);
    let entries = case_vocab(&case_dirs()[0]).0.len();
    assert_eq!(report.arena_bytes, o3n_arena_bytes(entries as u32));
    assert_eq!(report.blocks, O3N_BLOCK_COUNT);
    assert!(report.logits_scale > 0.0);
    let ids: Vec<u32> = seen.blocks.iter().map(|s| s.0).collect();
    assert_eq!(ids, (0..O3N_BLOCK_COUNT).collect::<Vec<_>>(), "every block once, in id order");
    for (id, name, len, dtype) in &seen.blocks {
        // SAFETY: a static C string for every id below O3N_BLOCK_COUNT.
        let n = unsafe { CStr::from_ptr(o3n_block_name(*id)) }.to_str().unwrap();
        assert_eq!(n, name);
        assert_eq!(*dtype, O3nDtype::I8);
        assert!(*len > 0);
    }
    assert_eq!(seen.blocks[O3N_BLOCK_OCCUPANCY_LOGITS as usize].2, O3N_LOGITS_LEN);

    // The firmware's route: the frame written into the arena's slot.
    let mut b2 = arena(O3N_ARENA_BYTES);
    let b2 = bytemuck::cast_slice_mut::<u128, u8>(&mut b2);
    let mut slot: *mut u8 = null_mut();
    let mut out: *const u8 = null();
    // SAFETY: live buffers; the slot lies in the arena and holds O3N_IMAGE_BYTES.
    unsafe {
        let s = o3n_frame_slot(&*h.vocab, b2.as_mut_ptr(), b2.len(), &mut slot);
        assert_eq!(s, O3nStatus::Ok);
        std::ptr::copy_nonoverlapping(b.image.as_ptr(), slot, O3N_IMAGE_BYTES);
        let s = o3n_run_in_arena(
            &*h.model,
            &*h.cal,
            &*h.vocab,
            b2.as_mut_ptr(),
            b2.len(),
            &mut out,
            null(),
        );
        assert_eq!(s, O3nStatus::Ok);
        let range = b2.as_ptr_range();
        assert!(range.contains(&out), "the labels are in the arena");
        assert_eq!(std::slice::from_raw_parts(out, O3N_LABELS_BYTES), &want_labels[..]);
    }
}

#[test]
fn the_f32_pass_gives_the_cores_bits() {
    let b = blobs();
    let (mut m, h) = (zeroed::<O3nModelF32>(), open());
    let mut v = zeroed::<O3nVocab>();
    let w = o3n_core::Weights::parse(b.f32.bytes()).unwrap();
    let c = Calibration::parse(b.cal.bytes(), &TINY).unwrap();
    let vv = Vocab::parse(b.vocab_f32.bytes(), &TINY).unwrap();
    let mut a = arena(O3N_ARENA_BYTES_F32);
    let a = bytemuck::cast_slice_mut::<u128, u8>(&mut a);
    let mut want = vec![0u8; O3N_LABELS_BYTES];
    o3n_core::infer(&w, &b.image, &c, &vv, a, &mut want).unwrap();
    let mut labels = vec![0u8; O3N_LABELS_BYTES];
    let mut logits = vec![0f32; O3N_LOGITS_LEN];
    let opts = O3nRunOptions {
        on_block: None,
        user: null_mut(),
        logits: logits.as_mut_ptr().cast(),
        logits_len: logits.len(),
        report: null_mut(),
    };
    // SAFETY: live, disjoint buffers of the sizes passed.
    unsafe {
        let (f, vb) = (b.f32.bytes(), b.vocab_f32.bytes());
        assert_eq!(o3n_model_f32_open(&mut *m, f.as_ptr(), f.len()), O3nStatus::Ok);
        assert_eq!(o3n_vocab_open(&mut *v, vb.as_ptr(), vb.len()), O3nStatus::Ok);
        let s = o3n_run_f32(
            &*m,
            &*h.cal,
            &*v,
            b.image.as_ptr(),
            b.image.len(),
            a.as_mut_ptr(),
            a.len(),
            labels.as_mut_ptr(),
            labels.len(),
            &opts,
        );
        assert_eq!(s, O3nStatus::Ok);
        // The int8 vocabulary with the f32 model, and the int8 blob as an f32 model.
        let s = o3n_run_f32(
            &*m,
            &*h.cal,
            &*h.vocab,
            b.image.as_ptr(),
            b.image.len(),
            a.as_mut_ptr(),
            a.len(),
            labels.as_mut_ptr(),
            labels.len(),
            null(),
        );
        assert_eq!(s, O3nStatus::VocabModelMismatch);
        let q = b.int8.bytes();
        let mut m2 = zeroed::<O3nModelF32>();
        assert_eq!(o3n_model_f32_open(&mut *m2, q.as_ptr(), q.len()), O3nStatus::WrongPrecision);
    }
    assert_eq!(labels, want);
    assert!(logits.iter().any(|&l| l != 0.0));
}

#[test]
fn each_bad_buffer_of_a_real_call_gets_its_status() {
    let b = blobs();
    let h = open();
    let mut a = arena(O3N_ARENA_BYTES + 16);
    let a = bytemuck::cast_slice_mut::<u128, u8>(&mut a);
    let mut labels = vec![0u8; O3N_LABELS_BYTES + 1];
    let mut logits = vec![0i8; O3N_LOGITS_LEN];
    let img = &b.image;
    let run = |a: &mut [u8],
               alen: usize,
               img_len: usize,
               l: *mut u8,
               llen: usize,
               o: *const O3nRunOptions| {
        // SAFETY: live buffers of at least the sizes passed (or overlapping on purpose, which
        // the call checks before any access).
        unsafe {
            o3n_run(
                &*h.model,
                &*h.cal,
                &*h.vocab,
                img.as_ptr(),
                img_len,
                a.as_mut_ptr(),
                alen,
                l,
                llen,
                o,
            )
        }
    };
    let n = O3N_ARENA_BYTES;
    let lp = labels.as_mut_ptr();
    assert_eq!(run(a, n, img.len() - 1, lp, O3N_LABELS_BYTES, null()), O3nStatus::WrongImageSize);
    assert_eq!(run(a, n, img.len(), lp, O3N_LABELS_BYTES + 1, null()), O3nStatus::WrongOutputSize);
    let need = o3n_arena_bytes(6);
    assert_eq!(run(a, need - 1, img.len(), lp, O3N_LABELS_BYTES, null()), O3nStatus::ArenaTooSmall);
    assert_eq!(
        run(&mut a[1..], n, img.len(), lp, O3N_LABELS_BYTES, null()),
        O3nStatus::ArenaMisaligned
    );
    assert_eq!(run(a, n, img.len(), null_mut(), O3N_LABELS_BYTES, null()), O3nStatus::NullPointer);
    // The labels inside the arena.
    let inside = a[100..].as_mut_ptr();
    assert_eq!(
        run(a, n, img.len(), inside, O3N_LABELS_BYTES, null()),
        O3nStatus::OverlappingBuffers
    );
    let mut opts = O3nRunOptions {
        on_block: None,
        user: null_mut(),
        logits: logits.as_mut_ptr().cast(),
        logits_len: O3N_LOGITS_LEN - 1,
        report: null_mut(),
    };
    assert_eq!(run(a, n, img.len(), lp, O3N_LABELS_BYTES, &opts), O3nStatus::ShortBuffer);
    // The logits over the labels.
    opts.logits_len = O3N_LOGITS_LEN;
    opts.logits = lp.cast();
    assert_eq!(run(a, n, img.len(), lp, O3N_LABELS_BYTES, &opts), O3nStatus::OverlappingBuffers);
    // A callback that stops the pass after block 3.
    let mut seen = Seen { stop_at: Some(3), ..Seen::default() };
    let opts = O3nRunOptions {
        on_block: Some(on_block),
        user: (&raw mut seen).cast(),
        logits: null_mut(),
        logits_len: 0,
        report: null_mut(),
    };
    assert_eq!(run(a, n, img.len(), lp, O3N_LABELS_BYTES, &opts), O3nStatus::Stopped);
    assert_eq!(seen.blocks.len(), 4);
    // A good call after all of them.
    assert_eq!(run(a, n, img.len(), lp, O3N_LABELS_BYTES, null()), O3nStatus::Ok);
    assert_eq!(&labels[..O3N_LABELS_BYTES], &core_int8().0[..]);
}
