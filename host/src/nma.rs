//! Natural Modality Alignment (SPEC section 8), in f64: the closed form the vocabulary compiler
//! uses, the random walk it equals (kept for tests) and the spectral-radius check that decides
//! whether the two agree.
//!
//! With `T0` (Nt x 512, the text embeddings) and `P0` (Np x 512, the model's prototypes), rows
//! L2-normalised, `S = lambda cos(T0, P0)` (Nt x Np) and `A = S S^T`:
//!
//! `T~ = (1 - beta) (I - beta^2 A)^-1 (beta S P0 + T0)`,
//!
//! the fixed point of `P^k = beta S^T T^{k-1} + (1 - beta) P0`,
//! `T^k = beta S P^k + (1 - beta) T0`, which exists only when the spectral radius of
//! `beta^2 A` is below 1. `T~` is not renormalised.

use std::fmt;

use nalgebra::SymmetricEigen;

/// The matrix type of this API, re-exported so callers need no nalgebra dependency of their
/// own.
pub use nalgebra::DMatrix;

/// The SPEC's walk weight `beta`.
pub const BETA: f64 = 0.1;
/// The SPEC's affinity scale `lambda`.
pub const LAMBDA: f64 = 1.0;

/// The two constants of NMA.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Params {
    /// Walk weight `beta` (SPEC: 0.1).
    pub beta: f64,
    /// Affinity scale `lambda` (SPEC: 1.0).
    pub lambda: f64,
}

impl Default for Params {
    fn default() -> Self {
        Params { beta: BETA, lambda: LAMBDA }
    }
}

/// Why NMA refused.
#[derive(Clone, Copy, Debug, PartialEq)]
#[non_exhaustive]
pub enum NmaError {
    /// The spectral radius of `beta^2 A` is not below 1: the walk diverges and the closed form
    /// is not its limit.
    Diverges {
        /// The spectral radius found.
        radius: f64,
    },
    /// Texts and prototypes have different widths, or one of them has no rows.
    Shape {
        /// Rows x columns of `T0`.
        text: (usize, usize),
        /// Rows x columns of `P0`.
        prototypes: (usize, usize),
    },
    /// A row cannot be L2-normalised: its norm is zero or not finite.
    BadRow {
        /// True for a row of `T0`, false for one of `P0`.
        text: bool,
        /// The row's index.
        row: usize,
    },
    /// `beta` or `lambda` is not finite.
    BadParams,
    /// `I - beta^2 A` is singular (cannot happen when the radius is below 1; reported, not
    /// assumed).
    Singular,
}

impl fmt::Display for NmaError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match *self {
            NmaError::Diverges { radius } => write!(
                f,
                "NMA: the spectral radius of beta^2 A is {radius:.4} >= 1; the walk diverges"
            ),
            NmaError::Shape { text, prototypes } => write!(
                f,
                "NMA: texts are {} x {} but prototypes {} x {} (same width, at least one row each)",
                text.0, text.1, prototypes.0, prototypes.1
            ),
            NmaError::BadRow { text, row } => write!(
                f,
                "NMA: {} row {row} has a zero or non-finite norm and cannot be normalised",
                if text { "text" } else { "prototype" }
            ),
            NmaError::BadParams => write!(f, "NMA: beta and lambda must be finite"),
            NmaError::Singular => write!(f, "NMA: I - beta^2 A is singular"),
        }
    }
}

impl std::error::Error for NmaError {}

/// `m` with every row divided by its L2 norm.
///
/// # Errors
/// [`NmaError::BadRow`] (with `text` as given) for a row whose norm is zero or not finite.
pub fn unit_rows(m: &DMatrix<f64>, text: bool) -> Result<DMatrix<f64>, NmaError> {
    let mut out = m.clone();
    for (row, mut r) in out.row_iter_mut().enumerate() {
        let n = r.norm();
        if !(n.is_finite() && n > 0.0) {
            return Err(NmaError::BadRow { text, row });
        }
        r /= n;
    }
    Ok(out)
}

/// Normalised `T0`, `P0` and the affinity `S`.
type Prepared = (DMatrix<f64>, DMatrix<f64>, DMatrix<f64>);

/// Normalised `T0`, `P0` and the affinity `S = lambda cos(T0, P0)`.
fn prepare(t0: &DMatrix<f64>, p0: &DMatrix<f64>, params: Params) -> Result<Prepared, NmaError> {
    if t0.nrows() == 0 || p0.nrows() == 0 || t0.ncols() != p0.ncols() || t0.ncols() == 0 {
        return Err(NmaError::Shape { text: t0.shape(), prototypes: p0.shape() });
    }
    if !(params.beta.is_finite() && params.lambda.is_finite()) {
        return Err(NmaError::BadParams);
    }
    let t = unit_rows(t0, true)?;
    let p = unit_rows(p0, false)?;
    let s = (&t * p.transpose()) * params.lambda;
    Ok((t, p, s))
}

/// `S = lambda cos(T0, P0)` (Nt x Np), rows normalised first.
///
/// # Errors
/// [`NmaError::Shape`], [`NmaError::BadRow`], [`NmaError::BadParams`].
pub fn affinity(
    t0: &DMatrix<f64>,
    p0: &DMatrix<f64>,
    lambda: f64,
) -> Result<DMatrix<f64>, NmaError> {
    prepare(t0, p0, Params { beta: BETA, lambda }).map(|(_, _, s)| s)
}

/// Spectral radius of the symmetric `beta^2 S S^T`.
fn radius_of(s: &DMatrix<f64>, beta: f64) -> f64 {
    let a = (s * s.transpose()) * (beta * beta);
    let eig = SymmetricEigen::new(a);
    if eig.eigenvalues.iter().any(|x| x.is_nan()) {
        return f64::NAN;
    }
    eig.eigenvalues.iter().map(|x| x.abs()).fold(0.0, f64::max)
}

/// The spectral radius of `beta^2 A`, `A = S S^T` (symmetric, so its largest |eigenvalue|).
///
/// # Errors
/// [`NmaError::Shape`], [`NmaError::BadRow`], [`NmaError::BadParams`].
pub fn spectral_radius(
    t0: &DMatrix<f64>,
    p0: &DMatrix<f64>,
    params: Params,
) -> Result<f64, NmaError> {
    prepare(t0, p0, params).map(|(_, _, s)| radius_of(&s, params.beta))
}

/// The aligned texts `T~ = (1 - beta) (I - beta^2 A)^-1 (beta S P0 + T0)`, solved by LU.
///
/// # Shapes
/// `t0`: Nt x D, `p0`: Np x D (any row norms), result Nt x D.
///
/// # Errors
/// [`NmaError::Diverges`] when the spectral radius of `beta^2 A` is not below 1;
/// [`NmaError::Shape`], [`NmaError::BadRow`], [`NmaError::BadParams`], [`NmaError::Singular`].
pub fn closed_form(
    t0: &DMatrix<f64>,
    p0: &DMatrix<f64>,
    params: Params,
) -> Result<DMatrix<f64>, NmaError> {
    let (t, p, s) = prepare(t0, p0, params)?;
    let radius = radius_of(&s, params.beta);
    if radius.is_nan() || radius >= 1.0 {
        return Err(NmaError::Diverges { radius });
    }
    let beta = params.beta;
    let n = t.nrows();
    let lhs = DMatrix::<f64>::identity(n, n) - (&s * s.transpose()) * (beta * beta);
    let rhs = (&s * &p) * beta + &t;
    let x = lhs.lu().solve(&rhs).ok_or(NmaError::Singular)?;
    Ok(x * (1.0 - beta))
}

/// `steps` rounds of the walk `P^k = beta S^T T^{k-1} + (1 - beta) P0`,
/// `T^k = beta S P^k + (1 - beta) T0` from `T^0 = T0` (normalised). No radius check: this is
/// the definition the closed form is tested against.
///
/// # Shapes
/// As [`closed_form`].
///
/// # Errors
/// [`NmaError::Shape`], [`NmaError::BadRow`], [`NmaError::BadParams`].
pub fn iterate(
    t0: &DMatrix<f64>,
    p0: &DMatrix<f64>,
    params: Params,
    steps: usize,
) -> Result<DMatrix<f64>, NmaError> {
    let (t0, p0, s) = prepare(t0, p0, params)?;
    let beta = params.beta;
    let mut t = t0.clone();
    for _ in 0..steps {
        let pk = (s.transpose() * &t) * beta + &p0 * (1.0 - beta);
        t = (&s * pk) * beta + &t0 * (1.0 - beta);
    }
    Ok(t)
}

/// Cosine between row `i` of `a` and row `i` of `b` (a text and its own prototype); 0 for a
/// zero row.
///
/// # Shapes
/// `a` and `b` with the same width; the result has `min(rows)` entries.
pub fn row_cosines(a: &DMatrix<f64>, b: &DMatrix<f64>) -> Vec<f64> {
    a.row_iter().zip(b.row_iter()).map(|(x, y)| cosine(x.iter(), y.iter())).collect()
}

/// Cosine of two vectors given as iterators of equal length; 0 when either is zero.
pub(crate) fn cosine<'a>(
    x: impl Iterator<Item = &'a f64>,
    y: impl Iterator<Item = &'a f64>,
) -> f64 {
    let (mut xy, mut xx, mut yy) = (0.0, 0.0, 0.0);
    for (a, b) in x.zip(y) {
        xy += a * b;
        xx += a * a;
        yy += b * b;
    }
    let d = xx.sqrt() * yy.sqrt();
    if d > 0.0 {
        xy / d
    } else {
        0.0
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A small deterministic matrix with entries in [-1, 1).
    fn lcg(rows: usize, cols: usize, seed: u64) -> DMatrix<f64> {
        let mut s = seed;
        DMatrix::from_fn(rows, cols, |_, _| {
            s = s.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
            (s >> 11) as f64 / (1u64 << 53) as f64 * 2.0 - 1.0
        })
    }

    #[test]
    fn closed_form_is_the_limit_of_the_walk() {
        let (t, p) = (lcg(5, 16, 1), lcg(4, 16, 2));
        let c = closed_form(&t, &p, Params::default()).unwrap();
        let w = iterate(&t, &p, Params::default(), 100).unwrap();
        assert!((c - w).amax() < 1e-12);
    }

    #[test]
    fn strong_affinity_is_refused() {
        let t = DMatrix::from_element(8, 4, 1.0);
        let p = DMatrix::from_element(8, 4, 1.0);
        let e = closed_form(&t, &p, Params { beta: 0.1, lambda: 5.0 }).unwrap_err();
        // beta^2 * lambda^2 * Nt * Np = 0.01 * 25 * 64 = 16.
        match e {
            NmaError::Diverges { radius } => assert!((radius - 16.0).abs() < 1e-9),
            other => panic!("{other}"),
        }
        assert!(e.to_string().contains("diverges"));
    }

    #[test]
    fn zero_rows_and_mismatched_widths_are_refused() {
        let mut t = lcg(3, 8, 3);
        t.row_mut(1).fill(0.0);
        let p = lcg(2, 8, 4);
        assert_eq!(
            closed_form(&t, &p, Params::default()),
            Err(NmaError::BadRow { text: true, row: 1 })
        );
        assert!(matches!(
            closed_form(&lcg(3, 8, 3), &lcg(2, 7, 4), Params::default()),
            Err(NmaError::Shape { .. })
        ));
    }

    #[test]
    fn own_cosine_of_parallel_rows_is_one() {
        let a = lcg(3, 8, 5);
        let b = &a * 2.5;
        assert!(row_cosines(&a, &b).iter().all(|c| (c - 1.0).abs() < 1e-12));
    }
}
