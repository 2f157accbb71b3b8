#!/usr/bin/env bash
# make serve: Redis (started only if none answers), one worker with the periodic cleanup, and the API
# on ${OCM_HOST:-127.0.0.1}:${OCM_PORT:-8000}, in the foreground; Ctrl-C stops all three.
set -euo pipefail
cd "$(dirname "$0")/.."
PY="${PYTHON:-.venv/bin/python}"; [ -x "$PY" ] || PY=python3
export OCM_DATA_DIR="${OCM_DATA_DIR:-var/ocm}"
BROKER="${OCM_BROKER_URL:-redis://127.0.0.1:6379/0}"
pids=()
cleanup() { for p in "${pids[@]}"; do kill -TERM -- "-$p" 2>/dev/null || true; done; wait || true; }
trap cleanup EXIT INT TERM
if ! "$PY" -c "import redis,sys; redis.Redis.from_url('$BROKER', socket_connect_timeout=1).ping()" 2>/dev/null; then
  echo "serve: no Redis at $BROKER; starting redis-server on 6379" >&2
  mkdir -p "$OCM_DATA_DIR"
  setsid redis-server --port 6379 --bind 127.0.0.1 --appendonly yes --dir "$OCM_DATA_DIR" \
    --maxmemory-policy noeviction & pids+=($!)
  sleep 1
fi
"$PY" -m service.cli db upgrade
setsid "$PY" -m service.cli worker --concurrency "${OCM_CONCURRENCY:-1}" --beat & pids+=($!)
setsid "$PY" -m service.cli serve --host "${OCM_HOST:-127.0.0.1}" --port "${OCM_PORT:-8000}" & pids+=($!)
echo "serve: API on http://${OCM_HOST:-127.0.0.1}:${OCM_PORT:-8000} (auth ${OCM_AUTH:-on}; make a key: ocm keys create --tenant NAME)" >&2
wait -n
