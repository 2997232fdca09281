//! Checked sub-slices for the passes' glue code.
//!
//! The memory plan and the parsed shapes make every buffer long enough, so these never fail
//! on a validated model; but the compiler cannot see that, and a slice index it cannot prove
//! is a panic on the firmware path (`tests/panic-sites.sh`). Each of these returns
//! [`Error::Internal`] instead.

use crate::error::Error;

/// `x[at..at + n]` and its variants, as `Result`s.
pub(crate) trait Span<T> {
    /// The first `n` elements.
    fn head(&self, n: usize) -> Result<&[T], Error>;
    /// The `n` elements from `at`.
    fn span(&self, at: usize, n: usize) -> Result<&[T], Error>;
    /// The first `n` elements, mutable.
    fn head_mut(&mut self, n: usize) -> Result<&mut [T], Error>;
    /// The `n` elements from `at`, mutable.
    fn span_mut(&mut self, at: usize, n: usize) -> Result<&mut [T], Error>;
}

impl<T> Span<T> for [T] {
    fn head(&self, n: usize) -> Result<&[T], Error> {
        self.get(..n).ok_or(Error::Internal)
    }
    fn span(&self, at: usize, n: usize) -> Result<&[T], Error> {
        let end = at.checked_add(n).ok_or(Error::Internal)?;
        self.get(at..end).ok_or(Error::Internal)
    }
    fn head_mut(&mut self, n: usize) -> Result<&mut [T], Error> {
        self.get_mut(..n).ok_or(Error::Internal)
    }
    fn span_mut(&mut self, at: usize, n: usize) -> Result<&mut [T], Error> {
        let end = at.checked_add(n).ok_or(Error::Internal)?;
        self.get_mut(at..end).ok_or(Error::Internal)
    }
}
