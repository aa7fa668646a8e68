#!/usr/bin/env bash
# dexopt on a SLURM cluster: the coordinator on the first node of the allocation, one worker
# per allocated node (srun), the SQLite database on shared storage. Requeue-safe: a requeued
# (or resubmitted) job runs the same command, which resumes the run where the database says.
# Only the coordinator's node opens the database (SQLite's WAL does not work across hosts):
# inspect a live run from that node (`srun --overlap --jobid=...`), or use Postgres
# (DEXOPT_DB=postgres://...) to query it from elsewhere.
#
#   sbatch --nodes=8 deploy/slurm/dexopt.sbatch
#
#SBATCH --job-name=dexopt
#SBATCH --nodes=4
#SBATCH --ntasks-per-node=1
#SBATCH --exclusive
#SBATCH --time=100:00:00
#SBATCH --requeue
#SBATCH --open-mode=append
#SBATCH --output=dexopt-%j.log
set -euo pipefail

# Settings (override with sbatch --export=ALL,DEXOPT_RUN=...,DEXOPT_SHARED=...).
SHARED=${DEXOPT_SHARED:-$HOME/dexopt}            # shared file system: database, token, binary
BIN=${DEXOPT_BIN:-$SHARED/bin/dexopt}
PORT=${DEXOPT_PORT:-50051}
export DEXOPT_DB=${DEXOPT_DB:-sqlite://$SHARED/dexopt.db}
export DEXOPT_RUN=${DEXOPT_RUN:-study}
export DEXOPT_ITERATIONS=${DEXOPT_ITERATIONS:-4000}
export DEXOPT_INITIAL_BUDGET=${DEXOPT_INITIAL_BUDGET:-100000}
export DEXOPT_BUDGET_STEP=${DEXOPT_BUDGET_STEP:-1000}
export RUST_LOG=${RUST_LOG:-info}

mkdir -p "$SHARED"
TOKEN_FILE=$SHARED/token
if [ ! -s "$TOKEN_FILE" ]; then
  (umask 077 && head -c 32 /dev/urandom | od -An -tx1 | tr -d ' \n' >"$TOKEN_FILE")
fi
export DEXOPT_TOKEN_FILE=$TOKEN_FILE

NODES=($(scontrol show hostnames "$SLURM_JOB_NODELIST"))
HEAD=${NODES[0]}
CORES=${SLURM_CPUS_ON_NODE:-$(nproc)}
echo "dexopt: run $DEXOPT_RUN, coordinator on $HEAD:$PORT, ${#NODES[@]} worker nodes, $CORES cores each"

# The coordinator takes two cores of the head node; the head node's worker the rest.
srun --nodes=1 --ntasks=1 --nodelist="$HEAD" --cpus-per-task=2 --exclusive=user --overlap \
  "$BIN" coordinator --listen "0.0.0.0:$PORT" --metrics-listen 0.0.0.0:9090 &
COORD=$!

# One worker per node; each keeps retrying until the coordinator answers.
srun --nodes="${#NODES[@]}" --ntasks="${#NODES[@]}" --ntasks-per-node=1 --overlap \
  bash -c 'if [ "$(hostname -s)" = "'"${HEAD%%.*}"'" ]; then T=$(( '"$CORES"' - 2 )); else T='"$CORES"'; fi;
           exec "'"$BIN"'" worker --coordinator "http://'"$HEAD"':'"$PORT"'" --threads "$T" --jobs "$(( (T + 15) / 16 ))"' &
WORKERS=$!

# The coordinator exits 0 when the run is over; then the workers exit too.
wait $COORD
wait $WORKERS || true
echo "dexopt: run $DEXOPT_RUN finished; inspect with: DEXOPT_DB=... $BIN runs show $DEXOPT_RUN (the database URL is not printed: it may hold a password)"
