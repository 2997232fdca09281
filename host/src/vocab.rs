//! The vocabulary compiler behind `o3n vocab`: the user's text embeddings are aligned to the
//! model's prototypes by NMA (SPEC section 8, [`crate::nma`]) and folded with the distiller's
//! last layer (SPEC section 6) into an `O3NV` blob (`docs/FORMAT.md`, "Vocabulary").
//!
//! Everything is computed in f64 from the model's f32 tensors and rounded to f32 once, when
//! the blob is written.

use std::fmt;

use nalgebra::{DMatrix, DVector};
use o3n_core::blob::{Blob, Entry, Kind, Precision};
use o3n_core::vocab::NAME_BYTES;
use o3n_core::{Role, Vocab, TINY};

use crate::blob::BlobWriter;
use crate::nma::{self, NmaError, Params};

/// The preset every vocabulary is compiled for.
const PRESET: o3n_core::Preset = TINY;

/// Longest entry name in bytes (UTF-8): the name field is 32 bytes with a terminating NUL.
pub const MAX_NAME_BYTES: usize = NAME_BYTES - 1;

/// The class each row of `nma.prototypes` stands for, in order (the checkpoint metadata's
/// `prototype_rows`: three EMA base prototypes and three learned novel ones).
pub const PROTOTYPE_ROWS: [&str; 6] =
    ["vehicle", "person", "road", "building", "vegetation", "terrain"];

/// Entry names that are the occupancy head's base classes, with their head channel k
/// (`docs/ARCHITECTURE.md`, "Merge"); every other name is novel. Names match exactly.
pub const BASE_NAMES: [(&str, u8); 3] = [("person", 1), ("vegetation", 2), ("terrain", 3)];

/// The tensors of the model blob the compiler reads (the device never does).
pub const HOST_TENSORS: [&str; 5] =
    ["nma.prototypes", "dist.3.weight", "dist.3.bias", "oca.guidance.weight", "oca.guidance.bias"];

/// The role an entry called `name` takes in the merge (SPEC section 7).
pub fn role_of(name: &str) -> Role {
    BASE_NAMES.iter().find(|(n, _)| *n == name).map_or(Role::Novel, |&(_, k)| Role::Base(k))
}

/// Why a vocabulary was refused. Each message is one line naming the entry and the cause.
#[derive(Clone, Debug, PartialEq)]
#[non_exhaustive]
pub enum VocabError {
    /// Fewer than 1 or more than 16 entries.
    Count(usize),
    /// The number of names and of text rows differ.
    NamesVsRows {
        /// Names given.
        names: usize,
        /// Text rows given.
        rows: usize,
    },
    /// An entry name that is empty, longer than 31 bytes or holds a NUL.
    BadName {
        /// Index of the entry.
        index: usize,
        /// The name.
        name: String,
    },
    /// The same name twice.
    DuplicateName(String),
    /// Two entries naming the same occupancy-head class.
    DuplicateRole {
        /// The head channel k.
        role: u8,
        /// The second entry's name.
        name: String,
    },
    /// A text row whose width is not the model's embedding width.
    Dimension {
        /// The entry's name.
        name: String,
        /// Its width.
        got: usize,
        /// The model's (512).
        want: usize,
    },
    /// A text row holding NaN or an infinity.
    NonFinite {
        /// The entry's name.
        name: String,
        /// Index of the first bad element.
        element: usize,
    },
    /// A text row of norm 0 (it has no direction to align).
    ZeroText(String),
    /// The model blob failed the container checks.
    Model(o3n_core::Error),
    /// A host tensor of the model blob is missing or malformed.
    ModelTensor {
        /// The tensor's name.
        tensor: &'static str,
        /// What is wrong with it.
        reason: String,
    },
    /// NMA refused (a divergent walk, a zero prototype).
    Nma(NmaError),
    /// A folded value is not finite in f32 (the embeddings or weights are too large).
    Overflow(&'static str),
    /// Writing or re-reading the blob failed (a bug: the inputs were checked).
    Internal(String),
}

impl fmt::Display for VocabError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let max = PRESET.max_vocab;
        match self {
            VocabError::Count(n) => write!(f, "vocabulary of {n} entries; 1 to {max} allowed"),
            VocabError::NamesVsRows { names, rows } => {
                write!(f, "{names} names but {rows} text embeddings; give one name per row")
            }
            VocabError::BadName { index, name } => write!(
                f,
                "entry {index} name {name:?}: names must be 1 to {MAX_NAME_BYTES} bytes of UTF-8 \
                 without NUL"
            ),
            VocabError::DuplicateName(n) => write!(f, "duplicate vocabulary name {n:?}"),
            VocabError::DuplicateRole { role, name } => {
                write!(f, "entry {name:?} names base class {role} a second time")
            }
            VocabError::Dimension { name, got, want } => {
                write!(f, "text embedding of {name:?} has dimension {got}; the model's is {want}")
            }
            VocabError::NonFinite { name, element } => {
                write!(f, "text embedding of {name:?} has a NaN or infinite value at {element}")
            }
            VocabError::ZeroText(n) => write!(f, "text embedding of {n:?} is all zeros"),
            VocabError::Model(e) => write!(f, "model blob: {e}"),
            VocabError::ModelTensor { tensor, reason } => {
                write!(f, "model blob tensor {tensor}: {reason}")
            }
            VocabError::Nma(e) => write!(f, "{e}"),
            VocabError::Overflow(t) => write!(f, "folded {t} overflows f32"),
            VocabError::Internal(e) => write!(f, "internal error writing the vocabulary: {e}"),
        }
    }
}

impl std::error::Error for VocabError {}

impl From<NmaError> for VocabError {
    fn from(e: NmaError) -> Self {
        VocabError::Nma(e)
    }
}

/// What the compiler reports about one entry.
#[derive(Clone, Debug, PartialEq)]
pub struct EntryReport {
    /// The entry's name.
    pub name: String,
    /// Its role in the merge.
    pub role: Role,
    /// The prototype row the cosines are measured against: the entry's own class when its
    /// name is one of [`PROTOTYPE_ROWS`], else the most similar prototype before NMA.
    pub prototype: usize,
    /// That prototype's class name, when the model has the six rows of [`PROTOTYPE_ROWS`].
    pub prototype_name: Option<&'static str>,
    /// True when `prototype` is the entry's own class.
    pub own_class: bool,
    /// `cos(T0_l, P0_p)` before NMA.
    pub cos_before: f64,
    /// `cos(T~_l, P0_p)` after NMA.
    pub cos_after: f64,
}

/// A compiled vocabulary.
#[derive(Clone, Debug)]
pub struct Compiled {
    /// The `O3NV` blob, accepted by [`o3n_core::Vocab::parse`].
    pub bytes: Vec<u8>,
    /// `T~` (Nc x 512, f64), the aligned texts the blob was folded from.
    pub aligned: DMatrix<f64>,
    /// One report per entry, in entry order.
    pub entries: Vec<EntryReport>,
    /// The checksum field of the model blob (stored as `model_checksum`).
    pub model_checksum: u32,
    /// The spectral radius of `beta^2 A` NMA ran with (below 1).
    pub spectral_radius: f64,
}

/// The host tensors of a model blob, widened to f64.
struct HostTensors {
    /// `nma.prototypes`, Np x D.
    prototypes: DMatrix<f64>,
    /// `dist.3.weight` as D x H (`V = W h + b`).
    w: DMatrix<f64>,
    /// `dist.3.bias`, D.
    b: DVector<f64>,
    /// `oca.guidance.weight`, d_o x D.
    gw: DMatrix<f64>,
    /// `oca.guidance.bias`, d_o.
    gb: DVector<f64>,
    /// The model blob's checksum field.
    checksum: u32,
}

/// One host tensor as f64, `rows x cols`: the first dimension is the rows, the product of the
/// others the columns (a 1x1x1 conv's weight may be stored as `512 x 32`, `512 x 32 x 1 x 1`,
/// ...); a vector is one row.
fn host_tensor(
    blob: &Blob<'_>,
    tensor: &'static str,
    rows: Option<usize>,
    cols: usize,
) -> Result<DMatrix<f64>, VocabError> {
    let bad = |reason: String| VocabError::ModelTensor { tensor, reason };
    let e: Entry<'_> = blob.find(tensor).map_err(|e| bad(e.to_string()))?;
    let data = e.f32s().map_err(|err| bad(format!("{err} (the compiler reads f32)")))?;
    let shape = e.shape();
    // Rank 0 or 1: one row. Otherwise the first dimension is the rows, the rest the columns.
    let (lead, rest) = match shape {
        [] => (1, 1),
        [n] => (1, *n),
        [r, tail @ ..] => (*r, tail.iter().product()),
    };
    if rest != cols || lead == 0 || rows.is_some_and(|r| r != lead) {
        let want = rows.map_or(format!("N x {cols}"), |r| format!("{r} x {cols}"));
        return Err(bad(format!("shape {shape:?}, expected {want}")));
    }
    if let Some(i) = data.iter().position(|x| !x.is_finite()) {
        return Err(bad(format!("element {i} is not finite")));
    }
    Ok(DMatrix::from_iterator(cols, lead, data.iter().map(|&x| f64::from(x))).transpose())
}

impl HostTensors {
    fn read(model: &[u8]) -> Result<Self, VocabError> {
        let blob = Blob::parse(model, Kind::Weights, PRESET.id, PRESET.shape_hash())
            .map_err(VocabError::Model)?;
        let (d, h, o) = (PRESET.emb, PRESET.dist_hidden, PRESET.d_o);
        let vector =
            |t, n| host_tensor(&blob, t, Some(1), n).map(|m| DVector::from_row_slice(m.as_slice()));
        let b = vector("dist.3.bias", d)?;
        let gb = vector("oca.guidance.bias", o)?;
        Ok(HostTensors {
            prototypes: host_tensor(&blob, "nma.prototypes", None, d)?,
            w: host_tensor(&blob, "dist.3.weight", Some(d), h)?,
            b,
            gw: host_tensor(&blob, "oca.guidance.weight", Some(o), d)?,
            gb,
            checksum: blob.header.checksum,
        })
    }
}

/// Check names and texts: count, names, roles, widths, finiteness.
fn validate<S: AsRef<str>, R: AsRef<[f32]>>(names: &[S], text: &[R]) -> Result<(), VocabError> {
    let n = names.len();
    if n == 0 || n > PRESET.max_vocab {
        return Err(VocabError::Count(n));
    }
    if text.len() != n {
        return Err(VocabError::NamesVsRows { names: n, rows: text.len() });
    }
    let mut seen_roles = [false; 4];
    for (i, name) in names.iter().map(AsRef::as_ref).enumerate() {
        if name.is_empty() || name.len() > MAX_NAME_BYTES || name.contains('\0') {
            return Err(VocabError::BadName { index: i, name: name.to_string() });
        }
        if names[..i].iter().any(|m| m.as_ref() == name) {
            return Err(VocabError::DuplicateName(name.to_string()));
        }
        if let Role::Base(k) = role_of(name) {
            if std::mem::replace(&mut seen_roles[usize::from(k)], true) {
                return Err(VocabError::DuplicateRole { role: k, name: name.to_string() });
            }
        }
    }
    for (name, row) in names.iter().map(AsRef::as_ref).zip(text.iter().map(AsRef::as_ref)) {
        if row.len() != PRESET.emb {
            return Err(VocabError::Dimension {
                name: name.to_string(),
                got: row.len(),
                want: PRESET.emb,
            });
        }
        if let Some(element) = row.iter().position(|x| !x.is_finite()) {
            return Err(VocabError::NonFinite { name: name.to_string(), element });
        }
        if row.iter().all(|&x| x == 0.0) {
            return Err(VocabError::ZeroText(name.to_string()));
        }
    }
    Ok(())
}

/// `m` in row-major order, rounded to f32.
fn row_major_f32(m: &DMatrix<f64>) -> Vec<f32> {
    m.transpose().iter().map(|&x| x as f32).collect()
}

/// Rounded to f32, refusing values that overflow.
fn finite_f32(what: &'static str, v: Vec<f32>) -> Result<Vec<f32>, VocabError> {
    if v.iter().all(|x| x.is_finite()) {
        Ok(v)
    } else {
        Err(VocabError::Overflow(what))
    }
}

/// Compile a vocabulary with the SPEC's NMA constants (`beta` 0.1, `lambda` 1.0).
///
/// # Shapes
/// `names`: Nc (1 to 16), `text`: Nc rows of 512 (any norm; NMA normalises them).
///
/// # Errors
/// As [`compile_with`].
pub fn compile<S: AsRef<str>, R: AsRef<[f32]>>(
    model: &[u8],
    names: &[S],
    text: &[R],
) -> Result<Compiled, VocabError> {
    compile_with(model, names, text, Params::default())
}

/// Compile a vocabulary: validate the entries, run NMA against the model's prototypes with
/// `params`, fold with `dist.3` and `oca.guidance`, and write the `O3NV` blob in
/// `docs/FORMAT.md`'s order. `model` is an `O3NW` blob for the `tiny` preset (in memory
/// aligned to 4 bytes, as [`crate::blob::Aligned`] gives).
///
/// # Shapes
/// As [`compile`].
///
/// # Errors
/// [`VocabError::Count`] (0 or more than 16 entries), [`VocabError::NamesVsRows`],
/// [`VocabError::BadName`], [`VocabError::DuplicateName`], [`VocabError::DuplicateRole`],
/// [`VocabError::Dimension`] (a row that is not 512 wide), [`VocabError::NonFinite`],
/// [`VocabError::ZeroText`]; [`VocabError::Model`] and [`VocabError::ModelTensor`] for a bad
/// model blob; [`VocabError::Nma`] when the walk diverges; [`VocabError::Overflow`].
pub fn compile_with<S: AsRef<str>, R: AsRef<[f32]>>(
    model: &[u8],
    names: &[S],
    text: &[R],
    params: Params,
) -> Result<Compiled, VocabError> {
    validate(names, text)?;
    let host = HostTensors::read(model)?;
    let nc = names.len();
    let d = PRESET.emb;
    let t0 = DMatrix::from_fn(nc, d, |l, o| f64::from(text[l].as_ref()[o]));
    let p0 = &host.prototypes;
    let spectral_radius = nma::spectral_radius(&t0, p0, params)?;
    let aligned = nma::closed_form(&t0, p0, params)?;

    // SPEC section 6: M (row l = W^T T~_l), t_b = T~ b, |T~_l|, G = W^T W, g = W^T b, |b|^2.
    let m = &aligned * &host.w;
    let t_b = &aligned * &host.b;
    let t_norm: Vec<f32> = aligned.row_iter().map(|r| r.norm() as f32).collect();
    let gram = host.w.transpose() * &host.w;
    let g = host.w.transpose() * &host.b;
    let b_sq = host.b.norm_squared();
    let mut guidance = &aligned * host.gw.transpose();
    for mut row in guidance.row_iter_mut() {
        for (x, &bias) in row.iter_mut().zip(host.gb.iter()) {
            *x = (*x + bias).max(0.0);
        }
    }

    let mut name_bytes = vec![0u8; nc * NAME_BYTES];
    for (field, name) in name_bytes.chunks_exact_mut(NAME_BYTES).zip(names) {
        field[..name.as_ref().len()].copy_from_slice(name.as_ref().as_bytes());
    }
    let roles: Vec<u8> = names
        .iter()
        .map(|n| match role_of(n.as_ref()) {
            Role::Base(k) => k,
            Role::Novel => 0,
        })
        .collect();

    let h = PRESET.dist_hidden;
    let internal = |e: anyhow::Error| VocabError::Internal(format!("{e:#}"));
    // A vocabulary for an int8 model is int8 too: it carries OCA's q and k biases with the
    // guidance folded in, at the int8 model's accumulator scales.
    let int8_model = o3n_core::qweights::QWeights::parse(model).ok();
    let precision = if int8_model.is_some() { Precision::Int8 } else { Precision::F32 };
    let mut w = BlobWriter::new(Kind::Vocab, precision, PRESET);
    w.add_u8("names", &[nc, NAME_BYTES], &name_bytes).map_err(internal)?;
    w.add_u8("roles", &[nc], &roles).map_err(internal)?;
    w.add_i32("model_checksum", &[1], &[host.checksum as i32]).map_err(internal)?;
    w.add_f32("m", &[nc, h], &finite_f32("m", row_major_f32(&m))?).map_err(internal)?;
    let t_b: Vec<f32> = t_b.iter().map(|&x| x as f32).collect();
    w.add_f32("t_b", &[nc], &finite_f32("t_b", t_b)?).map_err(internal)?;
    w.add_f32("t_norm", &[nc], &finite_f32("t_norm", t_norm)?).map_err(internal)?;
    w.add_f32("gram", &[h, h], &finite_f32("gram", row_major_f32(&gram))?).map_err(internal)?;
    let g: Vec<f32> = g.iter().map(|&x| x as f32).collect();
    w.add_f32("g", &[h], &finite_f32("g", g)?).map_err(internal)?;
    w.add_f32("b_sq", &[1], &finite_f32("b_sq", vec![b_sq as f32])?).map_err(internal)?;
    let guidance = finite_f32("guidance", row_major_f32(&guidance))?;
    w.add_f32("guidance", &[nc, PRESET.d_o], &guidance).map_err(internal)?;
    if let Some(qw) = &int8_model {
        let [qb, kb] = qk_biases(qw, &guidance, nc);
        w.add_i32("q_bias", &[nc, PRESET.d_o], &qb).map_err(internal)?;
        w.add_i32("k_bias", &[nc, PRESET.d_o], &kb).map_err(internal)?;
    }
    let bytes = w.finish().map_err(internal)?;

    // The device's reader must take what we wrote.
    let aligned_copy = crate::blob::Aligned::from_bytes(&bytes);
    Vocab::parse(aligned_copy.bytes(), &PRESET)
        .map_err(|e| VocabError::Internal(format!("the core refuses the blob: {e}")))?;

    let entries = report(names, &t0, &aligned, p0);
    Ok(Compiled { bytes, aligned, entries, model_checksum: host.checksum, spectral_radius })
}

/// OCA's q and k biases per class for an int8 model, in accumulator units: the model's bias
/// plus the guidance columns' contribution, `round(sum_g w[o, d_o + g] gt_l[g] / s_ln1)`
/// (the int8 weights act on the quantised LayerNorm output of scale `s_ln1`).
fn qk_biases(qw: &o3n_core::qweights::QWeights<'_>, guidance: &[f32], nc: usize) -> [Vec<i32>; 2] {
    let d = PRESET.d_o;
    let s_ln1 = f64::from(qw.q.get(o3n_core::qtensor::OCA + o3n_core::qtensor::oca::LN1).scale);
    let cin = d + 8;
    [qw.model.oca.q, qw.model.oca.k].map(|lin| {
        let mut out = Vec::with_capacity(nc * d);
        for l in 0..nc {
            for o in 0..d {
                let g: f64 = (0..8)
                    .map(|j| f64::from(lin.w[o * cin + d + j]) * f64::from(guidance[l * 8 + j]))
                    .sum();
                let b = f64::from(lin.bias[o]) + (g / s_ln1).round();
                out.push(b.clamp(f64::from(i32::MIN), f64::from(i32::MAX)) as i32);
            }
        }
        out
    })
}

/// Before/after cosines of every entry to its own prototype (or the most similar one).
fn report<S: AsRef<str>>(
    names: &[S],
    t0: &DMatrix<f64>,
    aligned: &DMatrix<f64>,
    p0: &DMatrix<f64>,
) -> Vec<EntryReport> {
    let known = p0.nrows() == PROTOTYPE_ROWS.len();
    let cos = |a: &DMatrix<f64>, l: usize, p: usize| nma::cosine(a.row(l).iter(), p0.row(p).iter());
    names
        .iter()
        .enumerate()
        .map(|(l, name)| {
            let name = name.as_ref();
            let own = if known { PROTOTYPE_ROWS.iter().position(|&p| p == name) } else { None };
            let prototype = own.unwrap_or_else(|| {
                (0..p0.nrows())
                    .map(|p| (p, cos(t0, l, p)))
                    .fold((0, f64::NEG_INFINITY), |best, c| if c.1 > best.1 { c } else { best })
                    .0
            });
            EntryReport {
                name: name.to_string(),
                role: role_of(name),
                prototype,
                prototype_name: known.then(|| PROTOTYPE_ROWS[prototype]),
                own_class: own.is_some(),
                cos_before: cos(t0, l, prototype),
                cos_after: cos(aligned, l, prototype),
            }
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn roles_follow_exact_names() {
        assert_eq!(role_of("person"), Role::Base(1));
        assert_eq!(role_of("vegetation"), Role::Base(2));
        assert_eq!(role_of("terrain"), Role::Base(3));
        assert_eq!(role_of("Person"), Role::Novel);
        assert_eq!(role_of("box"), Role::Novel);
    }

    #[test]
    fn names_are_checked_before_the_model() {
        let row = vec![1.0f32; 512];
        let long = "x".repeat(MAX_NAME_BYTES + 1);
        let e = compile(&[], &[long.as_str()], &[&row[..]]).unwrap_err();
        assert!(matches!(e, VocabError::BadName { index: 0, .. }), "{e}");
        let e = compile(&[], &["a", "b"], &[&row[..]]).unwrap_err();
        assert_eq!(e, VocabError::NamesVsRows { names: 2, rows: 1 });
        let e = compile(&[], &["a"], &[&[0.0f32; 512][..]]).unwrap_err();
        assert_eq!(e, VocabError::ZeroText("a".into()));
        let e = compile(&[], &["a"], &[&row[..]]).unwrap_err();
        assert_eq!(e, VocabError::Model(o3n_core::Error::Truncated));
    }
}
