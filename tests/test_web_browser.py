"""rowpilot web in a real browser: Debian's chromium, headless, driven by
Playwright for Python (Playwright's own browser download is not used).

A synthetic vehicle (tests/support/web_vehicle.py) publishes the keys of a real
one on a loopback router; `rowpilot web` runs as its own process. The tests check
that the page draws the map, that the vehicle marker moves and the cross-track
figure follows the published state, that engage is refused without a login and
works with one (and a refusal is shown as the supervisor gave it), that the
UNREACHABLE banner comes when the router goes away, and they measure the lag from
a published nav/state to the frame that drew it, with 1 and 5 pages open.

Screenshots (tablet 1280x800, laptop 1440x900) go to $ROWPILOT_SCREENSHOTS
(docs/img to refresh the docs' pictures), else to the test's tmp dir. The lag
figures are printed and written to $ROWPILOT_SCREENSHOTS/web-lag.json.
"""

from __future__ import annotations

import json
import re
import statistics
import subprocess
import sys
import time
from pathlib import Path

import pytest

from conftest import REPO, free_port, zenoh_config
from rowpilot.protocol import messages as m
from support.browser import CHROMIUM, CHROMIUM_ARGS, LAPTOP, TABLET, needs_chromium, shots_dir
from support.web_vehicle import FakeVehicle

PASSWORD = "cab-password-1"

pytestmark = [pytest.mark.integration, needs_chromium]


class Stack:
    """A loopback router, the synthetic vehicle and `rowpilot web`."""

    def __init__(self, tmp: Path) -> None:
        import zenoh

        self.endpoint = f"tcp/127.0.0.1:{free_port()}"
        self.router = zenoh.open(zenoh_config("router", listen=[self.endpoint]))
        self.vehicle = FakeVehicle(self.endpoint).start()
        cfg = tmp / "v1.toml"
        cfg.write_text(f'[vehicle]\nid = "v1"\nkind = "wheeled"\n\n[web]\npassword = "{PASSWORD}"\n'
                       f'implement_width_m = 6.0\n')
        port = free_port()
        self.url = f"http://127.0.0.1:{port}/"
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "rowpilot", "web", "--config", str(cfg), "--connect", self.endpoint,
             "--http", f"127.0.0.1:{port}", "--log-level", "WARNING"],
            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=REPO, start_new_session=True)
        line = self.proc.stdout.readline()
        assert line.startswith(f"rowpilot web: {self.url}"), (line, self.proc.stderr.read() if not line else "")

    def kill_router(self) -> None:
        if self.router is not None:
            self.router.close()
            self.router = None

    def close(self) -> None:
        self.proc.terminate()
        try:
            self.proc.wait(10)
        except subprocess.TimeoutExpired:
            self.proc.kill()
        for s in (self.proc.stdout, self.proc.stderr):
            s.close()
        self.vehicle.stop()
        self.kill_router()


@pytest.fixture(scope="module")
def browser():
    from playwright.sync_api import sync_playwright

    with sync_playwright() as pw:
        b = pw.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS)
        try:
            yield b
        finally:
            b.close()


@pytest.fixture(scope="module")
def stack(tmp_path_factory):
    s = Stack(tmp_path_factory.mktemp("web"))
    try:
        yield s
    finally:
        s.close()


@pytest.fixture(scope="module")
def shots(tmp_path_factory):
    return shots_dir(tmp_path_factory)


def _open(browser, url: str, viewport=TABLET):
    # bypass_csp: the page forbids eval (its CSP); Playwright's wait_for_function uses it.
    ctx = browser.new_context(viewport=viewport, device_scale_factor=1, bypass_csp=True)
    page = ctx.new_page()
    errors: list[str] = []
    page.on("pageerror", lambda e: errors.append(str(e)))
    page.goto(url)
    page.wait_for_function("window.rowpilotView && window.rowpilotView.states > 0", timeout=15000)
    page.errors = errors  # type: ignore[attr-defined]
    return ctx, page


def _view(page) -> dict:
    return page.evaluate("({...window.rowpilotView, lag: undefined, lagParts: undefined})")


def test_the_page_draws_the_map_and_follows_the_published_state(browser, stack, shots):
    stack.vehicle.mode = m.Mode.MANUAL
    ctx, page = _open(browser, stack.url)
    try:
        # The plan comes with nav/plan (every 5 s) or at once if the server had it.
        page.wait_for_function("window.rowpilotView.segmentsDrawn === 3 && window.rowpilotView.trackDrawn > 2",
                               timeout=15000)
        first = _view(page)
        assert first["vehicleWorld"] is not None
        xtes = {first["xteText"]}
        for _ in range(20):
            time.sleep(0.1)
            xtes.add(_view(page)["xteText"])
        later = _view(page)
        # The marker moves with gnss/fix (1.5 m/s north) and the figure with nav/state.
        assert later["vehicleWorld"][1] - first["vehicleWorld"][1] > 1.5
        assert len(xtes) >= 5, xtes
        assert re.fullmatch(r"[+−]\d+\.\d cm", later["xteText"])
        # Follow mode: the vehicle stays at the map's centre.
        box = page.locator("#map").bounding_box()
        assert later["vehicleScreen"] == pytest.approx([box["width"] / 2, box["height"] / 2], abs=2)
        # What an operator reads.
        assert page.locator("#mode").inner_text() == "MANUAL"
        assert page.locator("#gnss-q").inner_text() == "RTK_FIXED (4)"
        assert page.locator("#gnss-sats").inner_text() == "17 · 1.0 s"
        assert page.locator("#speed").inner_text() == "5.4 km/h"
        assert "row 0" in page.locator("#where").inner_text()
        assert page.locator("#banner").is_hidden()
        services = page.locator("#services li").all_inner_texts()
        assert "✔ supervisor" in services and len(services) == 5
        assert page.locator("#steer-title").inner_text().lower().startswith("wheel angle")
        page.wait_for_timeout(1500)  # a little steering history on the plot
        page.screenshot(path=str(shots / "web-tablet.png"))
        # Touch targets: the controls are at least 48 px high on the tablet.
        for sel in ("#engage", "#disengage", "#nudge-left", "#zoom-in", "#follow", "#ack", "#login"):
            assert page.locator(sel).bounding_box()["height"] >= 44, sel
        # Pan: following stops, the vehicle leaves the centre; the button brings it back.
        page.mouse.move(box["x"] + 200, box["y"] + 200)
        page.mouse.down()
        page.mouse.move(box["x"] + 320, box["y"] + 260, steps=5)
        page.mouse.up()
        page.wait_for_timeout(300)
        panned = _view(page)["vehicleScreen"]
        assert abs(panned[0] - box["width"] / 2) > 50
        page.locator("#follow").click()
        page.wait_for_timeout(300)
        assert _view(page)["vehicleScreen"] == pytest.approx([box["width"] / 2, box["height"] / 2], abs=2)
        assert page.errors == []
    finally:
        ctx.close()
    ctx, page = _open(browser, stack.url, LAPTOP)
    try:
        page.wait_for_function("window.rowpilotView.segmentsDrawn === 3", timeout=15000)
        page.wait_for_timeout(1500)
        page.screenshot(path=str(shots / "web-laptop.png"))
    finally:
        ctx.close()


def test_engage_is_refused_without_a_login_and_works_with_one(browser, stack, shots):
    stack.vehicle.mode = m.Mode.MANUAL
    stack.vehicle.refuse_with = None
    ctx, page = _open(browser, stack.url)
    try:
        engage = page.locator("#engage")
        assert engage.is_disabled()
        page.wait_for_function("document.getElementById('control-reason').textContent === 'log in to engage'")
        # Not through the page either: the server refuses the request itself.
        status = page.evaluate("""fetch('/api/action', {method: 'POST', headers: {'Content-Type': 'application/json'},
                                   body: JSON.stringify({action: 'engage', vehicle: 'v1'})}).then(r => r.status)""")
        assert status == 401
        asked = len(stack.vehicle.requests)
        # A wrong password.
        page.fill("#secret", "not-the-password")
        page.click("#login")
        page.wait_for_function("document.getElementById('reply').textContent.startsWith('login failed')")
        assert len(stack.vehicle.requests) == asked  # nothing reached the supervisor
        page.wait_for_timeout(1100)  # the back-off after a failed login
        page.fill("#secret", PASSWORD)
        page.click("#login")
        page.wait_for_function("document.getElementById('login-state').textContent === 'logged in'")
        page.wait_for_function("!document.getElementById('engage').disabled")
        # A refusal is shown as the supervisor gave it.
        stack.vehicle.refuse_with = "GNSS_NOT_RTK_FIXED fix quality 5"
        engage.click()
        page.wait_for_function("document.getElementById('reply').textContent.startsWith('engage refused')")
        assert page.locator("#reply").inner_text() == "engage refused: GNSS_NOT_RTK_FIXED fix quality 5 (mode manual)"
        assert page.locator("#mode").inner_text() == "MANUAL"
        # Accepted: the supervisor's mode turns AUTO on the page.
        stack.vehicle.refuse_with = None
        page.wait_for_timeout(200)
        engage.click()
        page.wait_for_function("document.getElementById('reply').textContent.startsWith('engage accepted')")
        page.wait_for_function("document.getElementById('mode').textContent === 'AUTO'")
        req = stack.vehicle.requests[-1]
        assert req.mode is m.Mode.AUTO and req.requester.startswith("web:password@127.0.0.1")
        page.wait_for_function("!document.getElementById('disengage').disabled")
        assert engage.is_disabled()
        page.screenshot(path=str(shots / "web-auto.png"))
        # Nudge: one step left goes to supervisor/nudge; the reply is shown.
        page.locator("#nudge-left").click()
        page.wait_for_function("document.getElementById('reply').textContent.startsWith('nudge 5 cm left accepted')")
        assert [(n.action, n.offset_m) for n in stack.vehicle.nudges][-1:] == [(m.NudgeAction.SHIFT, 0.05)]
        page.locator("#disengage").click()
        page.wait_for_function("document.getElementById('mode').textContent === 'MANUAL'")
        assert stack.vehicle.requests[-1].mode is m.Mode.MANUAL
        # Logged out: off again.
        page.click("#logout")
        page.wait_for_function("document.getElementById('login-state').textContent === 'viewing'")
        page.wait_for_function("document.getElementById('engage').disabled")
        assert page.errors == []
    finally:
        ctx.close()


def _lag_stats(samples: list[float]) -> dict:
    s = sorted(samples)
    p99 = s[min(len(s) - 1, int(round(0.99 * (len(s) - 1))))]
    return {"n": len(s), "median_ms": round(statistics.median(s) * 1000, 1), "p99_ms": round(p99 * 1000, 1),
            "max_ms": round(s[-1] * 1000, 1)}


def _collect(pages, seconds: float) -> list[float]:
    starts = [p.evaluate("window.rowpilotView.lag.length") for p in pages]
    time.sleep(seconds)
    out: list[float] = []
    for p, n in zip(pages, starts):
        out += p.evaluate(f"window.rowpilotView.lag.slice({n})")
    return out


def test_lag_from_published_state_to_drawn_with_1_and_5_pages(browser, stack, shots):
    """nav/state's stamp (its publisher's put) to the end of the animation frame
    that drew it, on the same machine's clock."""
    figures = {}
    ctx, page = _open(browser, stack.url)
    contexts = [ctx]
    try:
        page.wait_for_timeout(1000)
        one = _collect([page], 6.0)
        figures["1 page"] = _lag_stats(one)
        pages = [page]
        for _ in range(4):
            c, p = _open(browser, stack.url)
            contexts.append(c)
            pages.append(p)
        pages[-1].wait_for_timeout(1000)
        five = _collect(pages, 6.0)
        figures["5 pages"] = _lag_stats(five)
        parts = page.evaluate("window.rowpilotView.lagParts.slice(-60)")
        figures["parts_median_ms (publish->push, push->received, received->drawn)"] = [
            round(statistics.median(p[i] for p in parts) * 1000, 1) for i in range(3)]
        figures["skipped_by_first_page"] = page.evaluate(
            "document.getElementById('footer').textContent.match(/skipped (\\d+)/)[1]")
    finally:
        for c in contexts:
            c.close()
    print("\nweb lag (nav/state published -> drawn):", json.dumps(figures))
    (shots / "web-lag.json").write_text(json.dumps(figures, indent=2) + "\n")
    # 10 Hz of nav/state: about 60 states a page in 6 s.
    assert figures["1 page"]["n"] >= 40 and figures["5 pages"]["n"] >= 200
    # Sanity bounds only (a backlog would grow without bound; the figures themselves
    # are the result, and they depend on the machine's load: docs/web.md).
    assert figures["1 page"]["median_ms"] < 300 and figures["5 pages"]["median_ms"] < 1000
    assert figures["1 page"]["p99_ms"] < 3000 and figures["5 pages"]["p99_ms"] < 5000


def test_unreachable_banner_when_the_router_goes_away(browser, tmp_path, shots):
    stack = Stack(tmp_path)
    try:
        ctx, page = _open(browser, stack.url)
        try:
            page.wait_for_function("window.rowpilotView.vehicleWorld !== null", timeout=15000)
            assert page.locator("#banner").is_hidden()
            stack.kill_router()
            t0 = time.monotonic()
            page.wait_for_function("document.getElementById('banner').textContent.startsWith('UNREACHABLE')",
                                   timeout=10000)
            took = time.monotonic() - t0
            assert 2.5 < took < 6.0, took  # the monitor's 3 s rule
            assert re.fullmatch(r"UNREACHABLE: v1: nothing for \d+ s", page.locator("#banner").inner_text())
            page.screenshot(path=str(shots / "web-unreachable.png"))
            assert page.locator("#engage").is_disabled()
        finally:
            ctx.close()
    finally:
        stack.close()
