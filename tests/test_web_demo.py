"""End to end: ``rowpilot demo --web`` (a real, short simulated mission: router,
simulator and every service as processes) watched and operated from chromium.

The page shows the plan and the moving vehicle, turns AUTO when the demo
engages; logged in, a nudge goes to the real supervisor (accepted, and the
navigator's shift shows), and DISENGAGE too, which it grants (the demo then
engages again and completes the mission). Complements
tests/test_web_browser.py, whose synthetic vehicle gives deterministic figures.
"""

from __future__ import annotations

import re
import selectors
import subprocess
import sys
import time

import pytest

from conftest import REPO, free_port
from support.browser import CHROMIUM, CHROMIUM_ARGS, TABLET, needs_chromium, shots_dir

pytestmark = [pytest.mark.integration, needs_chromium]


def _read_until(proc: subprocess.Popen, pattern: str, timeout_s: float) -> re.Match:
    sel = selectors.DefaultSelector()
    sel.register(proc.stdout, selectors.EVENT_READ)
    deadline = time.monotonic() + timeout_s
    seen = []
    while time.monotonic() < deadline:
        if not sel.select(timeout=max(0.0, deadline - time.monotonic())):
            break
        line = proc.stdout.readline()
        if not line:
            break
        seen.append(line)
        match = re.search(pattern, line)
        if match:
            return match
    raise AssertionError(f"{pattern!r} not printed within {timeout_s} s: {''.join(seen)[-2000:]}")


def test_demo_web_serves_the_mission_and_takes_a_logged_in_disengage(tmp_path, tmp_path_factory):
    from playwright.sync_api import sync_playwright

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    proc = subprocess.Popen(
        [sys.executable, "-m", "rowpilot", "demo", "--web", "127.0.0.1:0", "--plain", "--rows", "1",
         "--row-length-m", "8", "--listen", endpoint, "--out", str(tmp_path / "demo"), "--timeout-s", "150"],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=REPO, start_new_session=True)
    try:
        match = _read_until(proc, r"^web: (http://127\.0\.0\.1:\d+/)\s+\(log in with the token (\S+)\)", 90)
        url, token = match.group(1), match.group(2)
        with sync_playwright() as pw:
            browser = pw.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS)
            ctx = browser.new_context(viewport=TABLET, bypass_csp=True)
            page = ctx.new_page()
            errors: list[str] = []
            page.on("pageerror", lambda e: errors.append(str(e)))
            page.goto(url)
            page.wait_for_function("window.rowpilotView && window.rowpilotView.segmentsDrawn > 0 && "
                                   "window.rowpilotView.vehicleWorld !== null", timeout=60000)
            page.wait_for_function("document.getElementById('mode').textContent === 'AUTO'", timeout=60000)
            first = page.evaluate("window.rowpilotView.vehicleWorld")
            xtes = set()
            for _ in range(20):
                page.wait_for_timeout(150)
                xtes.add(page.evaluate("window.rowpilotView.xteText"))
            moved = page.evaluate("window.rowpilotView.vehicleWorld")
            assert abs(moved[1] - first[1]) > 0.5  # 2 km/h along the row
            assert len(xtes) >= 2, xtes
            assert page.locator("#steer-title").inner_text().lower().startswith("heading")
            services = page.locator("#services li").all_inner_texts()
            assert {"✔ supervisor", "✔ navigator", "✔ bridge-serial"} <= set(services), services
            page.screenshot(path=str(shots_dir(tmp_path_factory) / "web-demo.png"))
            # Log in with the demo's token and take the vehicle back.
            page.fill("#secret", token)
            page.click("#login")
            page.wait_for_function("!document.getElementById('disengage').disabled", timeout=10000)
            # A nudge in auto: the real supervisor checks it (5 cm is within its step in auto)
            # and the navigator shifts the line.
            page.click("#nudge-left")
            page.wait_for_function("document.getElementById('reply').textContent.startsWith('nudge 5 cm left accepted')",
                                   timeout=10000)
            page.wait_for_function("document.getElementById('where').textContent.includes('shift 5 cm')",
                                   timeout=10000)
            page.click("#disengage")
            page.wait_for_function("document.getElementById('reply').textContent.startsWith('disengage accepted')",
                                   timeout=10000)
            # The demo engages again (its operator loop), and the page follows.
            page.wait_for_function("document.getElementById('mode').textContent === 'AUTO'", timeout=30000)
            assert errors == []
            ctx.close()
            browser.close()
        out, err = proc.communicate(timeout=150)
        assert proc.returncode == 0, err[-3000:]
        assert "mission complete" in out
        log = (tmp_path / "demo" / "run" / "events.jsonl").read_text()
        assert re.search(r'"requester": ?"web:token@127\.0\.0\.1', log), log[-2000:]
    finally:
        if proc.poll() is None:
            proc.terminate()
            try:
                proc.wait(20)
            except subprocess.TimeoutExpired:
                proc.kill()
