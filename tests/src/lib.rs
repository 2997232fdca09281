//! Golden-output suites: the committed cases under `tests/golden/`, produced by the PyTorch
//! reference in `tests/reference/`, and the helpers that read them.
#![deny(missing_docs)]
