//! Links the firmware's inference path (the three parsers and `infer_int8_in_arena`) and every
//! entry point of the C API (`o3n-capi`; the f32 ones exist on hosted targets only) with a panic handler that references an undefined
//! symbol, so the link succeeds only when no panic is reachable from them. The inputs are
//! opaque to the optimiser (`black_box`), so nothing is folded away.
#![no_std]
#![no_main]

use core::hint::black_box;

// The panic handler is o3n-capi's `panic-probe` one: it calls `o3n_core_reached_a_panic`,
// defined nowhere.
use o3n_capi as _;

static BLOBS: [u8; 4096] = [0; 4096];

fn run(weights: &[u8], cal: &[u8], vocab: &[u8], arena: &mut [u8]) -> u8 {
    use o3n_core::qpipeline::{frame_slot, infer_int8_in_arena};
    let Ok(w) = o3n_core::qweights::QWeights::parse(weights) else { return 1 };
    let Ok(c) = o3n_core::Calibration::parse(cal, &o3n_core::TINY) else { return 2 };
    let Ok(v) = o3n_core::Vocab::parse(vocab, &o3n_core::TINY) else { return 3 };
    if let Ok(frame) = frame_slot(&v, arena) {
        frame.fill(black_box(0));
    }
    match infer_int8_in_arena(&w, &c, &v, arena, &mut ()) {
        Ok((_, labels)) => labels.first().copied().unwrap_or(0),
        Err(_) => 4,
    }
}

/// Every C entry point, on pointers the optimiser cannot see through.
fn c_api(blob: *const u8, len: usize, arena: *mut u8, alen: usize) -> i32 {
    use o3n_capi::*;
    use o3n_core::Error;
    let h = black_box(arena);
    let m = h.cast::<O3nModel>();
    let (c, v) = (h.cast::<O3nCalibration>(), h.cast::<O3nVocab>());
    let u = black_box(h.cast::<u8>());
    let mut s = 0;
    let mut out: *const u8 = core::ptr::null();
    let mut slot: *mut u8 = core::ptr::null_mut();
    let mut n = 0u32;
    let opts = black_box(h.cast::<O3nRunOptions>().cast_const());
    // SAFETY: never runs (the probe is linked, not executed); the calls only have to exist.
    unsafe {
        s |= o3n_model_open(m, blob, len) as i32;
        s |= o3n_calibration_open(c, blob, len) as i32;
        s |= o3n_vocab_open(v, blob, len) as i32;
        s |= o3n_vocab_entries(v, &mut n) as i32;
        s |= o3n_frame_slot(v, u, alen, &mut slot) as i32;
        s |= o3n_run_in_arena(m, c, v, u, alen, &mut out, opts) as i32;
        s |= o3n_run(m, c, v, blob, len, u, alen, u, alen, opts) as i32;
    }
    let code = black_box(s);
    let strings = [o3n_status_message(code), o3n_block_name(n), o3n_version()];
    let sizes = o3n_arena_bytes(n).wrapping_add(o3n_arena_bytes_f32(n));
    black_box((strings, sizes, out, slot, o3n_capi::O3nStatus::from(black_box(Error::Internal))));
    code
}

/// The entry point (the probe is linked, never run: the arena's size does not matter).
#[no_mangle]
pub extern "C" fn _start() -> ! {
    let blobs: &[u8] = black_box(&BLOBS[..]);
    let mut arena = [0u8; 64];
    black_box(run(blobs, blobs, blobs, black_box(&mut arena[..])));
    black_box(c_api(blobs.as_ptr(), blobs.len(), arena.as_mut_ptr(), arena.len()));
    loop {}
}
