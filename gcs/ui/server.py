"""HTTP + WebSocket server of the live page (aiohttp) on its own thread and event loop.

It reads `UiHub.latest` (a dict the loop thread swaps in) at `push_hz` and sends it to every
WebSocket client as JSON; commands from the page go to `UiHub.submit`, a non-blocking put on a
bounded queue. Nothing here takes a lock the control loop waits on. Binds 127.0.0.1 only; the
page's assets are files of this package (no CDN).
"""
from __future__ import annotations

import asyncio
import json
import threading
from pathlib import Path

STATIC = Path(__file__).with_name("static")


class UiServer:
    def __init__(self, hub, port: int = 8765, host: str = "127.0.0.1", push_hz: float = 10.0):
        self.hub, self.host, self.port, self.push_hz = hub, host, int(port), float(push_hz)
        self._thread: threading.Thread | None = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self._runner = None
        self._ready = threading.Event()
        self._stopping: asyncio.Event | None = None
        self.error: BaseException | None = None
        self.n_clients = 0
        self.n_sent = 0

    @property
    def url(self) -> str:
        return f"http://{self.host}:{self.port}/"

    def start(self, timeout_s: float = 10.0) -> "UiServer":
        self._thread = threading.Thread(target=self._main, name="gcs-ui", daemon=True)
        self._thread.start()
        if not self._ready.wait(timeout_s):
            raise RuntimeError("live page server did not start")
        if self.error is not None:
            raise RuntimeError(f"live page: cannot serve on {self.host}:{self.port}: {self.error}")
        return self

    def stop(self, timeout_s: float = 5.0) -> None:
        if self._loop is not None and self._stopping is not None:
            self._loop.call_soon_threadsafe(self._stopping.set)
        if self._thread is not None:
            self._thread.join(timeout_s)

    # --- server thread -------------------------------------------------------------------
    def _main(self) -> None:
        self._loop = asyncio.new_event_loop()
        asyncio.set_event_loop(self._loop)
        try:
            self._loop.run_until_complete(self._serve())
        except BaseException as e:   # reported to start() (e.g. the port is in use)
            self.error = e
            self._ready.set()
        finally:
            self._loop.close()

    async def _serve(self) -> None:
        from aiohttp import web

        app = web.Application()
        app.router.add_get("/", self._index)
        app.router.add_get("/api/static", self._static)
        app.router.add_get("/api/state", self._state)
        app.router.add_post("/api/command", self._command)
        app.router.add_get("/ws", self._ws)
        app.router.add_static("/static/", STATIC, show_index=False)
        self._stopping = asyncio.Event()
        self._runner = web.AppRunner(app, access_log=None, handle_signals=False)
        await self._runner.setup()
        site = web.TCPSite(self._runner, self.host, self.port)
        await site.start()
        if self.port == 0:
            self.port = site._server.sockets[0].getsockname()[1]
        self._ready.set()
        await self._stopping.wait()
        await self._runner.cleanup()

    async def _index(self, request):
        from aiohttp import web

        return web.FileResponse(STATIC / "index.html")

    async def _static(self, request):
        from aiohttp import web

        return web.json_response(self.hub.static)

    async def _state(self, request):
        from aiohttp import web

        return web.json_response(self.hub.latest)

    async def _command(self, request):
        from aiohttp import web

        try:
            body = await request.json()
            res = self.hub.submit(str(body["rover"]), str(body["command"]))
        except (ValueError, KeyError, TypeError) as e:
            return web.json_response({"result": f"bad request: {e}"}, status=400)
        return web.json_response({"result": res}, status=200 if res == "queued" else 409)

    async def _ws(self, request):
        from aiohttp import WSMsgType, web

        ws = web.WebSocketResponse(heartbeat=10.0)
        await ws.prepare(request)
        self.n_clients += 1
        # the trail so far (list() copies a deque in one step, safe while the loop appends)
        trails = {n: list(d) for n, d in list(self.hub.trails.items())}
        await ws.send_str(json.dumps({"type": "static", **self.hub.static, "trails": trails}))

        async def pusher():
            last = None
            period = 1.0 / self.push_hz
            while not ws.closed:
                snap = self.hub.latest
                if snap is not last:
                    last = snap
                    await ws.send_str(json.dumps({"type": "state", **snap}))
                    self.n_sent += 1
                await asyncio.sleep(period)
        task = asyncio.ensure_future(pusher())
        try:
            async for msg in ws:
                if msg.type != WSMsgType.TEXT:
                    continue
                try:
                    body = json.loads(msg.data)
                    res = self.hub.submit(str(body["rover"]), str(body["command"]))
                except (ValueError, KeyError, TypeError) as e:
                    res = f"bad request: {e}"
                await ws.send_str(json.dumps({"type": "ack", "result": res, "request": msg.data[:200]}))
        finally:
            task.cancel()
            self.n_clients -= 1
        return ws


def start_ui(loops: list, port: int, echo=print):
    """Hub + server for these loops; prints the page's address. Returns (hub, server)."""
    from .hub import UiHub

    hub = UiHub()
    hub.attach(loops)
    srv = UiServer(hub, port).start()
    echo(f"live page: {srv.url}")
    return hub, srv
