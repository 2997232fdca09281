#!/usr/bin/env bash
# Host timings in one run, one thread each, on golden case a-default: the PyTorch reference in
# float32 (bench_torch.py), then the Rust f32 and int8 passes (the `passes` bench, the two in
# turn); a table of medians and their ratios to PyTorch's (docs/PERFORMANCE.md).
#
#   tests/reference/bench.sh [--runs N] [--warmup N] [--target-cpu CPU]
#                            (default 11 timed runs after 2, target CPU `native`)
#
# The Rust bench is built for --target-cpu (rustc's `-C target-cpu`): `native`, the default,
# for the vector units of the machine it runs on, as PyTorch's wheel picks its kernels for the
# machine at run time; `x86-64` is the workspace's portable build (SSE2). Any other than
# `x86-64` builds into its own folder, cpu-<CPU> in cargo's target folder, leaving release/ alone. The
# int8 bits are the same in every build (tests/run-all.sh checks the committed hashes in a
# `native` one).
#
# It makes the reference's virtual environment as regen.sh does, builds the bench before any
# timing, and reports how busy the whole machine was during each part (/proc/stat): one thread
# alone on an otherwise idle machine keeps 100 / CPUs % of it busy; more means other load
# shared the machine and the figures are not comparable. On a virtual machine the time the
# hypervisor gave to other guests (steal) is reported too; load on the host that shows as
# neither still slows every part. Not part of CI (tests/run-all.sh).
set -euo pipefail
here=$(cd "$(dirname "$0")" && pwd)
top=$(cd "$here/../.." && pwd)
runs=11 warmup=2 target_cpu=native
while [ $# -gt 0 ]; do
  case "$1" in
    --runs) runs=$2; shift 2 ;;
    --warmup) warmup=$2; shift 2 ;;
    --target-cpu) target_cpu=$2; shift 2 ;;
    *) echo "usage: $0 [--runs N] [--warmup N] [--target-cpu CPU]" >&2; exit 2 ;;
  esac
done

venv="$here/.venv"
if [ ! -x "$venv/bin/python" ]; then
  python3 -m venv "$venv"
fi
"$venv/bin/python" -m pip install --quiet --disable-pip-version-check -r "$here/requirements.txt"
export OMP_NUM_THREADS=1 MKL_NUM_THREADS=1 PYTHONHASHSEED=0

cd "$top"
if [ "$target_cpu" != x86-64 ]; then
  # Inside the workspace's target folder, as tests/run-all.sh's native step puts it.
  export RUSTFLAGS="-C target-cpu=$target_cpu" \
    CARGO_TARGET_DIR="${CARGO_TARGET_DIR:-$top/target}/cpu-$target_cpu"
fi
cargo bench --locked -q -p o3n-tests --bench passes --no-run 2>/dev/null

# Busy, stolen and total jiffies of all CPUs (user nice system idle iowait irq softirq steal).
jiffies() { awk '/^cpu /{print $2 + $3 + $4 + $7 + $8, $9, $2 + $3 + $4 + $5 + $6 + $7 + $8 + $9}' /proc/stat; }
load_since() { # the jiffies at the start: "busy % stolen %" since
  local b0 s0 t0 b1 s1 t1
  read -r b0 s0 t0 <<<"$1"
  read -r b1 s1 t1 <<<"$(jiffies)"
  awk -v b="$((b1 - b0))" -v s="$((s1 - s0))" -v t="$((t1 - t0))" \
    'BEGIN { if (t < 1) t = 1; printf "%.0f %.0f", 100 * b / t, 100 * s / t }'
}
# The median and minimum of a "| name | median | min | ..." row of a bench's table.
row() { awk -F'|' -v name="$2" '$2 ~ "^ *" name " *$" { gsub(/ /, "", $3); gsub(/ /, "", $4); print $3, $4 }' <<<"$1"; }

start=$(jiffies)
torch_out=$("$venv/bin/python" "$here/bench_torch.py" --runs "$runs" --warmup "$warmup")
read -r torch_busy torch_steal <<<"$(load_since "$start")"
echo "$torch_out"
echo

start=$(jiffies)
rust_out=$(cargo bench --locked -q -p o3n-tests --bench passes -- --runs "$runs" --warmup "$warmup" 2>/dev/null)
read -r rust_busy rust_steal <<<"$(load_since "$start")"
echo "$rust_out"
echo

read -r t_med t_min <<<"$(row "$torch_out" "whole pass")"
read -r f_med f_min <<<"$(row "$rust_out" "f32 pass")"
read -r q_med q_min <<<"$(row "$rust_out" "int8 pass")"
cpus=$(getconf _NPROCESSORS_ONLN)
commit=$(git -C "$top" describe --always --dirty 2>/dev/null || echo unknown)
cpu=$(awk -F': ' '/^model name/ { m = $2 } /^cpu family/ { f = $2 } /^model\t/ { n = $2 } END { printf "%s (family %s, model %s)", m, f, n }' /proc/cpuinfo)
echo "Host passes, case a-default, one thread each: $cpu, $cpus CPUs; commit $commit;"
echo "$(rustc --version), \`-C target-cpu=$target_cpu\`; $runs timed runs after $warmup warm-up each."
echo
echo "| pass | median ms | min ms | median / PyTorch f32 | PyTorch f32 / median |"
echo "|---|---:|---:|---:|---:|"
for r in "PyTorch f32 (reference)|$t_med|$t_min" "Rust f32|$f_med|$f_min" "Rust int8|$q_med|$q_min"; do
  IFS='|' read -r name med min <<<"$r"
  awk -v n="$name" -v m="$med" -v lo="$min" -v t="$t_med" \
    'BEGIN { printf "| %s | %.2f | %.2f | %.2f | %.2f |\n", n, m, lo, m / t, t / m }'
done
echo
echo "Machine busy (all $cpus CPUs, /proc/stat): $torch_busy % during the PyTorch part, $rust_busy % during"
echo "the Rust part (one thread alone on an idle machine: $((100 / cpus)) %); stolen by the hypervisor:"
echo "$torch_steal % and $rust_steal %."
awk -v t="$t_med" -v f="$f_med" -v q="$q_med" 'BEGIN {
  printf "Acceptance (issue 16, item 5): int8 %.2fx faster than PyTorch f32 (at least 2x: %s),", t / q, (t / q >= 2) ? "met" : "NOT met"
  printf " f32 %.2fx (at least 1x: %s).\n", t / f, (t / f >= 1) ? "met" : "NOT met"
}'
