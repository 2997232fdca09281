#!/usr/bin/env bash
# The whole test suite, as CI runs it (.ci/run calls exactly this). It installs what it needs
# (the Cortex-M rustup targets) and never needs PyTorch: the golden fixtures are committed.
set -euo pipefail
cd "$(dirname "$0")/.."

step() { printf '\n==> %s\n' "$*"; }

step "rustup targets"
rustup target add thumbv7em-none-eabihf thumbv8m.main-none-eabihf

step "rustfmt"
cargo fmt --all --check

step "clippy (all targets, warnings are errors)"
cargo clippy --workspace --all-targets --locked -- -D warnings

step "unit, property and golden tests"
cargo test --workspace --locked

step "int8 bit-exactness in the release profile (the same committed hashes)"
cargo test --release --locked -p o3n-tests --test golden_int8

step "o3n-core for Cortex-M7 (thumbv7em-none-eabihf, no alloc)"
cargo build -p o3n-core --release --locked --target thumbv7em-none-eabihf

step "rustdoc (warnings are errors)"
RUSTDOCFLAGS="-D warnings" cargo doc --workspace --no-deps --locked

printf '\nall checks passed\n'
