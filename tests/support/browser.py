"""The browser tests' chromium: Debian's package, headless, driven by Playwright
for Python (Playwright's own browser download does not work here)."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

CHROMIUM = "/usr/bin/chromium"
CHROMIUM_ARGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking",
                 "--disable-component-update", "--disable-sync", "--no-first-run"]
TABLET = {"width": 1280, "height": 800}
LAPTOP = {"width": 1440, "height": 900}

# Skipped without the browser, except under CI (.ci/run installs it: missing is a failure there).
needs_chromium = pytest.mark.skipif(not Path(CHROMIUM).exists() and not os.environ.get("CI"),
                                    reason="no /usr/bin/chromium (apt-get install chromium); CI installs it")


def shots_dir(tmp_path_factory) -> Path:
    """Where screenshots go: $ROWPILOT_SCREENSHOTS (docs/img refreshes the docs), else a tmp dir."""
    out = os.environ.get("ROWPILOT_SCREENSHOTS")
    path = Path(out) if out else tmp_path_factory.mktemp("screenshots")
    path.mkdir(parents=True, exist_ok=True)
    return path
