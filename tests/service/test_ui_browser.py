"""The /ui page and the offline API docs in a real browser: Debian's chromium driven by Playwright's Python
package (no browser download).  The test starts the service on 127.0.0.1, clicks through the page, checks what it
shows against the API's own answers, and saves screenshots (``SCREENSHOTS_DIR`` directory, else tmp)."""

from __future__ import annotations

import os
import shutil
import signal
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import pytest

from .support import free_port, start_uvicorn

CHROMIUM = "/usr/bin/chromium"
ARGS = ["--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run", "--disable-background-networking",
        "--disable-component-update", "--disable-sync"]


def _skip_reason() -> str | None:
    try:
        import playwright.sync_api  # noqa: F401
    except ImportError:
        return "Playwright's Python package is not installed (pip install -e '.[dev]')"
    if not (os.path.exists(CHROMIUM) or shutil.which("chromium")):
        return "no chromium at /usr/bin/chromium (scripts/setup --dev installs it when run as root)"
    return None


REASON = _skip_reason()
if REASON:
    print(f"test_ui_browser skipped: {REASON}")
pytestmark = pytest.mark.skipif(REASON is not None, reason=REASON or "")


@pytest.fixture(scope="module")
def base(tmp_path_factory: pytest.TempPathFactory) -> Iterator[str]:
    port = free_port()
    proc = start_uvicorn(port, tmp_path_factory.mktemp("ui"), ATTNPLAN_SOLVER_WORKERS="2",
                         ATTNPLAN_WARM_PRESETS='["paper-4x4"]')
    url = f"http://127.0.0.1:{port}"
    try:
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline:
            try:
                if httpx.get(url + "/readyz").status_code == 200:
                    break
            except httpx.TransportError:
                pass
            time.sleep(0.2)
        else:
            raise AssertionError("the service did not become ready")
        yield url
    finally:
        os.killpg(proc.pid, signal.SIGTERM)
        proc.wait(30)


@pytest.fixture(scope="module")
def shots(tmp_path_factory: pytest.TempPathFactory) -> Path:
    d = Path(os.environ.get("SCREENSHOTS_DIR") or tmp_path_factory.mktemp("screenshots"))
    d.mkdir(parents=True, exist_ok=True)
    print(f"screenshots in {d}")
    return d


@pytest.fixture(scope="module")
def page(base: str, tmp_path_factory: pytest.TempPathFactory) -> Iterator[Any]:
    from playwright.sync_api import sync_playwright

    with sync_playwright() as pw:
        ctx = pw.chromium.launch_persistent_context(
            str(tmp_path_factory.mktemp("profile")), executable_path=CHROMIUM, headless=True, args=ARGS,
            viewport={"width": 1280, "height": 1000})
        pg = ctx.new_page()
        pg.set_default_timeout(60_000)
        outside: list[str] = []
        # what the pages actually loaded from elsewhere (ReDoc's bundle asks for its vendor's logo; the page's
        # Content-Security-Policy blocks that request, so it fails and is not counted)
        pg.on("requestfinished",
              lambda r: None if r.url.startswith((base, "data:", "blob:")) else outside.append(r.url))
        pg.outside = outside  # type: ignore[attr-defined]
        yield pg
        ctx.close()


def _fmt(x: float) -> str:
    return f"{x:.4f}"


def test_page_solve_front_budget_and_episode(page: Any, base: str, shots: Path) -> None:
    page.goto(base + "/ui")
    page.wait_for_selector("body[data-ready='1']")
    assert page.locator("#source option").first.inner_text() == "preset paper-4x4"
    # weighted solve at T = 2, w_G = 0.7 (the slider's default)
    page.fill("#T", "2")
    page.click("#solve")
    page.wait_for_function("document.getElementById('solve-out').textContent.startsWith('G ')")
    api = httpx.post(base + "/v1/solve", json={"preset": "paper-4x4", "T": 2, "weights": [0.7, 0.3]}).json()
    text = page.inner_text("#solve-out")
    assert f"G {_fmt(api['objectives']['G'])}" in text and f"K {_fmt(api['objectives']['K'])}" in text
    # the slider changes the weights of the next solve
    page.fill("#wg", "0.1")
    page.click("#solve")
    api01 = httpx.post(base + "/v1/solve", json={"preset": "paper-4x4", "T": 2, "weights": [0.1, 0.9]}).json()
    page.wait_for_function(f"document.getElementById('solve-out').textContent.includes('{_fmt(api01['objectives']['G'])}')")
    # the exact Pareto front (as a job, with its progress shown), one circle per vertex
    page.click("#pareto")
    page.wait_for_selector("#plot circle.vertex")
    front = httpx.post(base + "/v1/pareto", json={"preset": "paper-4x4", "T": 2, "objectives": ["G", "I"],
                                                  "tol": 1e-3}).json()
    circles = page.locator("#plot circle.vertex")
    assert circles.count() == len(front["vertices"]) > 2
    circles.nth(1).hover()
    tip = page.inner_text("#tip")
    v1 = front["vertices"][1]
    assert f"G {_fmt(v1['objectives']['G'])}" in tip and f"K {_fmt(v1['objectives']['K'])}" in tip and "w_G in" in tip
    page.screenshot(path=str(shots / "ui-pareto-hover.png"), full_page=True)
    circles.nth(1).click()
    chosen = v1["policy"]["option_at_x0"]
    assert f"option at x0 ({chosen['mode']}, {chosen['t']})" in page.inner_text("#vertex")
    # a budget query at T = 4 and its mixture
    page.fill("#T", "4")
    page.fill("#budget-K", "68")
    page.click("#constrained")
    page.wait_for_selector("#mixture tr >> nth=1")
    budget = httpx.post(base + "/v1/constrained", json={"preset": "paper-4x4", "T": 4, "maximize": "G", "bounds": [
        {"objective": "K", "op": "<=", "value": 68}]}).json()
    rows = page.locator("#mixture tr")
    assert rows.count() == 1 + len(budget["mixture"]) == 3
    assert f"G = {_fmt(budget['value'])}" in page.inner_text("#budget-out")
    # an episode on the grid: robot, agents, and which agents are sensed at each step
    page.fill("#seed", "3")
    page.click("#play")
    page.wait_for_selector("#grid circle.robot")
    sim = httpx.post(base + "/v1/simulate", json={"preset": "paper-4x4", "T": 4, "weights": [0.1, 0.9],
                                                  "episodes": 1, "seed": 3}).json()
    trace = sim["trace"]
    assert page.locator("#grid rect").count() == 16
    for i, s in enumerate(trace[:6]):
        assert page.inner_text("#step-text").startswith(f"step {s['time']}: option ({s['mode']}, {s['t']}) "
                                                       f"step {s['step']}, action {s['action']}")
        alive = [v for v in ("agent1", "agent2") if s["state"][v] != "captured"]
        sensed = page.locator("#grid circle.sensed")
        if s["full_sensing"]:
            assert sensed.count() == len(alive)
        else:
            assert sensed.count() <= 1
        if i == 1:
            page.screenshot(path=str(shots / "ui.png"), full_page=True)
        page.click("#next")
    assert page.outside == []  # nothing was loaded from anywhere but the service


def test_docs_render_offline(page: Any, base: str, shots: Path) -> None:
    doc = httpx.get(base + "/openapi.json").json()
    n_ops = sum(len(p) for p in doc["paths"].values())
    page.goto(base + "/docs")
    page.wait_for_selector(".opblock")
    assert page.locator(".opblock").count() == n_ops
    assert "attnplan planning service" in page.inner_text(".info")
    page.screenshot(path=str(shots / "docs.png"))
    page.goto(base + "/redoc")
    page.wait_for_selector("text=Weighted attention-shift solve")
    assert page.get_by_text("/v1/controllers/{controller_id}/step").count() >= 1
    page.screenshot(path=str(shots / "redoc.png"))
    assert page.outside == []
