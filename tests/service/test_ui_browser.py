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
    # the tolerance and the certified error in the same words: the error in reward units and relative
    text = page.inner_text("#vertex")
    js_exp = lambda x, d: f"{x:.{d}e}".replace("e-0", "e-").replace("e+0", "e+")  # noqa: E731 - toExponential
    assert f"certified error {js_exp(front['error'], 2)} in reward units = {js_exp(front['relative_error'], 1)} " \
           "relative" in text
    assert "relative tolerance asked: 0.001" in text
    circles.nth(1).hover()
    tip = page.inner_text("#tip")
    v1 = front["vertices"][1]
    assert f"G {_fmt(v1['objectives']['G'])}" in tip and f"K {_fmt(v1['objectives']['K'])}" in tip and "w_G in" in tip
    page.screenshot(path=str(shots / "ui-pareto-hover.png"), full_page=True)
    circles.nth(1).click()
    chosen = v1["policy"]["option_at_x0"]
    assert f"option at x0 ({chosen['mode']}, {chosen['t']})" in page.inner_text("#vertex")
    # the plot's axes: labelled, with round ticks and their numbers
    assert page.text_content("#plot .label-x") == "G (task reward)"
    assert page.text_content("#plot .label-y") == "I (sensor-deactivating reward)"
    for axis, key in (("x", "G"), ("y", "I")):
        labels = [float(t) for t in page.locator(f"#plot text.tick-{axis}").all_text_contents()]
        lo, hi = min(v["objectives"][key] for v in front["vertices"]), max(v["objectives"][key]
                                                                          for v in front["vertices"])
        assert len(labels) >= 3 and labels == sorted(labels) and labels[0] <= hi and labels[-1] >= lo, (axis, labels)
    # a budget query at T = 4 and its mixture (the default bound row: K <= 68)
    page.fill("#T", "4")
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
    # "Play" drives a real controller (/v1/controllers): the same policy, told only what it asks to sense
    ctl = httpx.post(base + "/v1/controllers", json={"preset": "paper-4x4", "T": 4, "weights": [0.1, 0.9]}).json()
    ask = ctl["sense_now"]
    for i, s in enumerate(trace[:6]):
        page.wait_for_function(f"document.getElementById('sense-text').dataset.step === '{i}'")
        assert page.inner_text("#step-text").startswith(f"step {s['time']}: option ({s['mode']}, {s['t']}) "
                                                       f"step {s['step']}, action {s['action']}")
        obs = {v: s["state"][v] for v in ask}
        answer = httpx.post(base + f"/v1/controllers/{ctl['id']}/step", json={"observation": obs}).json()
        seen = ", ".join(f"{k}={v}" for k, v in obs.items())
        assert page.inner_text("#sense-text").startswith(
            f"controller senses {'+'.join(ask)} ({seen}) -> action {answer['action']}, option "
            f"({answer['mode']}, {answer['t']}) step {answer['step']}"), page.inner_text("#sense-text")
        assert answer["action"] == s["action"] and "the simulator took" not in page.inner_text("#sense-text")
        ask = answer["sense_next"]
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


ROOT = Path(__file__).resolve().parents[2]


def _stored(page: Any) -> None:
    """Wait until the page says the model it was given is stored (or fail with what it says instead)."""
    page.wait_for_function("(t => t.startsWith('stored as') || t.includes('error') || "
                           "document.querySelector('#own-out .err'))(document.getElementById('own-out').textContent)")
    assert page.inner_text("#own-out").startswith("stored as"), page.inner_text("#own-out")


def _fresh(page: Any, base: str) -> None:
    page.goto(base + "/ui")
    page.wait_for_selector("body[data-ready='1']")


def test_own_models_pasted_uploaded_or_stored(page: Any, base: str, tmp_path: Path) -> None:
    """A JSON spec pasted, an RDDL domain and a PRISM program uploaded as files, a stored model by its id: each
    becomes the page's model, and a solve on it is the API's answer for it."""
    _fresh(page, base)
    page.click("#own summary")
    spec = (ROOT / "examples" / "light-door-explicit.json").read_text()
    page.fill("#own-text", spec)
    page.click("#own-use")
    _stored(page)
    model_id = page.inner_text("#own-out").split()[2].rstrip(":")
    assert page.input_value("#source") == f"id:{model_id}" and "4 states" in page.inner_text("#model-info")
    page.fill("#T", "2")
    page.click("#solve")
    page.wait_for_function("document.getElementById('solve-out').textContent.startsWith('G ')")
    api = httpx.post(base + "/v1/solve", json={"model_id": model_id, "T": 2, "weights": [0.7, 0.3]}).json()
    assert f"G {_fmt(api['objectives']['G'])}" in page.inner_text("#solve-out")
    # an RDDL domain (it holds its instance) and a PRISM program, chosen as files
    page.set_input_files("#own-file", str(ROOT / "examples" / "lamps.rddl"))
    page.wait_for_function("document.getElementById('own-kind').value === 'rddl'")
    page.click("#own-use")
    _stored(page)
    lamps = httpx.post(base + "/v1/models", json={"model": {"kind": "rddl", "domain": (
        ROOT / "examples" / "lamps.rddl").read_text(), "gamma": 0.9}}).json()
    assert f"{lamps['summary']['n_states']} states" in page.inner_text("#model-info")
    page.set_input_files("#own-file", str(ROOT / "examples" / "robot-door.prism"))
    page.wait_for_function("document.getElementById('own-kind').value === 'prism'")
    page.fill("#own-constants", '{"p": 0.8}')
    page.click("#own-use")
    _stored(page)
    assert "6 states" in page.inner_text("#model-info") and "robot=x" in page.inner_text("#model-info")
    # a mistake is one line naming the field
    page.fill("#own-constants", "")
    page.click("#own-use")
    page.wait_for_selector("#own-out .err")
    assert "/model/constants" in page.inner_text("#own-out") and "\n" not in page.inner_text("#own-out")
    page.select_option("#own-kind", "json")
    page.fill("#own-text", '{"kind": ')
    page.click("#own-use")
    page.wait_for_function("document.getElementById('own-out').textContent.startsWith('not JSON')")
    # a model stored earlier, by its id
    page.fill("#stored-id", model_id)
    page.click("#stored-use")
    page.wait_for_function(f"document.getElementById('own-out').textContent === 'using stored model {model_id}'")
    assert page.input_value("#source") == f"id:{model_id}"


def test_bounds_on_any_objective(page: Any, base: str) -> None:
    _fresh(page, base)
    page.fill("#T", "2")
    page.select_option("#max", "G")
    page.locator("#bounds .bound").nth(0).locator(".val").fill("76")
    page.click("#add-bound")
    row = page.locator("#bounds .bound").nth(1)
    row.locator(".obj").select_option("I")
    row.locator(".op").select_option(">=")
    row.locator(".val").fill("10")
    page.click("#constrained")
    page.wait_for_function("document.getElementById('budget-out').textContent.startsWith('optimal')")
    api = httpx.post(base + "/v1/constrained", json={"preset": "paper-4x4", "T": 2, "maximize": "G", "bounds": [
        {"objective": "K", "op": "<=", "value": 76}, {"objective": "I", "op": ">=", "value": 10}]}).json()
    assert f"G = {_fmt(api['value'])}" in page.inner_text("#budget-out")
    assert api["status"] == "optimal" and api["objectives"]["I"] >= 10 - 1e-6  # the I bound binds: K alone gives 9.5


@pytest.mark.parametrize("width, name", [(1400, "ui-1400.png"), (390, "ui-phone.png")])
def test_layout_holds_at_desktop_and_phone_width(page: Any, base: str, shots: Path, width: int, name: str) -> None:
    """Nothing wider than the window, no section over another, the episode's text above its grid (not around
    it); the favicon is served."""
    page.set_viewport_size({"width": width, "height": 900})
    failed: list[str] = []
    page.on("response", lambda r: failed.append(r.url) if r.status >= 400 else None)
    _fresh(page, base)
    page.click("#play")
    page.wait_for_selector("#grid circle.robot")
    page.wait_for_function("document.getElementById('sense-text').dataset.step === '0'")
    assert page.evaluate("document.documentElement.scrollWidth <= document.documentElement.clientWidth")
    boxes = [page.locator(f"#{s}").bounding_box() for s in ("query", "front", "budget", "episode")]
    for i, a in enumerate(boxes):
        assert a["x"] >= 0 and a["x"] + a["width"] <= width + 0.5
        for b in boxes[i + 1:]:
            apart = a["x"] + a["width"] <= b["x"] or b["x"] + b["width"] <= a["x"] or \
                a["y"] + a["height"] <= b["y"] or b["y"] + b["height"] <= a["y"]
            assert apart, (a, b)
    text, grid = page.locator("#sense-text").bounding_box(), page.locator("#grid").bounding_box()
    assert text["y"] + text["height"] <= grid["y"] + 0.5
    if width >= 1400:
        assert boxes[0]["y"] == boxes[1]["y"]  # two columns side by side
    page.screenshot(path=str(shots / name), full_page=True)
    icon = httpx.get(base + "/favicon.ico")
    assert icon.status_code == 200 and icon.headers["content-type"].startswith("image/svg+xml")
    assert failed == []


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


# A temporal task (SPEC §8): the 3x3 capture world, catch the agent before entering the corner (0,2).
TASK_MODEL = {"kind": "temporal", "formula": "!corner U caught", "monitor": "always", "monitor_cost": 0.5,
              "model": {"kind": "capture", "rows": 3, "cols": 3, "walls": [[1, 1]], "robot": [0, 0],
                        "agents": [[2, 2]], "modes": [[0], [0, 1]], "sensing_costs": [1, 2]},
              "props": {"caught": {"any_of": [{"agent1": "captured"}]}, "corner": {"any_of": [{"robot": "(0,2)"}]}}}


def test_task_queries_on_a_temporal_model(page: Any, base: str, shots: Path) -> None:
    """A temporal model shows the task panel (hidden for any other model): M_0's and M_T's P(satisfy) and K as
    the API answers them, the front and the budget, and a simulated episode's trace with its DFA state."""
    import json

    _fresh(page, base)
    assert page.locator("#task").is_hidden()  # paper-4x4 has no task
    page.click("#own summary")
    page.fill("#own-text", json.dumps(TASK_MODEL))
    page.click("#own-use")
    _stored(page)
    model_id = page.inner_text("#own-out").split()[2].rstrip(":")
    assert page.locator("#task").is_visible()
    assert "formula !corner U caught" in page.inner_text("#task-info")
    src = {"model_id": model_id}

    def run(query: str) -> str:
        page.select_option("#task-query", query)
        page.evaluate("document.getElementById('task-out').textContent = ''")
        page.click("#task-run")
        page.wait_for_function("(t => t && t !== 'solving...')(document.getElementById('task-out').textContent)")
        return page.inner_text("#task-out")

    m0 = httpx.post(base + "/v1/task-m0", json=src).json()
    text = run("m0")
    assert text.startswith("optimal: P(satisfy) = " + f"{m0['objectives']['P']:.6f}"), text
    page.fill("#T", "2")
    w = httpx.post(base + "/v1/task-weighted", json={**src, "T": 2, "weights": [0.9, 0.1]}).json()
    text = run("weighted")
    assert f"P(satisfy) = {w['objectives']['P']:.6f}" in text and f"K = {_fmt(w['objectives']['K'])}" in text
    front = httpx.post(base + "/v1/task-pareto", json={**src, "T": 2}).json()
    text = run("pareto")
    assert f"{front['n_vertices']} vertices" in text
    assert page.locator("#task-trace tr").count() == 1 + front["n_vertices"]
    cells = page.locator("#task-trace tr").nth(1).locator("td").all_text_contents()
    assert cells[1:3] == [f"{front['vertices'][0]['P']:.6f}", _fmt(front["vertices"][0]["K"])]
    ks = [v["K"] for v in front["vertices"]]
    page.fill("#task-budget", str(round(0.5 * (ks[0] + ks[1]), 4)))
    b = httpx.post(base + "/v1/task-budget", json={**src, "T": 2, "budget": round(0.5 * (ks[0] + ks[1]), 4)}).json()
    text = run("budget")
    assert f"P(satisfy) = {b['P']:.6f}" in text and page.locator("#task-trace tr").count() == 1 + len(b["mixture"])
    page.fill("#seed", "4")
    sim = httpx.post(base + "/v1/task-simulate", json={**src, "T": 2, "weights": [0.9, 0.1], "episodes": 1000,
                                                        "seed": 4}).json()
    text = run("simulate")
    est = sim["estimates"]
    assert f"P(satisfy) {_fmt(est['P']['mean'])}" in text and f"K {_fmt(est['K']['mean'])}" in text
    rows = page.locator("#task-trace tr")
    assert rows.count() == 1 + len(sim["trace"])
    for i, t in enumerate(sim["trace"]):  # the DFA state of every step, and how the task ended
        cells = rows.nth(i + 1).locator("td").all_text_contents()
        assert cells[0] == str(t["step"]) and cells[2].startswith(t["task"]) and cells[4] == (t["action"] or "")
    last = rows.nth(len(sim["trace"])).locator("td").all_text_contents()[2]
    assert last.endswith("(accepted)" if sim["trace"][-1]["accepted"] else "(failed)")
    page.screenshot(path=str(shots / "ui-task.png"), full_page=True)
    # back to a model without a task: the panel hides again
    page.select_option("#source", "preset:paper-4x4")
    page.wait_for_function("document.getElementById('task').hidden")
    assert page.outside == []
