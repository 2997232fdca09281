#!/usr/bin/env bash
# Where the firmware spends its instructions, by function (a developer's tool; no test runs it).
#
#   bash firmware-sim/hot.sh m7|m55 [CASE] [TOP]
#
# Runs the firmware the firmware test built (run that first: cargo test --release -p o3n-tests
# --test firmware -- --ignored) on CASE (default a-default) in QEMU with the block-counting
# plugin (plugin/hot.c), and prints the TOP (default 40) functions by executed instructions,
# inlined code counted in the function it was inlined into. With O3N_HOT_LINES=1 it prints the
# hottest source lines instead, each with the function it was inlined into (addr2line's
# innermost inlined frame; slower). With O3N_HOT_BLOCKS=N it prints the N hottest translation blocks
# with their disassembly instead.
set -euo pipefail
cd "$(dirname "$0")/.."
board=${1:?m7 or m55}
case_name=${2:-a-default}
top=${3:-40}
case $board in
  m7) machine=mps2-an500 target=thumbv7em-none-eabihf ;;
  m55) machine=mps3-an547 target=thumbv8m.main-none-eabihf ;;
  *) echo "board: m7 or m55" >&2; exit 2 ;;
esac
elf=firmware-sim/target/$target/release/o3n-firmware
# The firmware test's run directory, in the integration tests' temporary directory.
tmpdir=${CARGO_TARGET_DIR:-target}/tmp
runs=$tmpdir/firmware/runs
[ -f "$elf" ] && [ -d "$runs" ] || { echo "no firmware build: run the firmware test first" >&2; exit 1; }
work=$(mktemp -d)
trap 'rm -rf "$work"' EXIT
gcc -shared -fPIC -O2 -Wall -I firmware-sim/plugin -o "$work/libo3n-hot.so" firmware-sim/plugin/hot.c
(cd "$runs" && qemu-system-arm -machine "$machine" -display none -monitor none -serial null \
  -semihosting-config "enable=on,target=native,arg=o3n-firmware,arg=$case_name" \
  -plugin "$work/libo3n-hot.so,outfile=$work/blocks" -kernel "$OLDPWD/$elf" > /dev/null)
arm-none-eabi-nm -C --defined-only -n "$elf" > "$work/syms"
if [ "${O3N_HOT_LINES:-0}" = 1 ]; then
  awk '{print "0x" $1}' "$work/blocks" | arm-none-eabi-addr2line -e "$elf" -a -i -f -C > "$work/lines"
fi
if [ -n "${O3N_HOT_BLOCKS:-}" ]; then
  sort -k1,1 "$work/blocks" | awk '$1 != "error" { n[$1] = $2; c[$1] += $3 } END { for (p in n) print n[p] * c[p], p, n[p], c[p] }' |
    sort -rn | head -n "$O3N_HOT_BLOCKS" | while read -r total pc n count; do
      start=$((16#${pc#0x} & ~1))
      printf '\n%s instructions: %s, %s instructions x %s\n' "$(printf "%'d" "$total")" "$pc" "$n" "$count"
      arm-none-eabi-objdump -d -C --no-show-raw-insn --start-address="$start" \
        --stop-address="$((start + 4 * n + 4))" "$elf" | awk 'NR > 6' | head -n "$((n + 2))"
    done
  exit 0
fi
python3 - "$work" "$top" <<'PY'
import bisect, collections, os, sys
work, top = sys.argv[1], int(sys.argv[2])
syms = []
for line in open(os.path.join(work, "syms")):
    p = line.split(maxsplit=2)
    if len(p) == 3 and p[1] in "tTwW":
        syms.append((int(p[0], 16) & ~1, p[2].strip()))
syms.sort()
addrs = [a for a, _ in syms]
blocks = collections.Counter()
for line in open(os.path.join(work, "blocks")):
    pc, n, c = line.split()
    if pc != "error":
        blocks[int(pc, 16)] += int(n) * int(c)
total = sum(blocks.values())
where = collections.Counter()
path = os.path.join(work, "lines")
if os.path.exists(path):
    # addr2line -a -i: an address line, then (function, file:line) pairs, innermost first.
    cur, first = None, True
    for line in open(path):
        line = line.rstrip("\n")
        if line.startswith("0x"):
            cur, first, fn = int(line, 16), True, None
        elif fn is None:
            fn = line
        else:
            if first:
                i = bisect.bisect_right(addrs, cur) - 1
                outer = syms[i][1] if i >= 0 else "?"
                src = line.split(" (")[0].split("/library/")[-1].split("/src/")[-1]
                where[f"{outer[:70]}  <-  {src}  {fn[:50]}"] += blocks[cur]
                first = False
            fn = None
else:
    for pc, n in blocks.items():
        i = bisect.bisect_right(addrs, pc) - 1
        where[syms[i][1] if i >= 0 else "?"] += n
print(f"{total:>14,}  total")
for name, n in where.most_common(top):
    print(f"{n:>14,}  {100 * n / total:5.1f}%  {name[:150]}")
PY
