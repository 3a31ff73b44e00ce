#!/bin/sh
# Runs the fuzz targets one after the other and prints a Markdown table of
# what each run did (the README's "Fuzzing" figures come from it).
#
#   fuzz/campaign.sh RUNS TARGET...     e.g. fuzz/campaign.sh 10000000 sonar imv
#
# Each target starts from its committed corpus (fuzz/corpus/TARGET, only
# read) and writes what it finds to target/fuzz-campaign/TARGET; crashes go
# to fuzz/artifacts/TARGET. Then the two are merged (libFuzzer -merge=1,
# counting edges only: -use_counters=0 keeps the corpus small) into a
# minimal corpus that covers every edge either covered; it replaces
# fuzz/corpus/TARGET: commit it.
# Environment: FUZZ_FLAGS (default "-s none": libFuzzer with overflow checks
# and debug assertions, no sanitizer: the code is safe Rust), FUZZ_NICE
# (default 19), FUZZ_MAX_TIME (seconds per target, default none).
set -eu

runs=$1
shift
flags=${FUZZ_FLAGS:--s none}
out=target/fuzz-campaign
mkdir -p "$out"
# shellcheck disable=SC2086
RUSTC_BOOTSTRAP=1 cargo fuzz build $flags
bin=fuzz/target/x86_64-unknown-linux-gnu/release

rows=""
for t in "$@"; do
    mkdir -p "$out/$t" "fuzz/artifacts/$t"
    log="$out/$t.log"
    limit=""
    [ -n "${FUZZ_MAX_TIME:-}" ] && limit="-max_total_time=$FUZZ_MAX_TIME"
    start=$(date +%s)
    status=0
    # shellcheck disable=SC2086
    nice -n "${FUZZ_NICE:-19}" "$bin/$t" -runs="$runs" $limit -print_final_stats=1 \
        -artifact_prefix="fuzz/artifacts/$t/" "$out/$t" "fuzz/corpus/$t" >"$log" 2>&1 || status=$?
    secs=$(( $(date +%s) - start ))
    execs=$(sed -n 's/^stat::number_of_executed_units: *//p' "$log")
    rate=$(sed -n 's/^stat::average_exec_per_sec: *//p' "$log")
    last=$(grep -E '^#[0-9]+' "$log" | tail -n 1)
    cov=$(echo "$last" | sed -n 's/.* cov: \([0-9]*\).*/\1/p')
    ft=$(echo "$last" | sed -n 's/.* ft: \([0-9]*\).*/\1/p')
    crashes=$(find "fuzz/artifacts/$t" -type f | wc -l)
    rows="$rows| \`$t\` | ${execs:-?} | ${rate:-?} | ${secs} | ${cov:-?} | ${ft:-?} | $crashes |
"
    if [ "$status" -ne 0 ]; then
        echo "$t: fuzzer exited $status (see $log, fuzz/artifacts/$t)" >&2
        continue
    fi
    merged="$out/$t.merged"
    rm -rf "$merged" && mkdir -p "$merged"
    "$bin/$t" -merge=1 -use_counters=0 "$merged" "fuzz/corpus/$t" "$out/$t" >"$out/$t.merge.log" 2>&1
    rm -rf "fuzz/corpus/$t" && mv "$merged" "fuzz/corpus/$t"
done
echo "| target | executions | exec/s | seconds | cov | ft | crashes |"
echo "|---|---:|---:|---:|---:|---:|---:|"
printf '%s' "$rows"
