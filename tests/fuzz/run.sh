#!/usr/bin/env bash
# Runs every fuzz target for SECONDS each (default 10), one after the other,
# from the seed corpus in tests/fuzz/corpus/<target>/ (left untouched: new
# inputs go to target/fuzz/corpus/<target>/), and prints a table of
# executions and time per target. A crash, timeout or out-of-memory stops
# with a non-zero status and leaves the input in
# target/fuzz/artifacts/<target>/; fix the library, then keep the input as
# a regression test: copy it to tests/fuzz/regressions/<target>/ (cargo
# test runs it through the same check, tests/tests/fuzz_regressions.rs).
#
#   tests/fuzz/run.sh            # 10 s per target (CI)
#   tests/fuzz/run.sh 600        # the longer runs the README reports
#   FUZZ_TARGETS="pcd mcap" tests/fuzz/run.sh 60
#   FUZZ_SANITIZER=address tests/fuzz/run.sh 600   # with AddressSanitizer
#
# cargo-fuzz needs nightly compiler flags; RUSTC_BOOTSTRAP=1 enables them on
# the stable toolchain. The default build has no sanitizer (--sanitizer
# none): every target is safe Rust over safe-Rust libraries, so ASan would
# find nothing that the debug assertions and overflow checks of the fuzz
# build (on in both) do not, while it slows the build past the CI budget on
# two cores. What ASan's -malloc_limit_mb would catch, the targets' own
# allocator (mobiscan_tests::fuzz::CappedAlloc: no single allocation above
# 128 MiB) catches without it. Limits per run: -rss_limit_mb (whole
# process), -timeout (one input, seconds), -max_len (input size, bytes).
set -euo pipefail
cd "$(dirname "$0")"
seconds="${1:-10}"
root="$(cd ../.. && pwd)"
target_dir="${FUZZ_TARGET_DIR:-$root/target/fuzz}"
sanitizer="${FUZZ_SANITIZER:-none}"
triple="$(rustc -vV | sed -n 's/^host: //p')"
export RUSTC_BOOTSTRAP=1
export CARGO_TERM_COLOR="${CARGO_TERM_COLOR:-never}"

if ! command -v cargo-fuzz >/dev/null 2>&1; then
  cargo install cargo-fuzz --locked --version 0.13.2
fi

# All targets in one build, into a target dir of their own (instrumented
# artefacts never mix with the workspace's).
cargo fuzz build --sanitizer "$sanitizer" --target-dir "$target_dir"
bin_dir="$target_dir/$triple/release"

targets="${FUZZ_TARGETS:-$(cargo fuzz list)}"
summary="$target_dir/summary.md"
mkdir -p "$target_dir"
{
  echo "| target | executions | seconds | exec/s | corpus | result |"
  echo "|---|---:|---:|---:|---:|---|"
} >"$summary"

failed=0
for t in $targets; do
  case "$t" in
    ply | pcd | xyz | stl | obj | mcap | robot_yaml | mission_yaml | plan_yaml) max_len=16384 ;;
    *) max_len=4096 ;;
  esac
  work="$target_dir/corpus/$t"
  artifacts="$target_dir/artifacts/$t"
  mkdir -p "$work" "$artifacts"
  log="$target_dir/$t.log"
  start=$(date +%s)
  status=0
  "$bin_dir/$t" "$work" "corpus/$t" \
    -max_total_time="$seconds" -rss_limit_mb=2048 \
    -timeout=10 -max_len="$max_len" -print_final_stats=1 \
    -artifact_prefix="$artifacts/" >"$log" 2>&1 || status=$?
  elapsed=$(($(date +%s) - start))
  execs=$(sed -n 's/^stat::number_of_executed_units: *//p' "$log" | tail -1)
  rate=$(sed -n 's/^stat::average_exec_per_sec: *//p' "$log" | tail -1)
  units=$(find "$work" -type f | wc -l)
  if [ "$status" -eq 0 ]; then
    result=ok
  else
    result="FAILED (status $status, see $log)"
    failed=1
  fi
  echo "| $t | ${execs:-?} | $elapsed | ${rate:-?} | $units | $result |" >>"$summary"
  printf '%-14s %10s execs %4ss  %s\n' "$t" "${execs:-?}" "$elapsed" "$result"
  if [ "$status" -ne 0 ]; then
    grep -E "panicked|ERROR|SUMMARY|Test unit written" "$log" | head -5 || true
  fi
done
echo
cat "$summary"
exit "$failed"
