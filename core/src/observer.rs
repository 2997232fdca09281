//! What a pass hands to its caller besides the labels: every block output and every quantised
//! activation as it is produced ([`Observer`]), and the arena it used ([`Summary`]).
//!
//! Both passes and both block layers report through this trait; it depends on nothing of
//! either, so no block imports from the pass that calls it.

use core::ops::ControlFlow;

use crate::error::Error;
use crate::qops::QParams;

/// Sees every block's output as it is produced (names are the SPEC table's rows, as the
/// reference's fixtures: `00_input` .. `13_labels`).
pub trait Observer {
    /// An f32 block output of `shape` (channel-first).
    fn block(&mut self, _name: &'static str, _shape: &[usize], _data: &[f32]) -> ControlFlow<()> {
        ControlFlow::Continue(())
    }

    /// An activation the int8 pass quantises ([`crate::qtensor`] id), at the point of the
    /// schedule where the int8 pass stores it (the host calibrates ranges with this). For a
    /// tensor computed per class (OCA) or per position, it is called once per slice.
    fn tensor(&mut self, _id: u16, _data: &[f32]) {}

    /// An int8 activation of the int8 pass ([`crate::qtensor`] id) with its quantisation, where
    /// the int8 pass stores it; every id the f32 pass gives [`Observer::tensor`] comes here
    /// too, in slices of the same lengths, in the same order for each id (diagnostics: `o3n
    /// compare --tensors` pairs them element by element). Ids may interleave differently:
    /// the int8 pass computes OCA's `gs` before the cost. Where the int8 pass fuses a ReLU into
    /// the op that writes a tensor, the values are those after the ReLU.
    fn qtensor(&mut self, _id: u16, _data: &[i8], _q: QParams) {}

    /// An int8 block output of the int8 pass with its quantisation (`real = scale (q - zero)`);
    /// the same names and shapes as [`Observer::block`].
    fn qblock(
        &mut self,
        _name: &'static str,
        _shape: &[usize],
        _data: &[i8],
        _q: QParams,
    ) -> ControlFlow<()> {
        ControlFlow::Continue(())
    }
}

/// Observes nothing.
impl Observer for () {}

/// What a pass reports besides its labels.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Summary {
    /// Arena bytes the plan used for this vocabulary.
    pub arena_bytes: usize,
}

/// An observer's answer as the pass's: [`Error::Stopped`] when it asked to stop.
pub(crate) fn go_on(flow: ControlFlow<()>) -> Result<(), Error> {
    match flow {
        ControlFlow::Continue(()) => Ok(()),
        ControlFlow::Break(()) => Err(Error::Stopped),
    }
}
