//! The C boundary's own checks, called as C calls them (raw pointers): null pointers,
//! misaligned and unopened handles, handles of another kind, short and overlapping buffers,
//! blobs the core rejects. None needs a valid model, so Miri runs them all
//! (`tests/miri.sh`); the passes themselves are tested in `tests/tests/capi_passes.rs`.

use core::ffi::CStr;
use core::ptr::{null, null_mut};

use crate::handle::{disjoint, Region};
use crate::*;

fn zeroed<T>() -> std::boxed::Box<T> {
    // SAFETY: every handle struct is an array of u64, for which all-zero bytes are valid.
    unsafe { std::boxed::Box::new(core::mem::zeroed()) }
}

/// A 16-byte aligned blob of `n` bytes of `fill`.
fn blob(n: usize, fill: u8) -> std::vec::Vec<u128> {
    std::vec![u128::from_ne_bytes([fill; 16]); n.div_ceil(16)]
}

fn as_bytes(b: &[u128]) -> &[u8] {
    bytemuck::cast_slice(b)
}

#[test]
fn every_open_rejects_null_pointers() {
    let b = blob(64, 0);
    let p = as_bytes(&b).as_ptr();
    let (mut m, mut f, mut c, mut v) = (
        zeroed::<O3nModel>(),
        zeroed::<O3nModelF32>(),
        zeroed::<O3nCalibration>(),
        zeroed::<O3nVocab>(),
    );
    // SAFETY: the pointers are null or point to live buffers of the sizes passed, as the
    // functions' contracts ask.
    unsafe {
        assert_eq!(o3n_model_open(null_mut(), p, 64), O3nStatus::NullPointer);
        assert_eq!(o3n_model_open(&mut *m, null(), 64), O3nStatus::NullPointer);
        assert_eq!(o3n_model_f32_open(null_mut(), p, 64), O3nStatus::NullPointer);
        assert_eq!(o3n_model_f32_open(&mut *f, null(), 64), O3nStatus::NullPointer);
        assert_eq!(o3n_calibration_open(null_mut(), p, 64), O3nStatus::NullPointer);
        assert_eq!(o3n_calibration_open(&mut *c, null(), 64), O3nStatus::NullPointer);
        assert_eq!(o3n_vocab_open(null_mut(), p, 64), O3nStatus::NullPointer);
        assert_eq!(o3n_vocab_open(&mut *v, null(), 64), O3nStatus::NullPointer);
    }
}

#[test]
fn blobs_the_core_rejects_give_its_errors_and_leave_the_handle_closed() {
    let (mut m, mut v) = (zeroed::<O3nModel>(), zeroed::<O3nVocab>());
    let garbage = blob(256, 0xA5);
    let g = as_bytes(&garbage);
    // SAFETY: live buffers of the sizes passed.
    unsafe {
        assert_eq!(o3n_model_open(&mut *m, g.as_ptr(), 8), O3nStatus::Truncated);
        assert_eq!(o3n_model_open(&mut *m, g.as_ptr(), g.len()), O3nStatus::BadMagic);
        assert_eq!(o3n_vocab_open(&mut *v, g.as_ptr(), g.len()), O3nStatus::BadMagic);
        // A blob of the wrong kind for the handle.
        let mut magic = blob(256, 0);
        as_bytes_mut(&mut magic)[..4].copy_from_slice(b"O3NV");
        let mm = as_bytes(&magic);
        assert_ne!(o3n_model_open(&mut *m, mm.as_ptr(), mm.len()), O3nStatus::Ok);
        // The failed opens left both closed.
        let mut n = 7u32;
        assert_eq!(o3n_vocab_entries(&*v, &mut n), O3nStatus::NotOpen);
        assert_eq!(n, 7, "nothing written on an error");
        // A length past isize::MAX is refused before any slice is made.
        assert_eq!(o3n_model_open(&mut *m, g.as_ptr(), usize::MAX), O3nStatus::ShortBuffer);
    }
}

fn as_bytes_mut(b: &mut [u128]) -> &mut [u8] {
    bytemuck::cast_slice_mut(b)
}

#[test]
fn handles_must_be_aligned_open_and_of_their_kind() {
    // A handle 4 bytes off its alignment.
    let mut words = std::vec![0u64; O3N_MODEL_WORDS + 1];
    let off = words.as_mut_ptr().cast::<u8>().wrapping_add(4).cast::<O3nModel>();
    let b = blob(64, 0);
    let p = as_bytes(&b).as_ptr();
    let (m, c, v) = (zeroed::<O3nModel>(), zeroed::<O3nCalibration>(), zeroed::<O3nVocab>());
    let mut arena = blob(1024, 0);
    let a = as_bytes_mut(&mut arena);
    let mut labels = std::vec![0u8; O3N_LABELS_BYTES];
    let mut out: *const u8 = null();
    // SAFETY: `off` points into `words` with room for an O3nModel; the rest are live buffers
    // of the sizes passed.
    unsafe {
        assert_eq!(o3n_model_open(off, p, 64), O3nStatus::MisalignedBuffer);
        let run = |m: *const O3nModel,
                   c: *const O3nCalibration,
                   v: *const O3nVocab,
                   a: &mut [u8],
                   l: &mut [u8]| {
            o3n_run(m, c, v, p, 64, a.as_mut_ptr(), a.len(), l.as_mut_ptr(), l.len(), null())
        };
        assert_eq!(run(off, &*c, &*v, a, &mut labels), O3nStatus::MisalignedBuffer);
        // Zeroed handles were never opened.
        assert_eq!(run(&*m, &*c, &*v, a, &mut labels), O3nStatus::NotOpen);
        assert_eq!(
            o3n_run_in_arena(&*m, &*c, &*v, a.as_mut_ptr(), a.len(), &mut out, null()),
            O3nStatus::NotOpen
        );
        assert_eq!(out, null(), "nothing written on an error");
        // A handle of another kind, cast as C can: its tag is not a model's.
        let mut fake = zeroed::<O3nModel>();
        let vtag = u32::from_le_bytes(*b"o3nV");
        fake.opaque[0] = u64::from(vtag);
        assert_eq!(run(&*fake, &*c, &*v, a, &mut labels), O3nStatus::NotOpen);
        // Null handles, in argument order.
        assert_eq!(run(null(), &*c, &*v, a, &mut labels), O3nStatus::NullPointer);
        let mut slot: *mut u8 = null_mut();
        assert_eq!(o3n_frame_slot(&*v, a.as_mut_ptr(), a.len(), &mut slot), O3nStatus::NotOpen);
        assert_eq!(
            o3n_frame_slot(null(), a.as_mut_ptr(), a.len(), &mut slot),
            O3nStatus::NullPointer
        );
        assert_eq!(o3n_vocab_entries(null(), null_mut()), O3nStatus::NullPointer);
    }
}

#[test]
fn overlapping_regions_are_found_and_empty_ones_never_overlap() {
    let r = |start: usize, len: usize| Region::of(start as *const u8, len);
    assert!(disjoint(&[r(0, 10), r(10, 5)], &[r(15, 1)]).is_ok());
    assert_eq!(disjoint(&[r(0, 10), r(9, 5)], &[]), Err(O3nStatus::OverlappingBuffers));
    assert_eq!(disjoint(&[r(100, 10)], &[r(0, 101)]), Err(O3nStatus::OverlappingBuffers));
    assert_eq!(disjoint(&[r(100, 10)], &[r(105, 1)]), Err(O3nStatus::OverlappingBuffers));
    assert!(disjoint(&[r(100, 0)], &[r(0, 1000)]).is_ok());
    assert!(disjoint(&[r(usize::MAX - 4, 10)], &[r(0, 4)]).is_ok(), "no wrap-around");
    // Elements count in bytes.
    assert_eq!(
        disjoint(&[Region::of(16 as *const u32, 2)], &[r(23, 1)]),
        Err(O3nStatus::OverlappingBuffers)
    );
}

#[test]
fn arena_sizes_are_the_cores_plans() {
    assert_eq!(o3n_arena_bytes(0), 0);
    assert_eq!(o3n_arena_bytes(17), 0);
    assert_eq!(o3n_arena_bytes(u32::MAX), 0);
    assert_eq!(o3n_arena_bytes(16), O3N_ARENA_BYTES);
    assert_eq!(o3n_arena_bytes_f32(16), O3N_ARENA_BYTES_F32);
    assert_eq!(o3n_arena_bytes_f32(0), 0);
    let small = O3N_SMALL_VOCAB_ENTRIES as u32;
    assert_eq!(o3n_arena_bytes(small), O3N_ARENA_BYTES_SMALL_VOCAB);
    // (Miri interprets the plan packing slowly: three lengths there.)
    let all: std::vec::Vec<u32> = (1..=16).collect();
    let lengths: &[u32] = if cfg!(miri) { &[1, 6, 16] } else { &all };
    for &n in lengths {
        let nc = n as usize;
        assert_eq!(o3n_arena_bytes(n), o3n_core::plan::qplan(nc).peak);
        assert_eq!(o3n_arena_bytes_f32(n), o3n_core::plan::plan(nc).peak);
        assert!(o3n_arena_bytes(n) <= O3N_ARENA_BYTES);
        if n <= small {
            assert!(o3n_arena_bytes(n) <= O3N_ARENA_BYTES_SMALL_VOCAB);
        }
    }
}

#[test]
fn names_and_version_are_static_c_strings() {
    // SAFETY: both return static NUL-terminated strings (or null, checked).
    unsafe {
        let v = CStr::from_ptr(o3n_version()).to_str().unwrap();
        assert_eq!(v, env!("CARGO_PKG_VERSION"));
        for id in 0..O3N_BLOCK_COUNT {
            let n = CStr::from_ptr(o3n_block_name(id)).to_str().unwrap();
            assert_eq!(&n[..2], &std::format!("{:02}", n[..2].parse::<u32>().unwrap()));
        }
        let logits = CStr::from_ptr(o3n_block_name(O3N_BLOCK_OCCUPANCY_LOGITS));
        assert_eq!(logits.to_str().unwrap(), "09_occupancy_logits");
        assert!(o3n_block_name(O3N_BLOCK_COUNT).is_null());
        assert!(o3n_block_name(u32::MAX).is_null());
    }
}
