#!/usr/bin/env bash
# Containerised deployment test: build the image, run it on 127.0.0.1:<port>, exercise the service over HTTP
# (solve, budget, Pareto, a job and its cancellation), check it runs as non-root, stop it.
#   CONTAINER_ENGINE  engine command (default: docker; here: the podman line of shared/container/setup-podman.sh)
#   BASE_IMAGE        base image (default: python:3.12-slim)
#   CONTAINER_BUILD_FLAGS  extra build flags (e.g. host network and CA bundle)
#   PORT              host port (default: a free one)
# The container listens on 0.0.0.0 inside, so it must have a token (protected by default): the test passes one and
# checks that a request without it is a 401.  Exits non-zero on any failure.
set -euo pipefail

ENGINE=${CONTAINER_ENGINE:-docker}
BASE=${BASE_IMAGE:-python:3.12-slim}
IMAGE=${IMAGE:-localhost/attnplan:container-test}
NAME=attnplan-ct-$$
ROOT=$(cd "$(dirname "$0")/.." && pwd)
PORT=${PORT:-$(python3 -c 'import socket; s = socket.socket(); s.bind(("127.0.0.1", 0)); print(s.getsockname()[1])')}
TOKEN=${CONTAINER_TEST_TOKEN:-$(python3 -c 'import secrets; print(secrets.token_urlsafe(24))')}
log() { echo "container_test: $*" >&2; }

# shellcheck disable=SC2206  # word splitting of the engine line and the flags is intended
engine=($ENGINE)
# shellcheck disable=SC2206
build_flags=(${CONTAINER_BUILD_FLAGS:-})
if "${engine[@]}" --version 2>/dev/null | grep -qi podman; then
  build_flags+=(--format docker)  # keep HEALTHCHECK (the OCI image format has none)
fi

log "building $IMAGE from $BASE with: ${engine[*]}"
"${engine[@]}" build "${build_flags[@]}" --build-arg "BASE_IMAGE=$BASE" -t "$IMAGE" "$ROOT"

cleanup() {
  "${engine[@]}" logs "$NAME" >"${TMPDIR:-/tmp}/$NAME.log" 2>&1 || true
  "${engine[@]}" rm -f "$NAME" >/dev/null 2>&1 || true
}
trap cleanup EXIT

log "running $NAME on 127.0.0.1:$PORT"
"${engine[@]}" run -d --name "$NAME" -p "127.0.0.1:$PORT:8000" \
  -e WEB_CONCURRENCY=2 -e ATTNPLAN_SOLVER_WORKERS=1 -e "ATTNPLAN_API_TOKEN=$TOKEN" "$IMAGE" >/dev/null

# The uid the service runs as: from inside (exec), or, where the engine cannot exec (this sandbox refuses the
# rlimits an exec asks for), from the host's view of the container's main process.
exec_works=1
if uid=$("${engine[@]}" exec "$NAME" id -u 2>/dev/null); then
  how="exec id -u"
else
  exec_works=0
  pid=$("${engine[@]}" inspect --format '{{.State.Pid}}' "$NAME")
  uid=$(awk '/^Uid:/ {print $2}' "/proc/$pid/status" 2>/dev/null || true)
  how="/proc/$pid/status (exec is not possible here)"
fi
if ! [[ "$uid" =~ ^[0-9]+$ ]]; then
  log "FAIL: could not find the container's uid"; exit 1
fi
if [ "$uid" = "0" ]; then
  log "FAIL: the container runs as root"; exit 1
fi
log "ok: runs as uid $uid ($how)"

python3 - "$PORT" "$TOKEN" <<'PY'
"""The HTTP half of the test (standard library only, so it runs with any python3)."""
import json
import sys
import time
import urllib.error
import urllib.request

BASE = f"http://127.0.0.1:{sys.argv[1]}"
AUTH = {"Authorization": f"Bearer {sys.argv[2]}"}
SLOW = {"kind": "capture", "rows": 7, "cols": 7, "agents": [[6, 6], [0, 6]]}


def call(method, path, body=None, timeout=120, auth=True):
    data = json.dumps(body).encode() if body is not None else None
    headers = {**(AUTH if auth else {}), **({"Content-Type": "application/json"} if data else {})}
    req = urllib.request.Request(BASE + path, data=data, method=method, headers=headers)
    try:
        with urllib.request.urlopen(req, timeout=timeout) as r:
            return r.status, {k.lower(): v for k, v in r.headers.items()}, json.loads(r.read() or b"null")
    except urllib.error.HTTPError as e:
        raw = e.read()
        return e.code, {k.lower(): v for k, v in e.headers.items()}, json.loads(raw) if raw else None


def check(cond, what):
    if not cond:
        print(f"container_test: FAIL: {what}", file=sys.stderr)
        sys.exit(1)
    print(f"container_test: ok: {what}", file=sys.stderr)


def wait_job(path, until=("succeeded", "failed", "cancelled", "timed_out", "rejected"), timeout=120):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        status, _, job = call("GET", path)
        if status == 200 and job["status"] in until:
            return job
        time.sleep(0.1)
    check(False, f"job {path} reached {until} within {timeout} s")


deadline = time.monotonic() + 300
while True:
    try:
        status, _, body = call("GET", "/readyz", timeout=5, auth=False)
        if status == 200:
            break
    except (urllib.error.URLError, ConnectionError, OSError):
        pass
    if time.monotonic() > deadline:
        check(False, "the service became ready within 300 s")
    time.sleep(1)
check(True, "the service is ready (/readyz)")
check(call("GET", "/healthz", auth=False)[0] == 200, "GET /healthz (no token needed)")
status, _, prob = call("POST", "/v1/solve", {"preset": "paper-4x4", "T": 1}, auth=False)
check(status == 401, "a planning request without the token is a 401")
check(call("GET", "/openapi.json", auth=False)[0] == 401, "the OpenAPI document follows the token")

status, _, solve = call("POST", "/v1/solve", {"preset": "paper-4x4", "T": 4, "weights": [0.7, 0.3]})
check(status == 200 and solve["status"] == "optimal" and "mode" in solve["policy"]["option_at_x0"],
      f"weighted solve of paper-4x4 (G={solve.get('objectives', {}).get('G')})")

status, _, res = call("POST", "/v1/constrained", {"preset": "paper-4x4", "T": 2, "maximize": "G",
                                                  "bounds": [{"objective": "K", "op": "<=", "value": 75}]})
check(status == 200 and res["status"] == "optimal" and res["mixture"], f"budget query: value {res.get('value')}")

status, _, res = call("POST", "/v1/pareto", {"preset": "paper-4x4", "T": 2, "objectives": ["G", "I"]})
check(status == 200 and res["n_vertices"] >= 1, f"Pareto query: {res.get('n_vertices')} vertices")

status, headers, job = call("POST", "/v1/solve?mode=async", {"preset": "paper-4x4", "T": 3})
check(status == 202 and headers.get("location", "").startswith("/v1/jobs/"), "async solve answers 202 + Location")
done = wait_job(headers["location"])
check(done["status"] == "succeeded" and done["result"]["T"] == 3, "the job succeeded with its result")

status, headers, job = call("POST", "/v1/solve?mode=async", {"model": SLOW, "T": 20})
check(status == 202, "slow job accepted")
wait_job(headers["location"], until=("running",))
status, _, _ = call("DELETE", headers["location"])
check(status == 202, "DELETE of a running job answers 202")
cancelled = wait_job(headers["location"], timeout=60)
check(cancelled["status"] == "cancelled", "the running job was cancelled")

status, _, after = call("POST", "/v1/solve", {"preset": "paper-4x4", "T": 2})
check(status == 200, "the service still solves after the cancellation")
status, _, prob = call("POST", "/v1/solve", {"preset": "paper-4x4", "T": 0})
check(status == 422 and prob["errors"][0]["pointer"] == "/T", "bad input is a 422 problem with a pointer")
PY

hc=$("${engine[@]}" inspect --format '{{json .Config.Healthcheck}}' "$NAME" 2>/dev/null || true)
if [[ "$hc" != *healthz* ]]; then
  log "FAIL: the image has no HEALTHCHECK on /healthz ($hc)"; exit 1
fi
if [ "$exec_works" = 1 ] && "${engine[@]}" --version 2>/dev/null | grep -qi podman; then
  if "${engine[@]}" healthcheck run "$NAME" >/dev/null 2>&1; then
    log "ok: HEALTHCHECK passes"
  else
    log "FAIL: HEALTHCHECK"; exit 1
  fi
else
  log "ok: HEALTHCHECK on /healthz is configured (not run: the engine cannot exec here)"
fi

log "stopping $NAME"
"${engine[@]}" stop -t 20 "$NAME" >/dev/null
log "PASS"
