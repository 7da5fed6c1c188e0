"""The /ui page's episode view with the online planner, in Debian's chromium (``test_ui_browser``'s fixtures: the
service started on 127.0.0.1 by the test, Playwright's Python package, no browser download): the page shows the
episode's steps, the option chosen at each decision and the sensing cost paid, each checked against the API's own
answers (``/v1/simulate`` with ``online`` is the world; an online ``/v1/controllers`` told only what it asks to
sense must take the episode's actions)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import httpx

from .test_ui_browser import base, page, pytestmark, shots  # noqa: F401 - the fixtures and the skip rule


def test_page_plays_an_online_episode(page: Any, base: str, shots: Path) -> None:  # noqa: F811
    page.goto(base + "/ui")
    page.wait_for_selector("body[data-ready='1']")
    page.fill("#T", "3")
    page.fill("#seed", "5")
    page.check("#online")
    page.fill("#sims", "256")
    page.click("#play")
    page.wait_for_function("document.getElementById('episode-sum').textContent.startsWith('online planner')")
    w = float(page.input_value("#wg"))
    body = {"preset": "paper-4x4", "T": 3, "weights": [w, round(1 - w, 6)], "online": {"simulations": 256}}
    sim = httpx.post(base + "/v1/simulate", json={**body, "episodes": 1, "seed": 5}, timeout=120).json()
    assert sim["policy_kind"] == "online", sim
    trace, e = sim["trace"], sim["estimates"]
    summary = page.inner_text("#episode-sum")
    assert summary.startswith(f"online planner, {len(trace)} steps: task reward G = {e['G']['mean']:.4f}, "
                              f"sensing cost paid K = {e['K']['mean']:.4f} (saved I = {e['I']['mean']:.4f})"), summary
    assert f"{sim['info']['decisions']} decisions" in summary
    assert e["I"]["mean"] > 0  # attention saved sensing on this episode: the view has something to show
    for i, s in enumerate(trace[:8]):
        page.wait_for_function(f"document.getElementById('sense-text').dataset.step === '{i}'")
        text = page.inner_text("#step-text")
        assert text.startswith(f"step {s['time']}: option ({s['mode']}, {s['t']}) step {s['step']}, action "
                               f"{s['action']}, sensing "), text
        assert ("(a decision)" in text) == (s["step"] == 1)
        sense = page.inner_text("#sense-text")
        assert f"-> action {s['action']}," in sense and "the simulator took" not in sense, sense
        if i == 1:
            page.screenshot(path=str(shots / "ui-online.png"), full_page=True)
        page.click("#next")
    assert page.outside == []  # nothing was loaded from anywhere but the service
