#!/usr/bin/env bash
# Proof that the int8 firmware path of o3n-core has no reachable panic (issue #8, item 4).
#
# tests/panic-probe links that path (the weights, calibration and vocabulary parsers, then
# `frame_slot` and `infer_int8_in_arena`) with a panic handler that calls a symbol defined
# nowhere, for each firmware board's CPU with the firmware's release profile (opt-level 3, fat
# LTO, one codegen unit, panic=abort). The link succeeds only if the optimiser removed every
# call to the panic machinery: "links: no reachable panic" is the proof.
#
# When a link fails, the probe is linked again with unresolved symbols ignored, and every
# remaining call to a core::panicking / slice-index failure function is listed by the
# innermost o3n-core source line of its inlining chain (where to look). Exit status 1 then.
#
# Needs: rustup targets thumbv7em-none-eabihf and thumbv8m.main-none-eabihf, the llvm-tools
# component (both installed here if missing) and binutils' addr2line.
set -euo pipefail
cd "$(dirname "$0")/panic-probe"
rustup component add llvm-tools >/dev/null 2>&1 || true
objdump=$(find "$(rustc --print sysroot)" -name llvm-objdump -type f | head -1)

list_sites() { # target: why the link failed, by o3n-core source line
    local target=$1 elf=target/$1/release/o3n-panic-probe
    cargo rustc --release --target "$target" -q -- -C link-arg=--unresolved-symbols=ignore-all
    local addrs
    addrs=$("$objdump" -d --demangle "$elf" |
        grep -E '\sbl?(\.w)?\s.*<(core::panicking::|core::slice::index::|core::option::(unwrap|expect)_failed|core::result::unwrap_failed)' |
        awk '{print "0x" $1}' | tr -d : || true)
    echo "panic call sites: $(echo "$addrs" | grep -c . || true)"
    [ -z "$addrs" ] && return 0
    # Each address's inlining chain (innermost first); report its first o3n-core frame.
    addr2line -i -a -e "$elf" $addrs | awk '
      /^0x/ { if (site != "") print site; site = ""; next }
      { if (site == "" && $1 ~ /\/core\/src\// && $1 !~ /\/library\//) site = $1 }
      END { if (site != "") print site }' |
        sed -E 's#.*/core/src/#core/src/#' | sort | uniq -c | sort -rn
}

status=0
log=$(mktemp)
trap 'rm -f "$log"' EXIT
for board in "thumbv7em-none-eabihf cortex-m7" "thumbv8m.main-none-eabihf cortex-m55"; do
    read -r target cpu <<<"$board"
    rustup target add "$target" >/dev/null 2>&1 || true
    export RUSTFLAGS="-C target-cpu=$cpu"
    # The probe's own artifacts: touching main.rs makes cargo relink, so a stale ELF never
    # passes for a fresh one.
    touch src/main.rs
    if cargo build --release --target "$target" -q 2>"$log"; then
        echo "$target ($cpu): links: no reachable panic"
    else
        if grep -q o3n_core_reached_a_panic "$log"; then
            echo "$target ($cpu): a panic is reachable (the link needs o3n_core_reached_a_panic)"
            list_sites "$target"
        else
            cat "$log"
            echo "$target ($cpu): the probe did not build"
        fi
        status=1
    fi
done
exit $status
