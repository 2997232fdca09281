//! `o3n-capi`: the C API of the O3N core (`include/o3n.h`, generated from this crate by
//! cbindgen; `docs/C-API.md` is the guide).
//!
//! The C caller owns every byte: the blobs (flash or RAM), the handle structs the blobs are
//! opened into, the arena, the image and the outputs. Nothing here allocates. A handle holds
//! the core's validated, zero-copy view of its blob ([`o3n_core::qweights::QWeights`],
//! [`o3n_core::Calibration`], [`o3n_core::Vocab`], [`o3n_core::Weights`]), so a blob is
//! validated once, when it is opened, and each frame only checks the buffers it is given.
//!
//! Every pointer is checked before use (null, alignment, length, and that the buffers a pass
//! writes do not overlap what it reads); the only `unsafe` of the product lives in this crate,
//! each block with a `// SAFETY:` comment (`clippy::undocumented_unsafe_blocks` is denied).
//!
//! The crate is `no_std`. On a hosted target the staticlib also links `std`, which supplies
//! the panic handler a host C program needs; on bare metal the `panic-handler` feature
//! supplies one, and `tests/panic-sites.sh` proves with the `panic-probe` feature that no
//! panic is reachable from the entry points.
#![no_std]
#![allow(unsafe_code)] // the C boundary: every block documented (the lints below)
#![deny(unsafe_op_in_unsafe_fn, clippy::undocumented_unsafe_blocks, missing_docs)]

#[cfg(any(test, not(target_os = "none")))]
extern crate std;

mod handle;
mod run;
mod status;

#[cfg(all(target_os = "none", any(feature = "panic-handler", feature = "panic-probe")))]
mod panic;
#[cfg(all(target_os = "none", not(any(feature = "panic-handler", feature = "panic-probe"))))]
compile_error!(
    "o3n-capi for a bare-metal target is a staticlib for C, which needs a panic handler: \
     enable the `panic-handler` feature (capi/CMakeLists.txt does)"
);
#[cfg(test)]
mod tests;

#[cfg(not(target_os = "none"))]
pub use handle::o3n_model_f32_open;
pub use handle::{
    o3n_calibration_open, o3n_model_open, o3n_vocab_entries, o3n_vocab_open, O3nCalibration,
    O3nModel, O3nModelF32, O3nVocab, O3N_MODEL_F32_WORDS, O3N_MODEL_WORDS, O3N_SMALL_HANDLE_WORDS,
};
#[cfg(not(target_os = "none"))]
pub use run::o3n_run_f32;
pub use run::{
    o3n_block_name, o3n_frame_slot, o3n_run, o3n_run_in_arena, O3nBlock, O3nBlockFn, O3nDtype,
    O3nRunOptions, O3nRunReport, O3N_BLOCK_COUNT, O3N_BLOCK_OCCUPANCY_LOGITS,
};
pub use status::{o3n_status_message, O3nStatus};

use o3n_core::plan::{plan, qplan, qplan_of, ARENA_BYTES, QARENA_BYTES};
use o3n_core::TINY;

/// Arena bytes the int8 pass needs for any vocabulary (up to 16 entries); 16-byte aligned
/// buffers of this size always suffice. [`o3n_arena_bytes`] gives the exact need of a
/// vocabulary length.
pub const O3N_ARENA_BYTES: usize = 884_736;
/// Vocabulary entries of the small-vocabulary arena, [`O3N_ARENA_BYTES_SMALL_VOCAB`]: the
/// SPEC's memory target (section 12), an int8 arena that fits one 512 KiB RAM region (an
/// STM32H7's AXI SRAM) at six entries. The Rust firmware's arena is this one.
pub const O3N_SMALL_VOCAB_ENTRIES: usize = 6;
/// Arena bytes the int8 pass needs for every vocabulary of 1 to [`O3N_SMALL_VOCAB_ENTRIES`]
/// entries (`o3n_arena_bytes(O3N_SMALL_VOCAB_ENTRIES)`, as a constant for a static array); at
/// most 512 KiB. A firmware that opens no longer vocabulary can size its arena so instead of
/// [`O3N_ARENA_BYTES`]; a longer vocabulary then gets `O3N_STATUS_ARENA_TOO_SMALL`.
pub const O3N_ARENA_BYTES_SMALL_VOCAB: usize = 503_296;
/// Arena bytes the f32 pass ([`o3n_run_f32`], host golden tests) needs for any vocabulary.
pub const O3N_ARENA_BYTES_F32: usize = 3_579_904;
/// Width of the input image (the ERP band), pixels.
pub const O3N_IMAGE_WIDTH: usize = 384;
/// Height of the input image, pixels.
pub const O3N_IMAGE_HEIGHT: usize = 96;
/// Bytes of one input image: RGB888, row-major, `O3N_IMAGE_HEIGHT x O3N_IMAGE_WIDTH x 3`.
pub const O3N_IMAGE_BYTES: usize = 110_592;
/// Output grid X (forward), voxels.
pub const O3N_GRID_X: usize = 64;
/// Output grid Y, voxels.
pub const O3N_GRID_Y: usize = 64;
/// Output grid Z (height), voxels.
pub const O3N_GRID_Z: usize = 8;
/// Bytes of the labels: one `uint8_t` per voxel, x-major, z fastest.
pub const O3N_LABELS_BYTES: usize = 32_768;
/// Classes of the occupancy head (empty, three base classes, unknown).
pub const O3N_OCCUPANCY_CLASSES: usize = 5;
/// Elements of the occupancy logits ([`O3nRunOptions::logits`]): classes x voxels,
/// channel-first.
pub const O3N_LOGITS_LEN: usize = 163_840;
/// Most vocabulary entries.
pub const O3N_MAX_VOCAB: usize = 16;
/// The label of an empty voxel.
pub const O3N_LABEL_EMPTY: u8 = 255;
/// The label of an occupied voxel that no vocabulary entry names.
pub const O3N_LABEL_UNNAMED: u8 = 254;
/// Alignment, in bytes, that every handle struct needs (their `uint64_t` words give it in C).
pub const O3N_HANDLE_ALIGN: usize = 8;

// The literals above are what cbindgen writes into the header; they must be the core's.
const _: () = {
    assert!(O3N_ARENA_BYTES == QARENA_BYTES, "update O3N_ARENA_BYTES to the core's QARENA_BYTES");
    assert!(O3N_ARENA_BYTES_F32 == ARENA_BYTES, "update O3N_ARENA_BYTES_F32 to ARENA_BYTES");
    // The small-vocabulary arena: the plan's peak at O3N_SMALL_VOCAB_ENTRIES, within 512 KiB,
    // enough for every shorter vocabulary too.
    let small = qplan(O3N_SMALL_VOCAB_ENTRIES).peak;
    assert!(O3N_ARENA_BYTES_SMALL_VOCAB == small, "update O3N_ARENA_BYTES_SMALL_VOCAB to the plan");
    assert!(O3N_ARENA_BYTES_SMALL_VOCAB <= 512 * 1024, "the small arena must fit 512 KiB");
    assert!(O3N_ARENA_BYTES_SMALL_VOCAB % 16 == 0);
    let mut n = 1;
    while n < O3N_SMALL_VOCAB_ENTRIES {
        assert!(qplan(n).peak <= O3N_ARENA_BYTES_SMALL_VOCAB);
        n += 1;
    }
    assert!(O3N_IMAGE_HEIGHT == TINY.image[0] && O3N_IMAGE_WIDTH == TINY.image[1]);
    assert!(O3N_IMAGE_BYTES == TINY.image_bytes());
    assert!(O3N_GRID_X == TINY.grid[0] && O3N_GRID_Y == TINY.grid[1]);
    assert!(O3N_GRID_Z == TINY.grid[2] && O3N_LABELS_BYTES == TINY.grid_voxels());
    assert!(O3N_OCCUPANCY_CLASSES == TINY.occ_classes);
    assert!(O3N_LOGITS_LEN == TINY.occ_classes * TINY.grid_voxels());
    assert!(O3N_MAX_VOCAB == TINY.max_vocab);
    assert!(O3N_LABEL_EMPTY == o3n_core::merge::EMPTY);
    assert!(O3N_LABEL_UNNAMED == o3n_core::merge::UNNAMED);
};

/// The exact arena bytes the int8 pass needs for a vocabulary of `vocab_entries` entries
/// (1 to [`O3N_MAX_VOCAB`]); 0 for any other count.
#[no_mangle]
pub extern "C" fn o3n_arena_bytes(vocab_entries: u32) -> usize {
    match usize::try_from(vocab_entries) {
        Ok(n @ 1..=O3N_MAX_VOCAB) => qplan_of(n).map_or(0, |p| p.peak),
        _ => 0,
    }
}

/// The exact arena bytes the f32 pass needs for a vocabulary of `vocab_entries` entries
/// (1 to [`O3N_MAX_VOCAB`]); 0 for any other count.
#[no_mangle]
pub extern "C" fn o3n_arena_bytes_f32(vocab_entries: u32) -> usize {
    /// The f32 plans' peaks, packed at compile time (the core packs the int8 ones).
    static PEAKS: [usize; O3N_MAX_VOCAB + 1] = {
        let mut t = [0; O3N_MAX_VOCAB + 1];
        let mut n = 1;
        while n <= O3N_MAX_VOCAB {
            t[n] = plan(n).peak;
            n += 1;
        }
        t
    };
    match usize::try_from(vocab_entries) {
        Ok(n @ 1..=O3N_MAX_VOCAB) => PEAKS.get(n).copied().unwrap_or(0),
        _ => 0,
    }
}

/// The library's version, `MAJOR.MINOR.PATCH` (the crate's), as a static NUL-terminated
/// string.
#[no_mangle]
pub extern "C" fn o3n_version() -> *const core::ffi::c_char {
    const V: &core::ffi::CStr = match core::ffi::CStr::from_bytes_with_nul(
        concat!(env!("CARGO_PKG_VERSION"), "\0").as_bytes(),
    ) {
        Ok(v) => v,
        Err(_) => c"?",
    };
    V.as_ptr()
}
