#!/usr/bin/env bash
# The evaluator's many-core measurements, for a machine with more cores than the 2-core
# development VM (docs/DEPLOY.md, "Sizing"; issue 3's 128-thread question). Needs only a
# `dexopt` binary and coreutils: no Rust toolchain, no network, no python.
#
#   deploy/bench/many-core.sh DEXOPT OUT [--quick]
#
# DEXOPT: a release binary (`cargo build --release -p dexopt-coordinator --bin dexopt`; strip
# it, `objcopy --strip-debug target/release/dexopt target/dexopt-stripped`, where it has to
# travel: the debug info makes it ~77 MB). OUT: a directory for the results. --quick: budgets
# of 2e4 instead of 1e5 per arm (a check that the script runs, not a measurement).
#
# What it writes to OUT:
#   machine.txt        nproc and lscpu
#   bench.txt, bench/  `dexopt bench evaluate --throughput-only`: nodes/s/thread at 1, 2, 4, ...
#                      and all threads (section A), work and span on one thread (section A2)
#   bench-2e4.txt      the same at 2e4 per arm, the optimiser's initial budget (not --quick)
#   threads.txt        one design at every thread count: wall time, nodes/s, and the score's
#                      digits, which must be the same on every line (determinism)
#   jobs.txt           the same design evaluated by J processes of T threads side by side
#                      (J x T = all cores), as `dexopt worker --jobs J` runs them: aggregate
#                      nodes/s against one process on all threads
set -euo pipefail

bin=${1:?usage: many-core.sh DEXOPT OUT [--quick]}
out=${2:?usage: many-core.sh DEXOPT OUT [--quick]}
quick=${3:-}
budget=100000
bench_flags=(--throughput-only)
if [ "$quick" = "--quick" ]; then
  budget=20000
  bench_flags+=(--quick)
fi
mkdir -p "$out"
cores=$(nproc)
{ echo "nproc $cores"; lscpu || true; } > "$out/machine.txt"

field() { # field NAME FILE: the first value of a top-level JSON number field
  grep -o "\"$1\":[-0-9.e+]*" "$2" | head -1 | cut -d: -f2
}

echo "== section A and A2 ($cores cores)"
"$bin" bench evaluate "${bench_flags[@]}" --out "$out/bench" > "$out/bench.txt" 2>&1
tail -n 40 "$out/bench.txt"
if [ "$quick" != "--quick" ]; then
  echo "== section A at 2e4 per arm"
  "$bin" bench evaluate --throughput-only --throughput-budget 20000 --out "$out/bench-2e4" \
    > "$out/bench-2e4.txt" 2>&1
  grep -A 14 '^A\. ' "$out/bench-2e4.txt"
fi

echo "== one design, every thread count (budget $budget per arm, synthetic-2)"
{
  echo "threads elapsed_s nodes_per_s rvdsa_sr"
  t=1
  while :; do
    f="$out/eval-$t.json"
    "$bin" evaluate --design 20,20,30 --anatomy synthetic-2 --budget "$budget" \
      --threads "$t" --json > "$f"
    e=$(field elapsed_s "$f")
    echo "$t $e $(awk -v b="$budget" -v e="$e" 'BEGIN { printf "%.0f", 2 * b / e }') $(field rvdsa_sr "$f")"
    [ "$t" -ge "$cores" ] && break
    t=$((t * 2))
    [ "$t" -gt "$cores" ] && t=$cores
  done
} | tee "$out/threads.txt"
if [ "$(awk 'NR > 1 { print $4 }' "$out/threads.txt" | sort -u | wc -l)" -ne 1 ]; then
  echo "FAIL: the score differs between thread counts" >&2
  exit 1
fi

echo "== J processes of T threads side by side (J x T = $cores; budget $budget per arm)"
{
  echo "jobs threads_each wall_s aggregate_nodes_per_s"
  for per in $(printf '%s\n' "$cores" 32 16 8 4 2 1 | awk -v c="$cores" '$1 <= c' | sort -rnu); do
    jobs=$((cores / per))
    start=$(date +%s.%N)
    for j in $(seq 1 "$jobs"); do
      "$bin" evaluate --design 20,20,30 --anatomy synthetic-2 --budget "$budget" \
        --seed "$j" --threads "$per" --json > "$out/jobs-$per-$j.json" &
    done
    wait
    end=$(date +%s.%N)
    # Each process also prepares the anatomy (about a second): the aggregate is from the
    # evaluations' own wall times, the slowest of the processes.
    slowest=$(for j in $(seq 1 "$jobs"); do field elapsed_s "$out/jobs-$per-$j.json"; done |
      sort -g | tail -1)
    echo "$jobs $per $(awk -v a="$start" -v b="$end" 'BEGIN { printf "%.2f", b - a }') \
$(awk -v n="$jobs" -v b="$budget" -v e="$slowest" 'BEGIN { printf "%.0f", n * 2 * b / e }')"
  done
} | tee "$out/jobs.txt"
echo "== done: $out"
