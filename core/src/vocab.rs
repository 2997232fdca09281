//! The vocabulary blob: names, roles and the folded matrices of SPEC section 6, compiled on the
//! host (`o3n vocab`: NMA, then folding with the model's last distiller layer).

use crate::blob::{Blob, Dtype, Kind};
use crate::error::Error;
use crate::preset::Preset;

/// Bytes of a name field (UTF-8, NUL-padded: at most 31 bytes of text).
pub const NAME_BYTES: usize = 32;

/// What a vocabulary entry is for the merge (SPEC section 7).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
pub enum Role {
    /// An open-vocabulary entry, scored by cost + OCA in the unknown voxels.
    Novel,
    /// The entry naming the occupancy head's class `k` (1 person, 2 vegetation, 3 terrain).
    Base(u8),
}

/// A validated vocabulary of `1..=16` entries.
#[derive(Clone, Copy, Debug)]
pub struct Vocab<'a> {
    names: &'a [u8],
    roles: &'a [u8],
    /// The checksum of the model blob it was folded with.
    pub model_checksum: u32,
    /// `M^T`: row l is `W^T T~_l` (Nc x 32).
    pub m: &'a [f32],
    /// `T~_l . b` (Nc).
    pub t_b: &'a [f32],
    /// `|T~_l|` (Nc).
    pub t_norm: &'a [f32],
    /// `G = W^T W` (32 x 32).
    pub gram: &'a [f32],
    /// `g = W^T b` (32).
    pub g: &'a [f32],
    /// `|b|^2` (1).
    pub b_sq: f32,
    /// Text guidance `gt_l = ReLU(Linear(512 -> 8)(T~_l))` (Nc x 8).
    pub guidance: &'a [f32],
    /// int8 vocabularies only (empty otherwise): OCA's q and k biases per class at the
    /// accumulator's scale, the guidance term folded in (Nc x d_o each).
    pub q_bias: &'a [i32],
    /// See [`Vocab::q_bias`].
    pub k_bias: &'a [i32],
    /// The blob's precision: an int8 vocabulary is for an int8 model.
    pub precision: crate::blob::Precision,
}

impl<'a> Vocab<'a> {
    /// Validate a vocabulary blob for `preset`.
    ///
    /// # Shapes
    /// `names` Nc x 32 (u8), `roles` Nc, `model_checksum` 1 (i32), `m` Nc x 32, `t_b` Nc,
    /// `t_norm` Nc, `gram` 32 x 32, `g` 32, `b_sq` 1, `guidance` Nc x d_o (f32).
    ///
    /// # Errors
    /// The container errors of [`Blob::parse`]; [`Error::VocabTooLarge`] for 0 or more than 16
    /// entries; [`Error::VocabDimension`] for matrices of another width than the model's;
    /// [`Error::BadVocabEntry`] for a name that is empty, not UTF-8, without a NUL or with bytes
    /// after it, a role above 3, or two entries naming the same base class;
    /// [`Error::MissingTensor`] when the table does not start with `names`;
    /// [`Error::NonFiniteWeight`] for a NaN.
    pub fn parse(bytes: &'a [u8], preset: &Preset) -> Result<Self, Error> {
        let blob = Blob::parse(bytes, Kind::Vocab, preset.id, preset.shape_hash())?;
        let mut c = blob.cursor();
        let first = blob.entry(0)?;
        if first.name != "names" {
            return Err(Error::MissingTensor);
        }
        let nc = first.dims[0];
        if first.rank != 2 || first.dims[1] != NAME_BYTES {
            return Err(Error::BadVocabEntry);
        }
        if nc == 0 || nc > preset.max_vocab {
            return Err(Error::VocabTooLarge);
        }
        let h = preset.dist_hidden;
        let names = c.take_named("names", Dtype::U8, &[nc, NAME_BYTES])?.u8s()?;
        let roles = c.take_named("roles", Dtype::U8, &[nc])?.u8s()?;
        let &[crc] = c.take_named("model_checksum", Dtype::I32, &[1])?.i32s()? else {
            return Err(Error::WrongShape);
        };
        let dim = |e: crate::blob::Entry<'a>, want: &[usize]| -> Result<&'a [f32], Error> {
            if e.shape() != want {
                return Err(Error::VocabDimension);
            }
            e.f32s()
        };
        let m = dim(c.take_any("m", Dtype::F32)?, &[nc, h])?;
        let t_b = dim(c.take_any("t_b", Dtype::F32)?, &[nc])?;
        let t_norm = dim(c.take_any("t_norm", Dtype::F32)?, &[nc])?;
        let gram = dim(c.take_any("gram", Dtype::F32)?, &[h, h])?;
        let g = dim(c.take_any("g", Dtype::F32)?, &[h])?;
        let b_sq_t = dim(c.take_any("b_sq", Dtype::F32)?, &[1])?;
        let guidance = dim(c.take_any("guidance", Dtype::F32)?, &[nc, preset.d_o])?;
        let precision = blob.precision();
        let (mut q_bias, mut k_bias): (&[i32], &[i32]) = (&[], &[]);
        if precision == crate::blob::Precision::Int8 {
            let shape = [nc, preset.d_o];
            q_bias = c.take_any("q_bias", Dtype::I32)?.i32s()?;
            k_bias = c.take_any("k_bias", Dtype::I32)?.i32s()?;
            if q_bias.len() != nc * preset.d_o || k_bias.len() != shape[0] * shape[1] {
                return Err(Error::VocabDimension);
            }
        }
        if !c.at_end() {
            return Err(Error::BadTensorEntry);
        }
        for s in [m, t_b, t_norm, gram, g, b_sq_t, guidance] {
            if s.iter().any(|x| !x.is_finite()) {
                return Err(Error::NonFiniteWeight);
            }
        }
        let &[b_sq] = b_sq_t else { return Err(Error::VocabDimension) };
        let mut seen = [false; 4];
        for (&r, field) in roles.iter().zip(names.chunks_exact(NAME_BYTES)) {
            if r > 3 || (r > 0 && seen[usize::from(r)]) {
                return Err(Error::BadVocabEntry);
            }
            seen[usize::from(r)] = r > 0;
            let len = field.iter().position(|&b| b == 0).ok_or(Error::BadVocabEntry)?;
            let (name, pad) = field.split_at_checked(len).ok_or(Error::BadVocabEntry)?;
            let padded = pad.iter().all(|&b| b == 0);
            if len == 0 || !padded || core::str::from_utf8(name).is_err() {
                return Err(Error::BadVocabEntry);
            }
        }
        Ok(Vocab {
            names,
            roles,
            model_checksum: crc as u32,
            m,
            t_b,
            t_norm,
            gram,
            g,
            b_sq,
            guidance,
            q_bias,
            k_bias,
            precision,
        })
    }

    /// Number of entries, 1 to 16.
    pub fn len(&self) -> usize {
        self.roles.len()
    }

    /// Never true for a parsed vocabulary.
    pub fn is_empty(&self) -> bool {
        self.roles.is_empty()
    }

    /// The name of entry `i` (empty for `i >= len`).
    pub fn name(&self, i: usize) -> &'a str {
        let field = self.names.get(i * NAME_BYTES..(i + 1) * NAME_BYTES).unwrap_or(&[]);
        let len = field.iter().position(|&b| b == 0).unwrap_or(0);
        core::str::from_utf8(field.get(..len).unwrap_or_default()).unwrap_or("")
    }

    /// The role of entry `i` (novel for `i >= len`).
    pub fn role(&self, i: usize) -> Role {
        match self.roles.get(i) {
            Some(&k) if k > 0 => Role::Base(k),
            _ => Role::Novel,
        }
    }

    /// The entry naming occupancy-head class `k`, if any.
    pub fn base_entry(&self, k: u8) -> Option<usize> {
        self.roles.iter().position(|&r| r == k && k > 0)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::preset::TINY;
    use std::vec;
    use std::vec::Vec;

    /// A one-entry vocabulary blob written by hand from `docs/FORMAT.md`, as 4-aligned words;
    /// `name` is the entry's 32-byte name field, `swap` puts `roles` before `names`.
    fn blob(name: [u8; 32], swap: bool) -> Vec<u32> {
        let f = |n: usize| -> Vec<u8> { vec![0u8; 4 * n] };
        let mut t: Vec<crate::testblob::Tensor<'_>> = vec![
            ("names", 3, vec![1, 32], name.to_vec()),
            ("roles", 3, vec![1], vec![0]),
            ("model_checksum", 2, vec![1], f(1)),
            ("m", 0, vec![1, 32], f(32)),
            ("t_b", 0, vec![1], f(1)),
            ("t_norm", 0, vec![1], f(1)),
            ("gram", 0, vec![32, 32], f(1024)),
            ("g", 0, vec![32], f(32)),
            ("b_sq", 0, vec![1], f(1)),
            ("guidance", 0, vec![1, 8], f(8)),
        ];
        if swap {
            t.swap(0, 1);
        }
        crate::testblob::words(b"O3NV", &t)
    }

    fn parse(words: &[u32]) -> Result<Vocab<'_>, Error> {
        Vocab::parse(bytemuck::cast_slice(words), &TINY)
    }

    fn field(text: &[u8]) -> [u8; 32] {
        let mut f = [0u8; 32];
        f[..text.len()].copy_from_slice(text);
        f
    }

    #[test]
    fn a_hand_written_vocabulary_parses() {
        let words = blob(field(b"box"), false);
        let v = parse(&words).expect("valid");
        assert_eq!((v.len(), v.name(0), v.role(0)), (1, "box", Role::Novel));
    }

    #[test]
    fn names_are_nul_padded_utf8() {
        for bad in [field(b"box\0junk"), field(b"\xff\xfe"), field(b""), [b'x'; 32]] {
            assert_eq!(parse(&blob(bad, false)).err(), Some(Error::BadVocabEntry), "{bad:?}");
        }
        assert_eq!(parse(&blob(field(&[b'x'; 31]), false)).map(|v| v.name(0).len()), Ok(31));
    }

    #[test]
    fn the_table_starts_with_names() {
        assert_eq!(parse(&blob(field(b"box"), true)).err(), Some(Error::MissingTensor));
    }
}
