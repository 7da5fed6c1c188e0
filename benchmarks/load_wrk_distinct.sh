#!/usr/bin/env bash
# Issue 12, item 3: closed-loop clients sending *distinct* weighted solves of paper-4x4 (T=4), so no request is
# answered from the result cache.  wrk (C, little CPU) on loopback only; the run stops by itself.
#   benchmarks/load_wrk_distinct.sh [DURATION_S] [CONNECTIONS]      (defaults: 60 s, 20 connections)
# Prints wrk's latency distribution; refused (429) and failed requests show as non-2xx responses.  Then where the
# time went: CPU seconds of the server process and of its solver processes during the run, per request (less
# sensitive to other work on the machine than the latencies), the CPU everything else on the machine used meanwhile
# (other people's work: runs are comparable only when it is small), the batch sizes of coalesced solves and how many
# were solved as one block (/metrics), and the mean time a request spent in its solver task.  ATTNPLAN_* variables
# reach the server (e.g. ATTNPLAN_SOLVE_BATCH_MAX=1 turns coalescing off for a comparison).
set -euo pipefail
cd "$(dirname "$0")/.."
DURATION=${1:-60}
CONNS=${2:-20}
command -v wrk >/dev/null || { apt-get update -qq && apt-get install -y -qq wrk >/dev/null; }
PORT=$(.venv/bin/python -c 'import socket; s = socket.socket(); s.bind(("127.0.0.1", 0)); print(s.getsockname()[1])')
DATA=$(mktemp -d)
LUA=$(mktemp --suffix .lua)
cat >"$LUA" <<'LUA'
-- every request a new w_G in (0, 1): a counter walked with an irrational step, never repeating in a run
local n = 0
wrk.method = "POST"
wrk.headers["Content-Type"] = "application/json"
request = function()
  n = n + 1
  local w = (0.5 + n * 0.6180339887498949) % 1.0
  w = 0.001 + 0.998 * w
  return wrk.format(nil, "/v1/solve", nil,
    string.format('{"preset": "paper-4x4", "T": 4, "weights": [%.12f, %.12f]}', w, 1.0 - w))
end
done = function(summary, latency, requests)
  io.write(string.format("p50 %.1f ms, p90 %.1f ms, p99 %.1f ms, max %.1f ms\n", latency:percentile(50) / 1000,
    latency:percentile(90) / 1000, latency:percentile(99) / 1000, latency.max / 1000))
end
LUA
# refused (429) or failed requests appear in wrk's summary as "Non-2xx or 3xx responses" / "Socket errors"
ATTNPLAN_DATA_DIR=$DATA .venv/bin/attnplan serve --port "$PORT" >"$DATA/server.log" 2>&1 &
SERVER=$!
trap 'kill $SERVER 2>/dev/null || true; wait $SERVER 2>/dev/null || true; cp "$DATA/server.log" /tmp/service_load_server.log 2>/dev/null; rm -rf "$DATA" "$LUA"' EXIT
for _ in $(seq 1 180); do curl -sf "http://127.0.0.1:$PORT/readyz" >/dev/null && break; sleep 1; done
# one request first so the option model is built (the clients then measure uncached solves on a warm server)
curl -sf -X POST -H 'Content-Type: application/json' -d '{"preset": "paper-4x4", "T": 4, "weights": [0.7, 0.3]}' \
  "http://127.0.0.1:$PORT/v1/solve" >/dev/null
cpu() { local t=0; for p in "$@"; do t=$((t + $(awk '{print $14 + $15}' /proc/$p/stat))); done; echo $t; }
SOLVERS=$(pgrep -P $SERVER -f multiprocessing.spawn | tr '\n' ' ')
busy() { awk '/^cpu / {print $2 + $3 + $4 + $7 + $8 + $9}' /proc/stat; }  # every core, in ticks
s0=$(cpu $SERVER); w0=$(cpu $SOLVERS); m0=$(busy)
uptime
wrk -t1 -c"$CONNS" -d"${DURATION}s" --timeout 30s --latency -s "$LUA" "http://127.0.0.1:$PORT" | tee "$DATA/wrk.txt"
uptime
s1=$(cpu $SERVER); w1=$(cpu $SOLVERS); m1=$(busy)
N=$(awk '/requests in/ {print $1}' "$DATA/wrk.txt")
TICK=$(getconf CLK_TCK)
curl -s "http://127.0.0.1:$PORT/metrics" >"$DATA/metrics.txt"
.venv/bin/python - "$N" "$TICK" "$s0" "$s1" "$w0" "$w1" "$DATA/metrics.txt" "$m0" "$m1" "$DURATION" <<'PY'
import re, sys
n, tick, s0, s1, w0, w1 = (float(x) for x in sys.argv[1:7])
text = open(sys.argv[7]).read()
m0, m1, duration = (float(x) for x in sys.argv[8:11])
others = ((m1 - m0) - (s1 - s0) - (w1 - w0)) / tick
print(f"CPU of everything else on the machine during the run (wrk included): {others:.1f} s of "
      f"{duration:.0f} s, {others / duration:.2f} cores on average")
def m(name):
    x = re.search(rf"^{re.escape(name)} (\S+)$", text, re.M)
    return float(x.group(1)) if x else 0.0
print(f"CPU per request: server {1000 * (s1 - s0) / tick / max(n, 1):.1f} ms, solver processes "
      f"{1000 * (w1 - w0) / tick / max(n, 1):.1f} ms ({n:.0f} requests)")
tasks, items = m("attnplan_solver_batch_size_count"), m("attnplan_solver_batch_size_sum")
print(f"solver tasks {tasks:.0f} for {items:.0f} work items (mean batch {items / max(tasks, 1):.2f}), "
      f"{m('attnplan_solver_batched_items_total'):.0f} items in batches of 2 or more, "
      f"{m('attnplan_solver_block_solved_items_total'):.0f} solved as columns of a block")
buckets = [(b, m(f'attnplan_solver_batch_size_bucket{{le="{b}"}}')) for b in ("1.0", "2.0", "4.0", "8.0", "16.0", "32.0")]
print("solver tasks by batch size: " + ", ".join(f"<= {float(b):g}: {c - prev:.0f}" for (b, c), prev in
                                              zip(buckets, [0.0] + [c for _, c in buckets[:-1]])))
solves, solve_s = m('attnplan_solve_duration_seconds_count{kind="solve"}'), m('attnplan_solve_duration_seconds_sum{kind="solve"}')
print(f"mean time of a solve request in its solver task {1000 * solve_s / max(solves, 1):.1f} ms ({solves:.0f})")
PY
