#!/usr/bin/env bash
# The whole test suite, as CI runs it (.ci/run calls exactly this). It installs what it needs
# (the Cortex-M and aarch64 rustup targets; qemu-system-arm and gcc for the firmware; cmake,
# gcc-arm-none-eabi and newlib for the C API's example; qemu-user and the aarch64 cross gcc
# and glibc for the int8 suite on aarch64) and never needs PyTorch: the golden fixtures are
# committed.
set -euo pipefail
cd "$(dirname "$0")/.."

# Each step's header carries the seconds since the start, so a CI log shows where the time went.
step() { printf '\n==> [%ss] %s\n' "$SECONDS" "$*"; }

step "rustup targets and llvm-tools (the panic probe's objdump)"
rustup target add thumbv7em-none-eabihf thumbv8m.main-none-eabihf aarch64-unknown-linux-gnu
rustup component add llvm-tools

# Two checks keep one core busy for minutes each and need nothing the steps below build: Miri
# interprets on one thread, the panic probe is two fat-LTO links of one codegen unit. They run
# in the background beside the rest, each with its own target directory (target/miri,
# tests/panic-probe/target), into a log that is printed, with its verdict, at the end.
# The lane is its own process group (setsid), so a failure of the main line stops all of it.
lanes=$(mktemp -d)
step "in the background: tests/panic-sites.sh, then tests/miri.sh (printed at the end)"
setsid bash -c 'bash tests/panic-sites.sh >"$1/panic-sites.log" 2>&1; echo $? >"$1/panic-sites.rc"
  bash tests/miri.sh >"$1/miri.log" 2>&1; echo $? >"$1/miri.rc"' lane "$lanes" &
lane_pid=$!
trap 'kill -- -"$lane_pid" 2>/dev/null || true; rm -rf "$lanes"' EXIT
# The log of a background check and its exit status; fails the run if the check failed.
lane() {
  cat "$lanes/$1.log"
  [ "$(cat "$lanes/$1.rc")" = 0 ] || { printf '\n%s failed\n' "$1"; exit 1; }
}

step "firmware tools: qemu-system-arm (Debian's), gcc (the QEMU plugin), and for the C API: cmake, g++, gcc-arm-none-eabi with newlib; for aarch64: qemu-user (qemu-aarch64), gcc-aarch64-linux-gnu and its glibc"
missing=()
command -v qemu-system-arm >/dev/null || missing+=(qemu-system-arm)
command -v gcc >/dev/null || missing+=(gcc libc6-dev)
command -v g++ >/dev/null || missing+=(g++)
command -v cmake >/dev/null || missing+=(cmake)
command -v arm-none-eabi-gcc >/dev/null || missing+=(gcc-arm-none-eabi)
[ -e /usr/lib/arm-none-eabi/newlib/librdimon.a ] || missing+=(libnewlib-arm-none-eabi)
command -v qemu-aarch64 >/dev/null || missing+=(qemu-user)
command -v aarch64-linux-gnu-gcc >/dev/null || missing+=(gcc-aarch64-linux-gnu)
[ -e /usr/aarch64-linux-gnu/lib/crt1.o ] || missing+=(libc6-dev-arm64-cross)
if [ ${#missing[@]} -gt 0 ]; then
  sudo=(); [ "$(id -u)" -eq 0 ] || sudo=(sudo)
  "${sudo[@]}" apt-get update
  DEBIAN_FRONTEND=noninteractive "${sudo[@]}" apt-get install -y --no-install-recommends "${missing[@]}"
fi
qemu-system-arm --version | head -1
arm-none-eabi-gcc --version | head -1
cmake --version | head -1
qemu-aarch64 --version | head -1
aarch64-linux-gnu-gcc --version | head -1

step "rustfmt"
cargo fmt --all --check

step "clippy (all targets, warnings are errors)"
cargo clippy --workspace --all-targets --locked --features o3n-tests/golden-diff -- -D warnings

step "unit, property and golden tests"
cargo test --workspace --locked

step "int8 bit-exactness in the release profile (the same committed hashes)"
cargo test --release --locked -p o3n-tests --test golden_int8

# The integration tests' temporary directory (cargo's CARGO_TARGET_TMPDIR), absolute: the
# calibrated int8 model, the firmware blobs and the malformed-corpus bases the steps below read.
tmp="$(cd "${CARGO_TARGET_DIR:-target}" && pwd)/tmp"

step "int8 bit-exactness on aarch64-unknown-linux-gnu (Cortex-A Linux): golden_int8 cross-compiled with aarch64-linux-gnu-gcc and run under qemu-aarch64 (user mode) on the int8 model the step above calibrated; the same committed hashes (docs/ARCHITECTURE.md, \"Targets\")"
# Linker and runner here, not in a checked-in .cargo/config.toml: they are Debian's cross
# packages installed above, and a config would also apply on a native aarch64 host.
O3N_INT8_MODEL="$tmp/golden-int8/model.o3n" \
  CARGO_TARGET_AARCH64_UNKNOWN_LINUX_GNU_LINKER=aarch64-linux-gnu-gcc \
  CARGO_TARGET_AARCH64_UNKNOWN_LINUX_GNU_RUNNER="qemu-aarch64 -L /usr/aarch64-linux-gnu" \
  cargo test --release --locked -p o3n-tests --test golden_int8 --target aarch64-unknown-linux-gnu

step "int8 bit-exactness built for this machine's CPU (-C target-cpu=native: AVX2 or AVX-512 where it has them, the build tests/reference/bench.sh times; docs/PERFORMANCE.md): golden_int8 on the model calibrated above, the same committed hashes"
# Its own target folder (inside the workspace's), so the portable build above is not rebuilt.
O3N_INT8_MODEL="$tmp/golden-int8/model.o3n" RUSTFLAGS="-C target-cpu=native" \
  CARGO_TARGET_DIR="$(dirname "$tmp")/cpu-native" \
  cargo test --release --locked -p o3n-tests --test golden_int8

step "o3n-core for Cortex-M7 (thumbv7em-none-eabihf, no alloc); the C API's bare-metal code (its panic handler) through clippy"
cargo build -p o3n-core --release --locked --target thumbv7em-none-eabihf
cargo clippy -p o3n-capi --release --locked --target thumbv7em-none-eabihf --features panic-handler -- -D warnings

step "rustdoc (warnings are errors)"
RUSTDOCFLAGS="-D warnings" cargo doc --workspace --no-deps --locked

step "firmware-sim: rustfmt, clippy (with the malformed-corpus runner) and the host tests of its library (frame protocol, camera driver on embedded-hal-mock)"
(cd firmware-sim && cargo fmt --check -p o3n-firmware-sim -p o3n-firmware-malformed &&
  cargo clippy --locked --workspace --all-targets -- -D warnings &&
  cargo test --locked && RUSTDOCFLAGS="-D warnings" cargo doc --locked --no-deps --lib)

step "firmware on QEMU: every golden case on mps2-an500 (Cortex-M7) and mps3-an547 (Cortex-M55), bit-exact with the host; RAM, stack, instructions (docs/FIRMWARE.md)"
cargo test --release --locked -p o3n-tests --test firmware -- --ignored --nocapture

step "malformed-blob corpus on QEMU: every case of tests/malformed/MANIFEST.tsv through the core's parsers on both boards gives its documented error (docs/ROBUSTNESS.md)"
cargo test --release --locked -p o3n-tests --test firmware_malformed -- --ignored --nocapture

step "the C API from C: capi/examples/golden through capi/CMakeLists.txt, with gcc on the host and gcc-arm-none-eabi + newlib on both QEMU boards; every golden case gives the committed hashes, every bad call its status; flash and RAM within 10 % of the Rust firmware's (docs/C-API.md)"
cargo test --release --locked -p o3n-tests --test capi_c -- --ignored --nocapture

step "firmware-sim: clippy of the firmware and the corpus runner for both thumb targets (the blobs the steps above wrote)"
(cd firmware-sim && for t in thumbv7em-none-eabihf thumbv8m.main-none-eabihf; do
  O3N_FW_BLOBS="$tmp/firmware/blobs" cargo clippy --locked --release --target "$t" -- -D warnings
  O3N_FW_MALFORMED="$tmp/firmware-malformed/bases" cargo clippy --locked --release \
    -p o3n-firmware-malformed --target "$t" -- -D warnings
done)

step "waiting for the background checks"
wait "$lane_pid"

step "no reachable panic on the firmware path: the parsers, the int8 pass and the C API's entry points link for Cortex-M7 and Cortex-M55 with a panic handler that calls an undefined symbol (docs/ROBUSTNESS.md; ran in the background)"
lane panic-sites

step "Miri over o3n-core's and o3n-capi's unit tests (armv7; the slow ones are gated or smaller under Miri, docs/ROBUSTNESS.md; ran in the background)"
lane miri

printf '\nall checks passed in %ss\n' "$SECONDS"
