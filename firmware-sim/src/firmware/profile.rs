//! The per-block profile: the marker functions the instruction-counting QEMU plugin
//! (`plugin/icount.c`) reads its counter at, and the [`Observer`] that calls them at every
//! block the pass hands over.
//!
//! The runner (`tests/tests/firmware.rs`) finds the markers by name in the ELF and gets back,
//! in order, the counter at every entry of one: [`o3n_mark_inference_begin`], then for each
//! block output [`o3n_mark_block_done`] (the pass has computed it) and
//! [`o3n_mark_observer_done`] (the observer inside, here the logits' hash, has seen it), then
//! [`o3n_mark_inference_end`]. The firmware logs the blocks' names after the pass
//! ([`Profiled::names`]), so the k-th pair of entries is the k-th name; the instructions from
//! one `observer_done` (or `begin`) to the next `block_done` are that block's.
//!
//! Each marker is a call and a few instructions: the 40 block markers and the records add
//! under 1,000 instructions to a pass of 7 to 8 x 10^9 (`docs/FIRMWARE.md`).

use core::ops::ControlFlow;

use o3n_core::qops::QParams;
use o3n_core::Observer;

// The `nop` keeps each call (inline assembly is a side effect); the distinct constants keep
// the markers from being merged into one function. No marker's name is a part of another's:
// the runner finds each by a substring of its mangled symbol.

/// The pass begins.
#[inline(never)]
pub fn o3n_mark_inference_begin() {
    cortex_m::asm::nop();
    core::hint::black_box(1u32);
}

/// The pass has ended.
#[inline(never)]
pub fn o3n_mark_inference_end() {
    cortex_m::asm::nop();
    core::hint::black_box(2u32);
}

/// The pass hands a block's output to the observer: the block's work is done.
#[inline(never)]
fn o3n_mark_block_done() {
    cortex_m::asm::nop();
    core::hint::black_box(3u32);
}

/// The observer is done with a block's output: the next block's work begins.
#[inline(never)]
fn o3n_mark_observer_done() {
    cortex_m::asm::nop();
    core::hint::black_box(4u32);
}

/// The most block outputs recorded by name (the int8 pass hands over 20).
pub const MAX_BLOCKS: usize = 32;

/// An [`Observer`] around `inner` that marks each block output for the plugin and records its
/// name; everything else passes straight through.
pub struct Profiled<O> {
    /// The observer that sees the pass.
    pub inner: O,
    names: [&'static str; MAX_BLOCKS],
    seen: usize,
}

impl<O> Profiled<O> {
    /// `inner`, profiled.
    pub const fn new(inner: O) -> Self {
        Self { inner, names: [""; MAX_BLOCKS], seen: 0 }
    }

    /// The names of the block outputs in the order the pass handed them over (the first
    /// [`MAX_BLOCKS`]).
    pub fn names(&self) -> &[&'static str] {
        self.names.get(..self.seen).unwrap_or(&self.names)
    }

    /// How many block outputs the pass handed over (more than `names()` holds past
    /// [`MAX_BLOCKS`]).
    pub const fn seen(&self) -> usize {
        self.seen
    }
}

impl<O: Observer> Observer for Profiled<O> {
    fn block(&mut self, name: &'static str, shape: &[usize], data: &[f32]) -> ControlFlow<()> {
        self.inner.block(name, shape, data)
    }

    fn tensor(&mut self, id: u16, data: &[f32]) {
        self.inner.tensor(id, data);
    }

    fn qtensor(&mut self, id: u16, data: &[i8], q: QParams) {
        self.inner.qtensor(id, data, q);
    }

    fn qblock(
        &mut self,
        name: &'static str,
        shape: &[usize],
        data: &[i8],
        q: QParams,
    ) -> ControlFlow<()> {
        o3n_mark_block_done();
        if let Some(slot) = self.names.get_mut(self.seen) {
            *slot = name;
        }
        self.seen = self.seen.saturating_add(1);
        let flow = self.inner.qblock(name, shape, data, q);
        o3n_mark_observer_done();
        flow
    }
}
