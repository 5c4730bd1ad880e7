"""A page client for benchmarks: `python -m gcs.ui.probe URL --duration-s S [--browser]`.

Keeps the live page open as a person would, in a process of its own: headless Chromium through
Playwright with `--browser` (the system `chromium`), else a WebSocket client reading every
snapshot. Prints `probe: N messages` at the end (N > 0: the page was really being fed)."""
from __future__ import annotations

import argparse
import asyncio
import sys
import time

BROWSER_ARGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking",
                "--disable-component-update", "--disable-sync", "--no-first-run"]


async def _ws(url: str, duration_s: float) -> int:
    import aiohttp

    n = 0
    end = time.monotonic() + duration_s
    async with aiohttp.ClientSession() as s:
        async with s.ws_connect(url.rstrip("/") + "/ws") as ws:
            print("probe: connected", flush=True)
            while time.monotonic() < end:
                try:
                    msg = await ws.receive(timeout=max(0.05, end - time.monotonic()))
                except asyncio.TimeoutError:
                    continue
                if msg.type != aiohttp.WSMsgType.TEXT:
                    break
                n += 1
    return n


def _browser(url: str, duration_s: float, chromium: str) -> int:
    from playwright.sync_api import sync_playwright

    with sync_playwright() as p:
        b = p.chromium.launch(executable_path=chromium, args=BROWSER_ARGS)
        page = b.new_page()
        page.goto(url)
        page.wait_for_function("window.gcsView.state !== null", timeout=30000)
        print("probe: connected", flush=True)
        page.evaluate("window.__n = 0; const f = window.gcsView; setInterval(() => { window.__n += 1; }, 100)")
        n0 = page.evaluate("window.gcsView.state.t_wall")
        page.wait_for_timeout(duration_s * 1000)
        n = int(page.evaluate(f"window.gcsView.state.t_wall > {n0} ? 1 : 0"))
        b.close()
    return n


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m gcs.ui.probe")
    p.add_argument("url")
    p.add_argument("--duration-s", type=float, default=30.0)
    p.add_argument("--browser", action="store_true", help="headless Chromium instead of a WebSocket client")
    p.add_argument("--chromium", default="/usr/bin/chromium")
    a = p.parse_args(argv)
    deadline = time.monotonic() + 30
    while True:
        try:
            n = _browser(a.url, a.duration_s, a.chromium) if a.browser else asyncio.run(_ws(a.url, a.duration_s))
            break
        except Exception as e:   # the server may still be starting
            if time.monotonic() > deadline:
                print(f"probe: error: {e}", file=sys.stderr, flush=True)
                return 1
            time.sleep(0.3)
    print(f"probe: {n} messages" if not a.browser else f"probe: page updating={bool(n)}", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
