#!/usr/bin/env bash
# Where the int8 firmware path of o3n-core can still panic: links tests/panic-probe for
# Cortex-M7 (fat LTO, opt-level 3) with its undefined-symbol panic handler ignored, then lists
# every call to a core::panicking / slice-index failure function by the innermost o3n-core
# source line of its inlining chain. "panic call sites: 0" means the probe links as is.
# Needs: rustup component llvm-tools (installed here if missing) and binutils' addr2line.
set -euo pipefail
cd "$(dirname "$0")/panic-probe"
rustup target add thumbv7em-none-eabihf >/dev/null 2>&1 || true
rustup component add llvm-tools >/dev/null 2>&1 || true
objdump=$(find "$(rustc --print sysroot)" -name llvm-objdump -type f | head -1)
cargo rustc --release --target thumbv7em-none-eabihf -q -- -C link-arg=--unresolved-symbols=ignore-all
elf=target/thumbv7em-none-eabihf/release/o3n-panic-probe
addrs=$("$objdump" -d --demangle "$elf" |
  grep -E '\sbl?(\.w)?\s.*<(core::panicking::|core::slice::index::|core::option::(unwrap|expect)_failed|core::result::unwrap_failed)' |
  awk '{print "0x" $1}' | tr -d :)
echo "panic call sites: $(echo "$addrs" | grep -c . || true)"
[ -z "$addrs" ] && exit 0
# Each address's inlining chain (innermost first); report its first o3n-core frame.
addr2line -i -a -e "$elf" $addrs | awk '
  /^0x/ { if (site != "") print site; site = ""; next }
  { if (site == "" && $1 ~ /\/core\/src\// && $1 !~ /\/library\//) site = $1 }
  END { if (site != "") print site }' |
  sed -E 's#.*/core/src/#core/src/#' | sort | uniq -c | sort -rn
