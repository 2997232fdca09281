#!/usr/bin/env bash
# Miri over o3n-core's and o3n-capi's unit tests (issue #8, docs/ROBUSTNESS.md "Miri"): every test that is not
# gated with #[cfg_attr(miri, ignore = "slow under Miri ...")] runs in the interpreter, which
# fails on undefined behaviour, out-of-bounds or misaligned accesses (the blob views are
# zero-copy bytemuck casts) and arithmetic overflow.
#
# The tests run for armv7-unknown-linux-gnueabihf, not the host: libm computes sqrtf with
# inline assembly on x86_64 (SSE2) and aarch64 (NEON), which Miri cannot interpret, and uses
# its portable code on 32-bit ARM, as on the Cortex-M firmware; usize is 32 bits there too.
# Miri interprets the target, so no cross toolchain is needed.
set -euo pipefail
cd "$(dirname "$0")/.."

target=armv7-unknown-linux-gnueabihf
# Miri on the nightly already installed (adding two components); a nightly only if there is
# none: updating one downloads a whole toolchain, a minute of CI.
if ! cargo +nightly miri --version >/dev/null 2>&1; then
    rustup component add --toolchain nightly miri rust-src ||
        rustup toolchain install nightly --profile minimal --component miri,rust-src
fi
cargo +nightly miri setup --target "$target"
cargo +nightly miri test -p o3n-core --lib --locked --target "$target" "$@"
# The C API's pointer checks (null, alignment, unopened handles, overlaps), called as C calls
# them: every unit test of o3n-capi (capi/src/tests.rs).
cargo +nightly miri test -p o3n-capi --lib --locked --target "$target" "$@"
