//! The passes: one frame through the int8 pass (from a caller image, or from the arena's frame
//! slot as a camera driver fills it) or the f32 pass, with an optional per-block callback and
//! an optional copy of the occupancy logits.

use core::ffi::{c_char, c_void, CStr};
use core::ops::ControlFlow;

use o3n_core::qops::QParams;
use o3n_core::qpipeline::{frame_slot, infer_int8_in_arena, infer_int8_observed};
use o3n_core::{Observer, Summary};

use crate::handle::{bytes, disjoint, elems_mut, out_ptr, view, Region, Slot};
use crate::handle::{Kind, O3nCalibration, O3nModel, O3nVocab};
use crate::status::{status_of, O3nStatus};
use crate::O3N_LOGITS_LEN;

/// The blocks a pass reports, in the order it reports them; a block's id is its index (the
/// SPEC table's rows, the names of the reference's fixtures and of `o3n trace`).
const BLOCKS: [&CStr; 19] = [
    c"00_input",
    c"01_encoder_1_2",
    c"01_encoder_1_4",
    c"01_encoder_1_8",
    c"01_encoder_1_16",
    c"02_decoder_1_2",
    c"02_decoder_1_4",
    c"02_decoder_1_8",
    c"03_flosp_cube",
    c"04_flosp_cylinder",
    c"05_psm_stage1",
    c"06_psm_stage2",
    c"07_voxelise_l2",
    c"07_voxelise_l3",
    c"08_unet",
    c"09_occupancy_logits",
    c"10_distiller_hidden",
    c"11_cost",
    c"12_oca",
];

/// Blocks a pass reports to [`O3nRunOptions::on_block`], ids `0..O3N_BLOCK_COUNT`.
pub const O3N_BLOCK_COUNT: u32 = 19;
/// The id of `09_occupancy_logits`, the occupancy head's logits (what
/// [`O3nRunOptions::logits`] receives).
pub const O3N_BLOCK_OCCUPANCY_LOGITS: u32 = 15;

const _: () = assert!(BLOCKS.len() == O3N_BLOCK_COUNT as usize);
const _: () = {
    let name = BLOCKS[O3N_BLOCK_OCCUPANCY_LOGITS as usize].to_bytes();
    let want = b"09_occupancy_logits";
    assert!(name.len() == want.len());
    let mut i = 0;
    while i < want.len() {
        assert!(name[i] == want[i]);
        i += 1;
    }
};

/// The element type of a block's data.
#[repr(u32)]
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum O3nDtype {
    /// `int8_t`, real value `scale * (q - zero_point)` (the int8 pass).
    I8 = 0,
    /// `float` (the f32 pass).
    F32 = 1,
}

/// One block's output, as the pass hands it to [`O3nRunOptions::on_block`]. Every pointer is
/// valid only during the call.
#[repr(C)]
pub struct O3nBlock {
    /// The block's id, `0..O3N_BLOCK_COUNT` (`o3n_block_name` names it).
    pub id: u32,
    /// The block's name, NUL-terminated, static (`"09_occupancy_logits"`).
    pub name: *const c_char,
    /// `len` elements of `dtype`, channel-first, as in the reference's fixtures.
    pub data: *const c_void,
    /// Elements at `data`.
    pub len: usize,
    /// The type of `data`'s elements.
    pub dtype: O3nDtype,
    /// `I8` only: the quantisation scale (0 for `F32`).
    pub scale: f32,
    /// `I8` only: the zero point (0 for `F32`).
    pub zero_point: i32,
}

/// The per-block callback: `user` is [`O3nRunOptions::user`]. Return 0 to go on; any other
/// value stops the pass, which returns `O3N_STATUS_STOPPED`. It is called after each block,
/// so a firmware can read its cycle counter there to time blocks.
pub type O3nBlockFn =
    Option<unsafe extern "C" fn(user: *mut c_void, block: *const O3nBlock) -> i32>;

/// What a pass does besides its labels. Every field may be 0 / NULL; a NULL options pointer
/// means all of them are.
#[repr(C)]
pub struct O3nRunOptions {
    /// Called after each block (NULL: none).
    pub on_block: O3nBlockFn,
    /// Handed to `on_block` as it is.
    pub user: *mut c_void,
    /// Receives the occupancy logits (NULL: not wanted): `O3N_LOGITS_LEN` elements, class-major
    /// (`5 x 64 x 64 x 8`), `int8_t` from the int8 pass (their scale and zero point go to
    /// `report`), `float` (4-byte aligned) from the f32 pass.
    pub logits: *mut c_void,
    /// Elements at `logits`: at least `O3N_LOGITS_LEN` (else `O3N_STATUS_SHORT_BUFFER`).
    pub logits_len: usize,
    /// Receives the run's report (NULL: not wanted).
    pub report: *mut O3nRunReport,
}

/// What a pass reports.
#[repr(C)]
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct O3nRunReport {
    /// Arena bytes the pass used (`o3n_arena_bytes` of the vocabulary's length).
    pub arena_bytes: usize,
    /// Blocks the pass reported (`O3N_BLOCK_COUNT` for a whole pass).
    pub blocks: u32,
    /// The int8 logits' scale (0 for the f32 pass).
    pub logits_scale: f32,
    /// The int8 logits' zero point (0 for the f32 pass).
    pub logits_zero_point: i32,
}

/// The static name of block `id` (NUL-terminated), or NULL for an id past `O3N_BLOCK_COUNT`.
#[no_mangle]
pub extern "C" fn o3n_block_name(id: u32) -> *const c_char {
    usize::try_from(id).ok().and_then(|i| BLOCKS.get(i)).map_or(core::ptr::null(), |n| n.as_ptr())
}

/// The id of a block name the core reports (`O3N_BLOCK_COUNT` for a name it does not know,
/// which the tests rule out).
fn block_id(name: &str) -> u32 {
    BLOCKS
        .iter()
        .position(|n| n.to_bytes() == name.as_bytes())
        .and_then(|i| u32::try_from(i).ok())
        .unwrap_or(O3N_BLOCK_COUNT)
}

/// Where the logits go.
enum Logits<'a> {
    None,
    I8(&'a mut [i8]),
    F32(&'a mut [f32]),
}

/// The element type of a pass's logits.
trait LogitElem: bytemuck::Pod {
    fn logits(out: &mut [Self]) -> Logits<'_>;
}
impl LogitElem for i8 {
    fn logits(out: &mut [i8]) -> Logits<'_> {
        Logits::I8(out)
    }
}
impl LogitElem for f32 {
    fn logits(out: &mut [f32]) -> Logits<'_> {
        Logits::F32(out)
    }
}

/// The [`Observer`] of a C call: forwards each block to the callback, copies the logits.
struct CObserver<'a> {
    on_block: O3nBlockFn,
    user: *mut c_void,
    logits: Logits<'a>,
    report: O3nRunReport,
}

impl CObserver<'_> {
    fn see(
        &mut self,
        name: &str,
        data: *const c_void,
        len: usize,
        dtype: O3nDtype,
        q: QParams,
    ) -> ControlFlow<()> {
        self.report.blocks = self.report.blocks.saturating_add(1);
        let id = block_id(name);
        let Some(f) = self.on_block else { return ControlFlow::Continue(()) };
        let block = O3nBlock {
            id,
            name: o3n_block_name(id),
            data,
            len,
            dtype,
            scale: q.scale,
            zero_point: q.zero,
        };
        // SAFETY: the caller handed a C function of this signature (the contract of every
        // run function); `block` and the data it points to live through the call.
        let go_on = unsafe { f(self.user, &block) };
        if go_on == 0 {
            ControlFlow::Continue(())
        } else {
            ControlFlow::Break(())
        }
    }
}

impl Observer for CObserver<'_> {
    fn block(&mut self, name: &'static str, _shape: &[usize], data: &[f32]) -> ControlFlow<()> {
        if name == "09_occupancy_logits" {
            if let Logits::F32(out) = &mut self.logits {
                out.iter_mut().zip(data).for_each(|(o, v)| *o = *v);
            }
        }
        let none = QParams { scale: 0.0, inv_scale: 0.0, zero: 0 };
        self.see(name, data.as_ptr().cast(), data.len(), O3nDtype::F32, none)
    }

    fn qblock(
        &mut self,
        name: &'static str,
        _shape: &[usize],
        data: &[i8],
        q: QParams,
    ) -> ControlFlow<()> {
        if name == "09_occupancy_logits" {
            if let Logits::I8(out) = &mut self.logits {
                out.iter_mut().zip(data).for_each(|(o, v)| *o = *v);
            }
            self.report.logits_scale = q.scale;
            self.report.logits_zero_point = q.zero;
        }
        self.see(name, data.as_ptr().cast(), data.len(), O3nDtype::I8, q)
    }
}

/// The options of a call, read and checked: the observer, the report's destination, and the
/// logits buffer's region (for the overlap checks).
struct Options<'a> {
    observer: CObserver<'a>,
    /// Where the report goes (null: nowhere); written only after the pass, once the overlap
    /// checks have passed.
    report: *mut O3nRunReport,
    writes: [Region; 2],
}

/// Reads `options` (NULL: none) for a pass whose logits are `T`.
///
/// # Safety
/// `options` is null or points to a readable `O3nRunOptions` whose pointers satisfy its
/// documentation (a writable logits buffer of `logits_len` elements, a writable report).
unsafe fn options<'a, T: LogitElem>(
    options: *const O3nRunOptions,
) -> Result<Options<'a>, O3nStatus> {
    let empty = Region::of(core::ptr::null::<u8>(), 0);
    let mut o = Options {
        observer: CObserver {
            on_block: None,
            user: core::ptr::null_mut(),
            logits: Logits::None,
            report: O3nRunReport::default(),
        },
        report: core::ptr::null_mut(),
        writes: [empty; 2],
    };
    if options.is_null() {
        return Ok(o);
    }
    if (options as usize) % core::mem::align_of::<O3nRunOptions>() != 0 {
        return Err(O3nStatus::MisalignedBuffer);
    }
    // SAFETY: non-null and aligned (checked), readable (the caller's contract); every bit
    // pattern of its fields is a valid value (raw pointers, a nullable function pointer, a
    // usize).
    let opts = unsafe { options.read() };
    o.observer.on_block = opts.on_block;
    o.observer.user = opts.user;
    if !opts.logits.is_null() {
        if opts.logits_len < O3N_LOGITS_LEN {
            return Err(O3nStatus::ShortBuffer);
        }
        let p = opts.logits.cast::<T>();
        // SAFETY: the caller's contract: logits_len writable elements of T, not otherwise
        // accessed during the call (the overlap checks rule out the call's other buffers).
        let out = unsafe { elems_mut(p, O3N_LOGITS_LEN) }?;
        o.writes[0] = Region::of(p, O3N_LOGITS_LEN);
        o.observer.logits = T::logits(out);
    }
    if !opts.report.is_null() {
        out_ptr(opts.report)?;
        o.writes[1] = Region::of(opts.report, 1);
        o.report = opts.report;
    }
    Ok(o)
}

impl Options<'_> {
    fn finish(self, s: Summary) {
        if !self.report.is_null() {
            let r = O3nRunReport { arena_bytes: s.arena_bytes, ..self.observer.report };
            // SAFETY: non-null and aligned (out_ptr in `options`), writable (the caller's
            // contract), and overlapping no other buffer of the call (the pass's checks).
            unsafe { self.report.write(r) };
        }
    }
}

/// The region of a handle struct (its bytes are read during the pass).
fn handle_region<H: Kind>(h: *const H) -> Region {
    Region::of(h.cast::<u8>(), core::mem::size_of::<H>())
}

/// The three open handles of a pass, and what the pass reads: the handles, their blobs and
/// the image (if any).
struct Handles<'h, M: Kind> {
    model: &'h Slot<M::View>,
    calibration: &'h Slot<<O3nCalibration as Kind>::View>,
    vocab: &'h Slot<<O3nVocab as Kind>::View>,
    reads: [Region; 7],
}

/// Checks and opens the handles of a pass that also reads `image`.
///
/// # Safety
/// Each pointer is null or points to a readable handle struct of its kind that no one writes
/// during the call.
unsafe fn handles<'h, M: Kind>(
    model: *const M,
    calibration: *const O3nCalibration,
    vocab: *const O3nVocab,
    image: Region,
) -> Result<Handles<'h, M>, O3nStatus> {
    // SAFETY: the caller's contract on each pointer.
    let m = unsafe { view(model) }?;
    // SAFETY: as above.
    let c = unsafe { view(calibration) }?;
    // SAFETY: as above.
    let v = unsafe { view(vocab) }?;
    let reads = [
        handle_region(model),
        m.blob,
        handle_region(calibration),
        c.blob,
        handle_region(vocab),
        v.blob,
        image,
    ];
    Ok(Handles { model: m, calibration: c, vocab: v, reads })
}

/// The caller buffers of a pass from an image.
struct ImageCall {
    image: *const u8,
    image_len: usize,
    arena: *mut u8,
    arena_len: usize,
    labels: *mut u8,
    labels_len: usize,
    options: *const O3nRunOptions,
}

/// The inputs of a pass from an image, checked.
struct PassInputs<'a, 'h, M: Kind> {
    handles: &'a Handles<'h, M>,
    image: &'a [u8],
    arena: &'a mut [u8],
    labels: &'a mut [u8],
}

/// Checks every buffer of `call` and runs `pass` over them.
///
/// # Safety
/// As [`o3n_run`], for the handles `h` came from and the buffers of `call`.
unsafe fn run_image<'h, M: Kind, T: LogitElem>(
    h: &Handles<'h, M>,
    call: &ImageCall,
    pass: impl FnOnce(PassInputs<'_, 'h, M>, &mut CObserver<'_>) -> Result<Summary, o3n_core::Error>,
) -> Result<(), O3nStatus> {
    // SAFETY: the caller's contract on the image.
    let image = unsafe { bytes(call.image, call.image_len) }?;
    // SAFETY: the caller's contract on the options.
    let mut o = unsafe { options::<T>(call.options) }?;
    if call.arena.is_null() || call.labels.is_null() {
        return Err(O3nStatus::NullPointer);
    }
    let writes = [
        Region::of(call.arena, call.arena_len),
        Region::of(call.labels, call.labels_len),
        o.writes[0],
        o.writes[1],
    ];
    disjoint(&writes, &h.reads)?;
    // SAFETY: the caller's contract; the overlap checks make each &mut the only access.
    let arena = unsafe { elems_mut(call.arena, call.arena_len) }?;
    // SAFETY: as above.
    let labels = unsafe { elems_mut(call.labels, call.labels_len) }?;
    let s = pass(PassInputs { handles: h, image, arena, labels }, &mut o.observer)?;
    o.finish(s);
    Ok(())
}

/// Runs the int8 pass on one image (`O3N_IMAGE_BYTES` of RGB888, row-major) and writes
/// `O3N_LABELS_BYTES` labels (vocabulary entry ids, `O3N_LABEL_UNNAMED`, `O3N_LABEL_EMPTY`;
/// x-major, z fastest). The arena needs `o3n_arena_bytes(entries)` bytes, 4-byte aligned
/// (16 is best); it needs no initialisation and is scratch afterwards.
///
/// # Safety
/// Each handle points to a handle struct of its kind (or is null); `image` to `image_len`
/// readable bytes, `arena` to `arena_len` writable bytes, `labels` to `labels_len` writable
/// bytes (each or null); `options` is null or as [`O3nRunOptions`] documents; nothing the call
/// writes (arena, labels, logits, report) overlaps anything else of the call (checked), and no
/// one else accesses the call's buffers during it.
#[no_mangle]
#[allow(clippy::too_many_arguments)] // the C signature: flat buffers and their lengths
pub unsafe extern "C" fn o3n_run(
    model: *const O3nModel,
    calibration: *const O3nCalibration,
    vocab: *const O3nVocab,
    image: *const u8,
    image_len: usize,
    arena: *mut u8,
    arena_len: usize,
    labels: *mut u8,
    labels_len: usize,
    options: *const O3nRunOptions,
) -> O3nStatus {
    let call = ImageCall { image, image_len, arena, arena_len, labels, labels_len, options };
    // SAFETY: the caller's contract is run_image's (and handles').
    let ran = unsafe {
        handles(model, calibration, vocab, Region::of(image, image_len)).and_then(|h| {
            run_image::<O3nModel, i8>(&h, &call, |p, obs| {
                let h = p.handles;
                let (m, c, v) = (&h.model.view, &h.calibration.view, &h.vocab.view);
                infer_int8_observed(m, p.image, c, v, p.arena, p.labels, obs)
            })
        })
    };
    status_of(ran)
}

/// The f32 pass (for host golden tests: it needs `O3N_ARENA_BYTES_F32` of arena and an f32
/// model and vocabulary); otherwise as [`o3n_run`], with `float` logits. Hosted targets only
/// (not where `O3N_BARE_METAL` is defined): the f32 pass is not proved panic-free.
///
/// # Safety
/// As [`o3n_run`], with `model` an `O3nModelF32`.
#[cfg(not(target_os = "none"))]
#[no_mangle]
#[allow(clippy::too_many_arguments)] // the C signature: flat buffers and their lengths
pub unsafe extern "C" fn o3n_run_f32(
    model: *const crate::handle::O3nModelF32,
    calibration: *const O3nCalibration,
    vocab: *const O3nVocab,
    image: *const u8,
    image_len: usize,
    arena: *mut u8,
    arena_len: usize,
    labels: *mut u8,
    labels_len: usize,
    options: *const O3nRunOptions,
) -> O3nStatus {
    let call = ImageCall { image, image_len, arena, arena_len, labels, labels_len, options };
    // SAFETY: the caller's contract is run_image's (and handles').
    let ran = unsafe {
        handles(model, calibration, vocab, Region::of(image, image_len)).and_then(|h| {
            run_image::<crate::handle::O3nModelF32, f32>(&h, &call, |p, obs| {
                let h = p.handles;
                let (m, c, v) = (&h.model.view, &h.calibration.view, &h.vocab.view);
                o3n_core::infer_observed(m, p.image, c, v, p.arena, p.labels, obs)
            })
        })
    };
    status_of(ran)
}

/// Writes to `slot` the address of the arena's frame slot (`O3N_IMAGE_BYTES`, RGB888,
/// row-major), where a camera driver writes the frame for `o3n_run_in_arena`; no frame buffer
/// besides the arena is needed. The slot's place depends on the vocabulary's length only.
///
/// # Safety
/// `vocab` points to an `O3nVocab` (or is null), `arena` to `arena_len` writable bytes (or is
/// null), `slot` to a writable pointer (or is null).
#[no_mangle]
pub unsafe extern "C" fn o3n_frame_slot(
    vocab: *const O3nVocab,
    arena: *mut u8,
    arena_len: usize,
    slot: *mut *mut u8,
) -> O3nStatus {
    let found = (|| {
        // SAFETY: the caller's contract on `vocab`.
        let v = unsafe { view(vocab) }?;
        out_ptr(slot)?;
        if arena.is_null() {
            return Err(O3nStatus::NullPointer);
        }
        let reads = [handle_region(vocab), v.blob];
        disjoint(&[Region::of(arena, arena_len), Region::of(slot, 1)], &reads)?;
        // SAFETY: the caller's contract; the overlap checks make it the only access.
        let arena = unsafe { elems_mut(arena, arena_len) }?;
        let frame = frame_slot(&v.view, arena)?;
        let at = frame.as_mut_ptr();
        // SAFETY: `slot` is non-null and aligned (out_ptr) and writable (the caller's
        // contract), and lies outside the arena (the overlap check).
        unsafe { slot.write(at) };
        Ok(())
    })();
    status_of(found)
}

/// Runs the int8 pass on the frame the caller wrote into the arena's frame slot
/// (`o3n_frame_slot`) and writes to `labels` the address of the labels inside the arena
/// (`O3N_LABELS_BYTES`, as `o3n_run`'s; valid until the arena is used again). The same bits as
/// `o3n_run` on the same frame.
///
/// # Safety
/// As [`o3n_run`], without the image, and with `labels` a writable pointer (or null).
#[no_mangle]
pub unsafe extern "C" fn o3n_run_in_arena(
    model: *const O3nModel,
    calibration: *const O3nCalibration,
    vocab: *const O3nVocab,
    arena: *mut u8,
    arena_len: usize,
    labels: *mut *const u8,
    options: *const O3nRunOptions,
) -> O3nStatus {
    let empty = Region::of(core::ptr::null::<u8>(), 0);
    let ran = (|| {
        // SAFETY: the caller's contract on the handles.
        let h = unsafe { handles(model, calibration, vocab, empty) }?;
        // SAFETY: the caller's contract on the options.
        let mut o = unsafe { self::options::<i8>(options) }?;
        out_ptr(labels)?;
        if arena.is_null() {
            return Err(O3nStatus::NullPointer);
        }
        let writes =
            [Region::of(arena, arena_len), Region::of(labels, 1), o.writes[0], o.writes[1]];
        disjoint(&writes, &h.reads)?;
        // SAFETY: the caller's contract; the overlap checks make it the only access.
        let arena = unsafe { elems_mut(arena, arena_len) }?;
        let (s, out) = infer_int8_in_arena(
            &h.model.view,
            &h.calibration.view,
            &h.vocab.view,
            arena,
            &mut o.observer,
        )?;
        // SAFETY: `labels` is non-null and aligned (out_ptr) and writable (the caller's
        // contract), and lies outside the arena (the overlap check).
        unsafe { labels.write(out.as_ptr()) };
        o.finish(s);
        Ok(())
    })();
    status_of(ran)
}
