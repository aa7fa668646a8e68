#!/usr/bin/env bash
# End-to-end test of deploy/compose.yaml: builds the image without pulling anything, brings
# up a coordinator and two workers, starts a short optimisation, kills one worker container
# mid-run, stops and restarts the coordinator container mid-run, lets the run finish, and
# checks through `dexopt runs export` that the trajectory equals the same run done in one
# process and that no evaluation was lost or duplicated. Exits 0 on success; cleans up.
# DEXOPT_BIN (default: a fresh release build) is the binary under test, image and reference alike.
set -euo pipefail
ROOT=$(cd "$(dirname "$0")/../.." && pwd)
cd "$ROOT"
PROJECT=dexoptci$$
IMAGE=dexopt:ci$$
WORK=$(mktemp -d /tmp/dexopt-compose.XXXXXX)
DC=(docker-compose -p "$PROJECT" -f deploy/compose.yaml)
log() { echo "[compose-test $(date +%T)] $*"; }
cleanup() {
  local rc=$?
  if [ $rc -ne 0 ]; then
    log "FAILED (exit $rc); coordinator log tail:"
    "${DC[@]}" logs --no-color --tail 40 coordinator 2>/dev/null || true
  fi
  "${DC[@]}" down -v --remove-orphans >/dev/null 2>&1 || true
  docker rmi "$IMAGE" >/dev/null 2>&1 || true
  rm -rf "$WORK"
  exit $rc
}
trap cleanup EXIT

log "building $IMAGE (no base image is pulled)"
deploy/docker/build-local.sh "$IMAGE" >/dev/null
head -c 32 /dev/urandom | od -An -tx1 | tr -d ' \n' >"$WORK/token"
chmod 644 "$WORK/token"

export DEXOPT_IMAGE=$IMAGE DEXOPT_TOKEN_FILE=$WORK/token DEXOPT_METRICS_PORT=0
export DEXOPT_RUN=ci DEXOPT_ANATOMIES=synthetic-3,synthetic-1 DEXOPT_ITERATIONS=30 DEXOPT_SEED=5
export DEXOPT_INITIAL_BUDGET=4000 DEXOPT_BUDGET_STEP=200 DEXOPT_BATCH_SIZE=32
export DEXOPT_ANNEAL_ITERATIONS=40 DEXOPT_STRATEGY=combined DEXOPT_OBJECTIVE=rvdsa
DB=sqlite:///data/dexopt.db

iterations() {
  "${DC[@]}" exec -T coordinator /usr/local/bin/dexopt runs export ci --db "$DB" --json 2>/dev/null |
    python3 -c 'import json,sys; print(len(json.load(sys.stdin)["iterations"]))' 2>/dev/null || echo 0
}
wait_for() {
  local want=$1 limit=$2 t=0
  while [ "$(iterations)" -lt "$want" ]; do
    sleep 1
    t=$((t + 1))
    if [ $t -ge "$limit" ]; then
      log "no progress to $want iterations in ${limit}s"
      return 1
    fi
  done
}

log "starting the stack"
"${DC[@]}" up -d
wait_for 3 300
log "$(iterations) iterations stored; killing worker-1 (SIGKILL)"
docker kill --signal KILL "$("${DC[@]}" ps -q worker-1)" >/dev/null
wait_for 12 300
log "$(iterations) iterations stored; stopping and restarting the coordinator"
"${DC[@]}" stop -t 1 coordinator >/dev/null
before=$(docker run --rm -v "${PROJECT}_dexopt-data:/data" "$IMAGE" runs export ci --db "$DB" --json)
"${DC[@]}" start coordinator >/dev/null
log "waiting for the run to finish"
code=$(timeout 600 docker wait "$("${DC[@]}" ps -q coordinator)")
[ "$code" = 0 ] || { log "coordinator exited with $code"; exit 1; }
docker run --rm -v "${PROJECT}_dexopt-data:/data" "$IMAGE" runs export ci --db "$DB" --json >"$WORK/compose.json"
echo "$before" >"$WORK/before.json"

log "the same run in one process, for reference"
BIN=${DEXOPT_BIN:-}
if [ -z "$BIN" ]; then
  cargo build --release --bin dexopt -q
  BIN=target/release/dexopt
fi
"$BIN" optimize --db "$WORK/ref.db" --local-workers 2 --quiet >/dev/null
"$BIN" runs export ci --db "$WORK/ref.db" --json >"$WORK/ref.json"

python3 - "$WORK/compose.json" "$WORK/ref.json" "$WORK/before.json" <<'PY'
import json, sys
got, ref, before = (json.load(open(p)) for p in sys.argv[1:4])
traj = lambda e: [(i["iteration"], i["design"], i["objective"], i["accepted"]) for i in e["iterations"]]
assert len(ref["iterations"]) == 31, len(ref["iterations"])
assert traj(got) == traj(ref), "trajectories differ"
evs = got["evaluations"]
keys = [(e["iteration"], tuple(e["design"]), e["anatomy"]) for e in evs]
assert len(keys) == len(set(keys)), "duplicated evaluations"
for it in got["iterations"]:
    mine = [e for e in evs if e["iteration"] == it["iteration"] and not e["speculative"]]
    assert len(mine) == 2, (it["iteration"], len(mine))
    assert all(e["design"] == it["design"] for e in mine)
for e in before["evaluations"]:
    assert (e["iteration"], tuple(e["design"]), e["anatomy"]) in set(keys), f"lost {e}"
print(f"trajectory of {len(got['iterations'])} iterations equals the one-process run; "
      f"{len(evs)} evaluations ({sum(e['speculative'] for e in evs)} speculative), none lost or duplicated")
PY
log "PASSED"
