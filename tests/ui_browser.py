"""Headless Chromium (Debian's `chromium`) driven by Playwright for the live-page tests.

Playwright's own browser download is never used: the tests point it at the system binary, and
skip with the reason when that binary or the `playwright` package is missing."""
from __future__ import annotations

import os
import shutil
from pathlib import Path

import pytest

CHROMIUM = os.environ.get("ROVER_CHROMIUM", "/usr/bin/chromium")
ARGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking",
        "--disable-component-update", "--disable-sync", "--no-first-run"]
ARTIFACTS = Path(__file__).resolve().parent.parent / "test-artifacts"


PENDING_WAIT_S = 900.0
"""How long a browser test waits for an installer still running (`ROVER_CHROMIUM_PENDING`)."""


def _wait_for_installer() -> None:
    """While `.ci/run` installs Chromium beside the first tests, wait until the installer has
    written its exit code to the file `ROVER_CHROMIUM_PENDING` names (a binary that is there
    before the package is configured is not yet usable)."""
    import time

    marker = os.environ.get("ROVER_CHROMIUM_PENDING")
    if not marker:
        return
    deadline = time.monotonic() + PENDING_WAIT_S
    while not Path(marker).exists():
        if time.monotonic() > deadline:
            pytest.fail(f"the Chromium install ({marker}) did not end within {PENDING_WAIT_S:g} s")
        time.sleep(0.5)


def browser_or_skip():
    """(playwright context manager, launch kwargs) or pytest.skip with the reason."""
    _wait_for_installer()
    if not Path(CHROMIUM).exists():
        pytest.skip(f"no Chromium at {CHROMIUM} (Debian package `chromium`; .ci/run installs it)")
    try:
        from playwright.sync_api import sync_playwright
    except ImportError:
        pytest.skip("the `playwright` Python package is not installed (test extra)")
    return sync_playwright, {"executable_path": CHROMIUM, "args": ARGS}


def keep_screenshot(page, tmp_path: Path, name: str) -> Path:
    """Screenshot into the test's tmp dir, copied to test-artifacts/ (git-ignored)."""
    p = tmp_path / name
    page.screenshot(path=str(p))
    ARTIFACTS.mkdir(exist_ok=True)
    shutil.copy2(p, ARTIFACTS / name)
    return p
