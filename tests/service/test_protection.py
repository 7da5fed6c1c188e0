"""Auth configuration that cannot be wrong silently: empty, blank or short tokens stop the server at start with a
message naming the variable; protected mode is decided per connection from the address the server reports for
its socket (ASGI ``scope["server"]``), under uvicorn's API, gunicorn with uvicorn workers and hypercorn alike.
Only loopback is used: TCP on 127.0.0.1 and unix sockets (a socket without an IP address, refused without a
token); a non-loopback address is given to the decision function as a server would report it, never bound."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import httpx
import pytest
from pydantic import ValidationError

from service.app import anonymous_refusal, check_protected
from service.settings import Settings

from .support import ROOT, assert_problem, free_port

TOKEN = "protect-token-0123456789"
BIN = Path(sys.executable).parent


def test_the_decision_on_reported_addresses() -> None:
    anonymous = Settings(warm_presets=[])
    for server in (("203.0.113.5", 8000), ("0.0.0.0", 8000), ("::", 8000), ("192.168.1.7", 80),
                   ("2001:db8::1", 443), ("/run/attnplan.sock", None), None, ["/tmp/x.sock", None]):
        reason = anonymous_refusal(anonymous, server)
        assert reason is not None and "ATTNPLAN_API_TOKEN" in reason, server
    for server in (("127.0.0.1", 8000), ("127.0.0.2", 1), ("::1", 8000), ("::ffff:127.0.0.1", 8000),
                   ["127.0.0.1", 8000], ("testserver", 80)):  # the last: an in-process client, no socket
        assert anonymous_refusal(anonymous, server) is None, server
    assert anonymous_refusal(Settings(warm_presets=[], allow_anonymous=True), ("203.0.113.5", 1)) is None
    assert anonymous_refusal(Settings(warm_presets=[], api_token=TOKEN), ("203.0.113.5", 1)) is None
    assert anonymous_refusal(Settings(warm_presets=[], api_token=TOKEN), None) is None


def test_serve_checks_the_address_it_will_bind() -> None:
    anonymous = Settings(warm_presets=[])
    for host in ("0.0.0.0", "::", "192.168.1.7", "example.org"):
        with pytest.raises(RuntimeError, match=f"refusing to serve anonymously on {host}"):
            check_protected(anonymous, host)
    for host in ("127.0.0.1", "::1", "localhost"):
        check_protected(anonymous, host)


@pytest.mark.parametrize("settings,needle", [
    ({"api_token": ""}, "ATTNPLAN_API_TOKEN is empty"),
    ({"api_token": "   "}, "ATTNPLAN_API_TOKEN is empty"),
    ({"api_token": "short"}, "ATTNPLAN_API_TOKEN has 5 characters; at least 16"),
    ({"api_token": f" {TOKEN}"}, "white space"),
    ({"api_tokens": {"alice": ""}}, "ATTNPLAN_API_TOKENS['alice'] is empty"),
    ({"api_tokens": {"alice": TOKEN, "bob": TOKEN}}, "the same token"),
    ({"api_tokens": {"": TOKEN}}, "tenant name"),
    ({"api_tokens": {"a b": TOKEN}}, "tenant name"),
    ({"api_token": TOKEN, "api_tokens": {"default": TOKEN + "x"}}, "names too"),
    ({"api_token": TOKEN, "api_tokens": {"alice": TOKEN}}, "also the token"),
    ({"controller_token_key": "k" * 31}, "ATTNPLAN_CONTROLLER_TOKEN_KEY has 31 characters; at least 32"),
])
def test_weak_secrets_are_refused(settings, needle) -> None:
    with pytest.raises(ValidationError, match=needle.replace("[", r"\[").replace("]", r"\]")):
        Settings(warm_presets=[], **settings)


def test_an_empty_token_stops_the_server_at_start(tmp_path) -> None:
    env = {"PATH": "/usr/bin:/bin", "ATTNPLAN_DATA_DIR": str(tmp_path), "ATTNPLAN_WARM_PRESETS": "[]",
           "ATTNPLAN_API_TOKEN": ""}
    r = subprocess.run([sys.executable, "-m", "uvicorn", "service.main:app", "--host", "127.0.0.1", "--port", "0"],
                       cwd=ROOT, env=env, capture_output=True, text=True, timeout=120)
    assert r.returncode != 0
    assert "attnplan: invalid settings" in r.stderr and "ATTNPLAN_API_TOKEN is empty" in r.stderr, r.stderr
    assert "Traceback" not in r.stderr


def _uvicorn_api(bind: str) -> list[str]:
    where = f"uds={bind[5:]!r}" if bind.startswith("unix:") else f"host='127.0.0.1', port={bind.split(':')[1]}"
    return [sys.executable, "-c", f"import uvicorn; uvicorn.run('service.main:app', {where}, log_level='warning')"]


SERVERS = {
    "uvicorn-api": _uvicorn_api,
    "gunicorn-uvicorn-workers": lambda bind: [str(BIN / "gunicorn"), "-k", "uvicorn.workers.UvicornWorker", "-w",
                                              "1", "-b", bind, "--log-level", "warning", "service.main:app"],
    "hypercorn": lambda bind: [str(BIN / "hypercorn"), "-b", bind, "--log-level", "warning", "service.main:app"],
}


@contextmanager
def server(kind: str, bind: str, tmp: Path, **env: str) -> Iterator[httpx.Client]:
    """A real server of ``kind`` on ``bind`` (``127.0.0.1:<port>`` or ``unix:<path>``); a client of it."""
    if kind != "uvicorn-api" and not (BIN / kind.split("-")[0]).exists():
        pytest.skip(f"{kind.split('-')[0]} is not installed (pip install -e '.[dev]')")
    e = {**os.environ, "ATTNPLAN_DATA_DIR": str(tmp), "ATTNPLAN_SOLVER_WORKERS": "1",
         "ATTNPLAN_WARM_PRESETS": "[]", **env}
    proc = subprocess.Popen(SERVERS[kind](bind), cwd=ROOT, env=e, start_new_session=True,
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    if bind.startswith("unix:"):
        client = httpx.Client(transport=httpx.HTTPTransport(uds=bind[5:]), base_url="http://attnplan", timeout=30)
    else:
        client = httpx.Client(base_url=f"http://{bind}", timeout=30)
    try:
        deadline = time.monotonic() + 120
        while True:  # up once it answers anything (a refusing server answers too)
            try:
                client.get("/healthz")
                break
            except httpx.TransportError:
                assert proc.poll() is None, proc.stderr.read().decode() if proc.stderr else ""
                assert time.monotonic() < deadline, f"{kind} did not start"
                time.sleep(0.2)
        yield client
    finally:
        client.close()
        try:
            os.killpg(proc.pid, signal.SIGKILL)
        except ProcessLookupError:
            pass
        proc.wait(10)


@pytest.mark.parametrize("kind", list(SERVERS))
def test_protected_mode_under_each_server(kind, tmp_path) -> None:
    # ATTNPLAN_HOST says 0.0.0.0 (the old check believed it under every server but uvicorn's command line): the
    # socket is loopback, and the socket decides
    with server(kind, f"127.0.0.1:{free_port()}", tmp_path / "tcp", ATTNPLAN_HOST="0.0.0.0") as c:
        assert c.get("/healthz").status_code == 200
        assert c.get("/v1/presets").status_code == 200
    # a unix socket has no IP address: without a token every request is refused, nothing of the app runs
    sock = tmp_path / "s.sock"
    with server(kind, f"unix:{sock}", tmp_path / "uds") as c:
        for path in ("/healthz", "/v1/presets", "/openapi.json", "/metrics"):
            body = assert_problem(c.get(path), 503)
            assert body["type"].endswith("/protected-mode") and "refusing to serve anonymously" in body["detail"]
        assert_problem(c.post("/v1/solve", json={"preset": "paper-4x4"}), 503)


def test_a_token_serves_a_unix_socket(tmp_path) -> None:
    with server("uvicorn-api", f"unix:{tmp_path / 's.sock'}", tmp_path, ATTNPLAN_API_TOKEN=TOKEN) as c:
        assert c.get("/healthz").status_code == 200
        assert_problem(c.get("/v1/presets"), 401)
        assert c.get("/v1/presets", headers={"Authorization": f"Bearer {TOKEN}"}).status_code == 200
