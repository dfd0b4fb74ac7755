"""A real headless browser for the tests of served and written pages: Debian's chromium, driven
by Playwright (its own browser download cannot work here). Skips outside CI when chromium is
missing; fails under CI, where .ci/run installs it."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

__all__ = ["browser", "CHROMIUM"]

CHROMIUM = "/usr/bin/chromium"
#: What a closed network needs: no background connections, no first-run work.
CHROMIUM_ARGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking",
                 "--disable-component-update", "--disable-sync", "--no-first-run"]


@pytest.fixture(scope="module")
def browser():
    if not Path(CHROMIUM).exists():
        if os.environ.get("CI") == "true":
            pytest.fail(f"{CHROMIUM} missing under CI (.ci/run installs chromium)")
        pytest.skip(f"{CHROMIUM} missing: apt-get install chromium")
    # deferred: playwright (a browser driver) only for the report's browser tests
    from playwright.sync_api import sync_playwright
    with sync_playwright() as p:
        b = p.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS)
        yield b
        b.close()
