//! The handles: caller-owned structs of documented size and alignment, each holding one
//! validated blob view (a [`Slot`]), and the checked access to caller memory that every entry
//! point uses.

use core::mem::{align_of, size_of};

use o3n_core::qweights::QWeights;
use o3n_core::{Calibration, Error, Vocab, Weights, TINY};

use crate::status::{status_of, O3nStatus};

// Handle sizes, in 8-byte words: what the core's views need on each pointer width, with room
// for the core to grow without an ABI change (checked below at compile time).

/// Words of an [`O3nModel`] (an int8 model's view: 4.7 KB on 32-bit targets, 9.4 KB on 64-bit).
#[cfg(target_pointer_width = "64")]
pub const O3N_MODEL_WORDS: usize = 1536;
/// Words of an [`O3nModel`] (an int8 model's view: 4.7 KB on 32-bit targets, 9.4 KB on 64-bit).
#[cfg(not(target_pointer_width = "64"))]
pub const O3N_MODEL_WORDS: usize = 768;
/// Words of an [`O3nModelF32`] (an f32 model's view: 3.3 KB on 32-bit targets, 6.5 KB on
/// 64-bit).
#[cfg(target_pointer_width = "64")]
pub const O3N_MODEL_F32_WORDS: usize = 1024;
/// Words of an [`O3nModelF32`] (an f32 model's view: 3.3 KB on 32-bit targets, 6.5 KB on
/// 64-bit).
#[cfg(not(target_pointer_width = "64"))]
pub const O3N_MODEL_F32_WORDS: usize = 512;
/// Words of an [`O3nCalibration`] or an [`O3nVocab`].
#[cfg(target_pointer_width = "64")]
pub const O3N_SMALL_HANDLE_WORDS: usize = 32;
/// Words of an [`O3nCalibration`] or an [`O3nVocab`].
#[cfg(not(target_pointer_width = "64"))]
pub const O3N_SMALL_HANDLE_WORDS: usize = 16;

/// An open int8 model blob (`o3n_model_open`). Opaque: declare it (static storage, or
/// zero-initialised), open it, pass its address. It borrows the blob: keep the blob's bytes
/// valid and unchanged while the handle is used. Nothing to close.
#[repr(C)]
pub struct O3nModel {
    /// Opaque to the caller.
    pub opaque: [u64; O3N_MODEL_WORDS],
}

/// An open f32 model blob (`o3n_model_f32_open`), for host golden tests. As [`O3nModel`].
#[repr(C)]
pub struct O3nModelF32 {
    /// Opaque to the caller.
    pub opaque: [u64; O3N_MODEL_F32_WORDS],
}

/// An open calibration blob (`o3n_calibration_open`). As [`O3nModel`].
#[repr(C)]
pub struct O3nCalibration {
    /// Opaque to the caller.
    pub opaque: [u64; O3N_SMALL_HANDLE_WORDS],
}

/// An open vocabulary blob (`o3n_vocab_open`). As [`O3nModel`].
#[repr(C)]
pub struct O3nVocab {
    /// Opaque to the caller.
    pub opaque: [u64; O3N_SMALL_HANDLE_WORDS],
}

/// What a handle holds: a tag saying it is open and of which kind, the blob's place (for the
/// overlap checks of a pass) and the core's view of it.
#[repr(C)]
pub(crate) struct Slot<T> {
    tag: u32,
    pub(crate) blob: Region,
    pub(crate) view: T,
}

/// A caller buffer's address range (compared, never dereferenced).
#[derive(Clone, Copy)]
pub(crate) struct Region {
    start: usize,
    len: usize,
}

impl Region {
    pub(crate) fn of<T>(p: *const T, len: usize) -> Region {
        Region { start: p as usize, len: len.saturating_mul(size_of::<T>()) }
    }

    fn overlaps(self, o: Region) -> bool {
        self.len != 0
            && o.len != 0
            && self.start < o.start.saturating_add(o.len)
            && o.start < self.start.saturating_add(self.len)
    }
}

/// `Ok` when no region of `writes` overlaps another of `writes` or one of `reads`.
pub(crate) fn disjoint(writes: &[Region], reads: &[Region]) -> Result<(), O3nStatus> {
    for (i, w) in writes.iter().enumerate() {
        let others = writes.iter().skip(i + 1).chain(reads);
        if others.into_iter().any(|o| w.overlaps(*o)) {
            return Err(O3nStatus::OverlappingBuffers);
        }
    }
    Ok(())
}

/// A handle kind: its C struct, the view it holds and its tag.
pub(crate) trait Kind {
    /// The core's view of the blob.
    type View;
    /// The value of an open handle's first word.
    const TAG: u32;
}

impl Kind for O3nModel {
    type View = QWeights<'static>;
    const TAG: u32 = u32::from_le_bytes(*b"o3nQ");
}
impl Kind for O3nModelF32 {
    type View = Weights<'static>;
    const TAG: u32 = u32::from_le_bytes(*b"o3nF");
}
impl Kind for O3nCalibration {
    type View = Calibration<'static>;
    const TAG: u32 = u32::from_le_bytes(*b"o3nC");
}
impl Kind for O3nVocab {
    type View = Vocab<'static>;
    const TAG: u32 = u32::from_le_bytes(*b"o3nV");
}

/// Every slot fits its handle (size and alignment) on every target this builds for.
const fn fits<H: Kind>() -> bool {
    size_of::<Slot<H::View>>() <= size_of::<H>() && align_of::<Slot<H::View>>() <= align_of::<H>()
}
const _: () = assert!(fits::<O3nModel>() && fits::<O3nModelF32>());
const _: () = assert!(fits::<O3nCalibration>() && fits::<O3nVocab>());
const _: () = assert!(align_of::<O3nModel>() == crate::O3N_HANDLE_ALIGN);

/// A caller's `len` bytes at `p`, for reading.
///
/// # Safety
/// If `p` is not null, `len` bytes at `p` are readable and not written for `'a`.
pub(crate) unsafe fn bytes<'a>(p: *const u8, len: usize) -> Result<&'a [u8], O3nStatus> {
    if p.is_null() {
        return Err(O3nStatus::NullPointer);
    }
    if isize::try_from(len).is_err() {
        return Err(O3nStatus::ShortBuffer);
    }
    // SAFETY: p is not null and u8 needs no alignment; the caller guarantees the bytes are
    // readable and unchanged for 'a; len fits isize (checked above).
    Ok(unsafe { core::slice::from_raw_parts(p, len) })
}

/// A caller's `len` elements at `p`, for writing.
///
/// # Safety
/// If `p` is not null, `len` elements at `p` are writable, and not accessed otherwise, for
/// `'a`.
pub(crate) unsafe fn elems_mut<'a, T: bytemuck::Pod>(
    p: *mut T,
    len: usize,
) -> Result<&'a mut [T], O3nStatus> {
    if p.is_null() {
        return Err(O3nStatus::NullPointer);
    }
    if (p as usize) % align_of::<T>() != 0 {
        return Err(O3nStatus::MisalignedBuffer);
    }
    if len.checked_mul(size_of::<T>()).is_none_or(|b| isize::try_from(b).is_err()) {
        return Err(O3nStatus::ShortBuffer);
    }
    // SAFETY: p is not null and aligned for T (checked); any bytes are a valid T (Pod); the
    // caller guarantees the elements are writable and not otherwise accessed for 'a; their
    // byte length fits isize (checked).
    Ok(unsafe { core::slice::from_raw_parts_mut(p, len) })
}

/// Checks a pointer the call writes one `T` through: not null, aligned for `T`.
pub(crate) fn out_ptr<T>(p: *mut T) -> Result<(), O3nStatus> {
    if p.is_null() {
        return Err(O3nStatus::NullPointer);
    }
    if (p as usize) % align_of::<T>() != 0 {
        return Err(O3nStatus::MisalignedBuffer);
    }
    Ok(())
}

/// The open view in handle `h`.
///
/// # Safety
/// If `h` is not null and aligned, it points to a readable `H` that no one writes for `'h`,
/// and, if its tag says it is open, it was opened by [`open`] (whose blob is still valid).
pub(crate) unsafe fn view<'h, H: Kind>(h: *const H) -> Result<&'h Slot<H::View>, O3nStatus> {
    if h.is_null() {
        return Err(O3nStatus::NullPointer);
    }
    if (h as usize) % align_of::<H>() != 0 {
        return Err(O3nStatus::MisalignedBuffer);
    }
    // SAFETY: h is non-null and aligned for H (whose alignment covers u32's), and points to a
    // readable H (the caller's contract); the tag is its first word.
    let tag = unsafe { h.cast::<u32>().read() };
    if tag != H::TAG {
        return Err(O3nStatus::NotOpen);
    }
    // SAFETY: the tag says `open` wrote a Slot<H::View> here (it writes the tag last, and a
    // Slot fits H: `fits`); nothing writes the handle while it is borrowed (the caller's
    // contract).
    Ok(unsafe { &*h.cast::<Slot<H::View>>() })
}

/// Opens `len` bytes at `blob` into handle `h` with `parse`. On any error the handle is left
/// closed (when it could be written at all).
///
/// # Safety
/// If `h` is not null and aligned, it points to a writable `H`; if `blob` is not null, `len`
/// bytes there stay readable and unchanged while the handle is used (the view borrows them).
pub(crate) unsafe fn open<H: Kind>(
    h: *mut H,
    blob: *const u8,
    len: usize,
    parse: impl FnOnce(&'static [u8]) -> Result<H::View, Error>,
) -> O3nStatus {
    if h.is_null() {
        return O3nStatus::NullPointer;
    }
    if (h as usize) % align_of::<H>() != 0 {
        return O3nStatus::MisalignedBuffer;
    }
    // SAFETY: h is non-null, aligned and writable (the caller's contract); the tag is the
    // first word, so writing 0 there marks the handle closed before anything else happens.
    unsafe { h.cast::<u32>().write(0) };
    let opened = (|| {
        // SAFETY: the caller's contract on `blob` makes the 'static borrow sound for as long
        // as the handle is used (documented on every open function).
        let bytes = unsafe { bytes(blob, len) }?;
        let view = parse(bytes).map_err(O3nStatus::from)?;
        let slot = Slot { tag: H::TAG, blob: Region::of(blob, len), view };
        // SAFETY: h is aligned for H, H has room and alignment for a Slot (`fits`), and h is
        // writable (the caller's contract).
        unsafe { h.cast::<Slot<H::View>>().write(slot) };
        Ok(())
    })();
    status_of(opened)
}

/// Opens an int8 model blob (`o3n convert --int8`) into `model`: validates it once (magic,
/// version, preset, every tensor, checksum).
///
/// # Safety
/// `model` points to a writable `O3nModel` (or is null); `blob` points to `len` readable bytes
/// (or is null), 16-byte aligned, that stay valid and unchanged while `model` is used.
#[no_mangle]
pub unsafe extern "C" fn o3n_model_open(
    model: *mut O3nModel,
    blob: *const u8,
    len: usize,
) -> O3nStatus {
    // SAFETY: the caller's contract is open's.
    unsafe { open(model, blob, len, QWeights::parse) }
}

/// Opens an f32 model blob (`o3n convert`) into `model`, for `o3n_run_f32`. Hosted targets
/// only (not where `O3N_BARE_METAL` is defined).
///
/// # Safety
/// As [`o3n_model_open`].
#[cfg(not(target_os = "none"))]
#[no_mangle]
pub unsafe extern "C" fn o3n_model_f32_open(
    model: *mut O3nModelF32,
    blob: *const u8,
    len: usize,
) -> O3nStatus {
    // SAFETY: the caller's contract is open's.
    unsafe { open(model, blob, len, Weights::parse) }
}

/// Opens a calibration blob (`o3n calib`) into `calibration`.
///
/// # Safety
/// As [`o3n_model_open`], for an `O3nCalibration`.
#[no_mangle]
pub unsafe extern "C" fn o3n_calibration_open(
    calibration: *mut O3nCalibration,
    blob: *const u8,
    len: usize,
) -> O3nStatus {
    // SAFETY: the caller's contract is open's.
    unsafe { open(calibration, blob, len, |b| Calibration::parse(b, &TINY)) }
}

/// Opens a vocabulary blob (`o3n vocab`) into `vocab`. Whether it was compiled for the model
/// (and its precision) is checked when a pass runs (`O3N_STATUS_VOCAB_MODEL_MISMATCH`).
///
/// # Safety
/// As [`o3n_model_open`], for an `O3nVocab`.
#[no_mangle]
pub unsafe extern "C" fn o3n_vocab_open(
    vocab: *mut O3nVocab,
    blob: *const u8,
    len: usize,
) -> O3nStatus {
    // SAFETY: the caller's contract is open's.
    unsafe { open(vocab, blob, len, |b| Vocab::parse(b, &TINY)) }
}

/// Writes the number of entries of the open `vocab` to `entries` (label `i` is entry `i`).
///
/// # Safety
/// `vocab` points to a readable `O3nVocab` (or is null); `entries` to a writable `uint32_t`
/// (or is null).
#[no_mangle]
pub unsafe extern "C" fn o3n_vocab_entries(vocab: *const O3nVocab, entries: *mut u32) -> O3nStatus {
    let got = (|| {
        // SAFETY: the caller's contract on `vocab`.
        let v = unsafe { view(vocab) }?;
        // SAFETY: the caller's contract on `entries`; one element.
        let out = unsafe { elems_mut(entries, 1) }?;
        let n = u32::try_from(v.view.len()).map_err(|_| O3nStatus::Internal)?;
        out.iter_mut().for_each(|o| *o = n);
        Ok(())
    })();
    status_of(got)
}
