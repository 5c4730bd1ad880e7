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


def browser_or_skip():
    """(playwright context manager, launch kwargs) or pytest.skip with the reason."""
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
