#!/usr/bin/env bash
# Starts a throwaway PostgreSQL server from the distribution's packages on 127.0.0.1:$PORT
# and prints its URL. Used by .ci/run; developers can run it too:
#   export DEXOPT_TEST_POSTGRES=$(.ci/start-postgres.sh)
set -euo pipefail
PORT=${DEXOPT_PG_PORT:-54329}
PGBIN=$(ls -d /usr/lib/postgresql/*/bin 2>/dev/null | sort -V | tail -n 1)
if [ -z "$PGBIN" ]; then
  echo "no PostgreSQL installation under /usr/lib/postgresql" >&2
  exit 1
fi
URL="postgres://postgres@127.0.0.1:$PORT/postgres"
if "$PGBIN/pg_isready" -h 127.0.0.1 -p "$PORT" >/dev/null 2>&1; then
  echo "$URL"
  exit 0
fi
DATA=$(mktemp -d /tmp/dexopt-pg.XXXXXX)
RUN_AS=()
if [ "$(id -u)" = 0 ]; then
  chown postgres "$DATA"
  RUN_AS=(su postgres -s /bin/sh -c)
else
  RUN_AS=(sh -c)
fi
"${RUN_AS[@]}" "$PGBIN/initdb -D $DATA -A trust -U postgres >$DATA.initdb.log 2>&1"
"${RUN_AS[@]}" "$PGBIN/pg_ctl -D $DATA -l $DATA/server.log -w -o '-c listen_addresses=127.0.0.1 -p $PORT -k $DATA -c max_connections=300 -c fsync=off' start >/dev/null"
echo "$URL"
