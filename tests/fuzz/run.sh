#!/usr/bin/env bash
# Run every fuzz target for a fixed number of executions, one after another (one job each),
# and print the executions, the time and the crashes of each (docs/ROBUSTNESS.md).
#
#   bash tests/fuzz/run.sh                      # every target, the acceptance counts
#   bash tests/fuzz/run.sh vocab calib          # some targets
#   RUNS_PARSER=10000 RUNS_INFER=20 bash tests/fuzz/run.sh   # a quick smoke run
#
# Needs the nightly toolchain and cargo-fuzz (`cargo install cargo-fuzz`). The first run builds
# work/ and corpus/ with seed.sh; a target without corpus/<target>/ gets its seeds from seed.py
# alone. The parser targets and the frame target (the firmware's camera driver on a fuzzed frame
# stream) are cargo-fuzz's default build: release with debug assertions and overflow checks (an
# integer overflow is a crash, as a bounds failure is), AddressSanitizer and sanitizer coverage
# everywhere. A pass of the network takes 0.7 s even uninstrumented and its control flow hardly
# depends on the pixels, so the inference targets get sanitizer coverage on the harness only, no
# AddressSanitizer (`cargo rustc`, target/harness-only*/), and by default the core as the
# firmware ships it (release: bounds checks, no overflow checks or debug assertions);
# INFER_CHECKS=1 turns both on (about twice as slow). docs/ROBUSTNESS.md has the figures. Exit
# status 1 if any target crashed, hung or ran out of memory; its input is kept in
# artifacts/<target>/.
set -uo pipefail
cd "$(dirname "$0")"

RUNS_PARSER=${RUNS_PARSER:-1000000}
RUNS_INFER=${RUNS_INFER:-10000}
RSS_MB=${RSS_MB:-2048}
INFER_CHECKS=${INFER_CHECKS:-0}

# target  runs  per-input timeout (s)  max input length (bytes)  build  extra libFuzzer flags
# (the inference targets keep whole images: with input reduction on, libFuzzer shrinks them to
# a few bytes, which the harness repeats into a periodic image, since their coverage is equal)
targets_table() {
    cat <<EOF
weights_f32   $RUNS_PARSER  10  65536   cargo-fuzz    -
weights_int8  $RUNS_PARSER  10  65536   cargo-fuzz    -
vocab         $RUNS_PARSER  10  65536   cargo-fuzz    -
calib         $RUNS_PARSER  10  262144  cargo-fuzz    -
infer_int8    $RUNS_INFER   60  110592  harness-only  -reduce_inputs=0 -len_control=0
infer_f32     $RUNS_INFER   60  110592  harness-only  -reduce_inputs=0 -len_control=0
frame         $RUNS_PARSER  10  131072  cargo-fuzz    -
EOF
}

if [ ! -d work ] || [ ! -d corpus ]; then
    bash seed.sh || exit 1
fi

want=("$@")
selected() {
    [ ${#want[@]} -eq 0 ] && return 0
    local t
    for t in "${want[@]}"; do [ "$t" = "$1" ] && return 0; done
    return 1
}

status=0
summary=()
triple=x86_64-unknown-linux-gnu
# Sanitizer coverage of the harness crate only (cargo rustc passes flags to the final crate).
if [ "$INFER_CHECKS" = 1 ]; then
    harness_dir=target/harness-only-checks checks=true
else
    harness_dir=target/harness-only checks=false
fi
build_harness_only() {
    CARGO_PROFILE_RELEASE_OVERFLOW_CHECKS=$checks CARGO_PROFILE_RELEASE_DEBUG_ASSERTIONS=$checks \
        cargo +nightly rustc --release --bin "$1" --target "$triple" --target-dir "$harness_dir" \
        -- -Cpasses=sancov-module -Cllvm-args=-sanitizer-coverage-level=4 \
        -Cllvm-args=-sanitizer-coverage-inline-8bit-counters \
        -Cllvm-args=-sanitizer-coverage-pc-table --cfg fuzzing
}

while read -r target runs timeout max_len build extra <&3; do
    selected "$target" || continue
    printf '\n==> %s: %s runs (%s build)\n' "$target" "$runs" "$build"
    if [ "$build" = cargo-fuzz ]; then
        cargo +nightly fuzz build --fuzz-dir . "$target" &&
            bin=(cargo +nightly fuzz run --fuzz-dir . "$target")
    else
        build_harness_only "$target" &&
            bin=("$harness_dir/$triple/release/$target" -artifact_prefix="artifacts/$target/")
    fi
    if [ $? -ne 0 ]; then
        summary+=("$(printf '%-13s build failed' "$target")")
        status=1
        continue
    fi
    # A target added since seed.sh last ran gets its seeds alone (the others' corpora stay).
    if [ ! -d "corpus/$target" ]; then
        python3 seed.py "$target" || exit 1
    fi
    mkdir -p "artifacts/$target"
    # libFuzzer's artifacts: crash-, timeout-, oom-, leak- (slow-unit- files are not failures).
    count_failures() { find "artifacts/$target" -type f ! -name 'slow-unit-*' | wc -l; }
    before=$(count_failures)
    log=$(mktemp)
    start=$(date +%s)
    if [ "$build" = cargo-fuzz ]; then sep=(--); else sep=(); fi
    flags=()
    [ "$extra" = - ] || read -r -a flags <<<"$extra"
    "${bin[@]}" "corpus/$target" "${sep[@]}" \
        -runs="$runs" -timeout="$timeout" -rss_limit_mb="$RSS_MB" -max_len="$max_len" \
        -print_final_stats=1 "${flags[@]}" 2>&1 | tee "$log" | grep -E '^#[0-9]+[[:space:]]+(INITED|DONE)|ERROR|SUMMARY|panicked' | tail -n 40
    rc=${PIPESTATUS[0]}
    secs=$(( $(date +%s) - start ))
    execs=$(sed -n 's/^stat::number_of_executed_units: *//p' "$log" | tail -n 1)
    rate=$(sed -n 's/^stat::average_exec_per_sec: *//p' "$log" | tail -n 1)
    after=$(count_failures)
    crashes=$(( after - before ))
    if [ "$rc" -ne 0 ] || [ "$crashes" -ne 0 ]; then
        status=1
        verdict="FAILED (exit $rc)"
    else
        verdict="ok"
    fi
    per=$(awk -v n="${execs:-0}" -v s="$secs" 'BEGIN { if (n > 0) printf "%.4f", s / n; else print "?" }')
    summary+=("$(printf '%-13s %10s executions %7s s  %6s exec/s  %8s s/exec  %s crashes  %s' \
        "$target" "${execs:-?}" "$secs" "${rate:-?}" "$per" "$crashes" "$verdict")")
    rm -f "$log"
done 3< <(targets_table)

printf '\n==> summary\n'
printf '%s\n' "${summary[@]}"
exit $status
