//! The arena of one pass, carved into the buffers of its memory plan, and the input checks the
//! f32 and int8 passes share.

use crate::blob::Precision;
use crate::error::Error;
use crate::plan::Plan;
use crate::preset::TINY;
use crate::vocab::Vocab;

/// The caller's arena cut to the plan's peak; hands out disjoint views of planned buffers.
pub(crate) struct Arena<'a> {
    bytes: &'a mut [u8],
    plan: Plan,
}

impl<'a> Arena<'a> {
    /// Check a pass's inputs and cut the arena: image and label sizes, the vocabulary's model
    /// and precision, the arena's size and alignment.
    pub(crate) fn checked(
        arena: &'a mut [u8],
        plan: Plan,
        image: &[u8],
        labels: &[u8],
        model: (&Vocab<'_>, u32, Precision),
    ) -> Result<Self, Error> {
        if image.len() != TINY.image_bytes() {
            return Err(Error::WrongImageSize);
        }
        if labels.len() != TINY.grid_voxels() {
            return Err(Error::WrongOutputSize);
        }
        Self::cut(arena, plan, model)
    }

    /// As [`Arena::checked`] for a pass whose frame and labels live in the arena.
    pub(crate) fn cut(
        arena: &'a mut [u8],
        plan: Plan,
        (vocab, model_checksum, precision): (&Vocab<'_>, u32, Precision),
    ) -> Result<Self, Error> {
        if vocab.model_checksum != model_checksum {
            return Err(Error::VocabModelMismatch);
        }
        if vocab.precision != precision {
            return Err(Error::WrongPrecision);
        }
        if arena.len() < plan.peak {
            return Err(Error::ArenaTooSmall);
        }
        if (arena.as_ptr() as usize) % 4 != 0 {
            return Err(Error::ArenaMisaligned);
        }
        Ok(Arena { bytes: &mut arena[..plan.peak], plan })
    }

    /// The arena back, as the caller's bytes (for views that outlive the pass).
    pub(crate) fn into_bytes(self) -> &'a mut [u8] {
        self.bytes
    }

    /// The plan's peak (the bytes the pass uses).
    pub(crate) fn used(&self) -> usize {
        self.plan.peak
    }

    /// Disjoint mutable views of the buffers `ids`, in the order asked.
    pub(crate) fn bytes<const N: usize>(
        &mut self,
        ids: [usize; N],
    ) -> Result<[&mut [u8]; N], Error> {
        // (offset, bytes, position in `ids`), then sorted by offset (insertion sort: N is a
        // handful, and it has no index the compiler cannot prove in bounds).
        let mut spans = [(0usize, 0usize, 0usize); N];
        for (k, (span, &id)) in spans.iter_mut().zip(ids.iter()).enumerate() {
            let at = self.plan.offset.get(id).copied().ok_or(Error::Internal)?;
            let len = self.plan.bytes.get(id).copied().ok_or(Error::Internal)?;
            *span = (at, len, k);
        }
        for i in 1..N {
            let mut j = i;
            while j > 0 && spans[j - 1].0 > spans[j].0 {
                spans.swap(j - 1, j);
                j -= 1;
            }
        }
        let mut slots: [Option<&mut [u8]>; N] = [const { None }; N];
        let mut rest: &mut [u8] = self.bytes;
        let mut pos = 0;
        for &(at, len, k) in &spans {
            let gap = at.checked_sub(pos).ok_or(Error::Internal)?;
            let (_, tail) = rest.split_at_mut_checked(gap).ok_or(Error::Internal)?;
            let (mine, tail) = tail.split_at_mut_checked(len).ok_or(Error::Internal)?;
            *slots.get_mut(k).ok_or(Error::Internal)? = Some(mine);
            rest = tail;
            pos = at + len;
        }
        if slots.iter().any(Option::is_none) {
            return Err(Error::Internal);
        }
        Ok(slots.map(Option::unwrap_or_default))
    }

    /// As [`Arena::bytes`], viewed as f32.
    pub(crate) fn f32s<const N: usize>(
        &mut self,
        ids: [usize; N],
    ) -> Result<[&mut [f32]; N], Error> {
        let views = self.bytes(ids)?.map(|s| bytemuck::try_cast_slice_mut::<u8, f32>(s).ok());
        if views.iter().any(Option::is_none) {
            return Err(Error::Internal);
        }
        Ok(views.map(Option::unwrap_or_default))
    }
}

impl Arena<'_> {
    /// As [`Arena::bytes`], viewed as i8.
    pub(crate) fn i8s<const N: usize>(&mut self, ids: [usize; N]) -> Result<[&mut [i8]; N], Error> {
        Ok(self.bytes(ids)?.map(bytemuck::cast_slice_mut))
    }
}
