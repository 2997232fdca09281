//! The header check of `o3n-capi` lives in `tests/header.rs`: `capi/include/o3n.h` is what
//! cbindgen makes of the crate with `capi/cbindgen.toml`, and it compiles without a warning as
//! C99 and as C++11. `O3N_BLESS=1 cargo test -p o3n-capi-header` rewrites the header.
#![no_std]
