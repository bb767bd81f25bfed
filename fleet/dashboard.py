"""A live web dashboard of a running fleet: one page, fed over a websocket from Zenoh.

The server (aiohttp: a small, well-kept async HTTP and websocket library) joins the
fleet as one more Zenoh client. It fetches the fused map once (the world's
queryable), then follows the world's views (map changes, poses, trails, goals,
status: :class:`fleet.feed.Feed`) and the robots' liveliness tokens. Every websocket client gets the
whole map once and then, ten times a second, only the cells that changed, the
robots' poses, goals and new trajectory cells, frontier clusters (once a second),
coverage and distance, each robot's liveness and message rate, and fault events.

Killing a robot and adding one (the same operations as ``fleet kill`` and
``fleet join``) are POST requests guarded by a token printed on the terminal.

    fleet watch --connect tcp/HOST:PORT --run NAME [--port 8765] [--foxglove [PORT]]
    fleet up ... --dashboard [PORT]

``--foxglove`` also serves the run to Foxglove from this process (:mod:`fleet.live`, in a thread of its own).
"""

from __future__ import annotations

import argparse
import asyncio
import logging
import os
import secrets
import subprocess
import sys
import threading
from pathlib import Path
from typing import TYPE_CHECKING
from urllib.parse import quote

from aiohttp import WSMsgType, web

from fleet import messages as msg
from fleet.feed import Feed
from fleet.options import TOKEN_ENV, option_words
from fleet.settings import add_watch_arguments
from fleet.spawn import python_module, spawn, terminate
from fleet.transport import Node, config_from_args

log = logging.getLogger(__name__)

if TYPE_CHECKING:
    from fleet.live import FoxgloveLink

PAGE = Path(__file__).with_name("dashboard.html")


class Dashboard:
    """The aiohttp application: the page, the websocket, and the guarded kill/join actions."""

    def __init__(self, feed: Feed, connect: list[str], token: str, period_s: float = 0.1) -> None:
        self.feed, self.connect, self.token, self.period_s = feed, connect, token, period_s
        self.sockets: set[web.WebSocketResponse] = set()
        self.joiners: list[subprocess.Popen] = []
        self.app = web.Application()
        self.app.add_routes([web.get("/", self.page), web.get("/ws", self.websocket),
                             web.get("/api/health", self.health), web.post("/api/kill/{robot}", self.kill),
                             web.post("/api/join", self.join)])
        self.app.on_startup.append(self._start)
        self.app.on_cleanup.append(self._stop)

    async def page(self, request: web.Request) -> web.Response:
        return web.Response(text=PAGE.read_text(), content_type="text/html")

    async def health(self, request: web.Request) -> web.Response:
        """Who serves here: a launcher waiting for this dashboard checks the pid (not another server on the port)."""
        return web.json_response({"run": self.feed.run, "pid": os.getpid()})

    def _authorized(self, request: web.Request) -> bool:
        return secrets.compare_digest(request.headers.get("X-Fleet-Token", request.query.get("token", "")),
                                      self.token)

    async def kill(self, request: web.Request) -> web.Response:
        if not self._authorized(request):
            return web.json_response({"error": "bad or missing token"}, status=403)
        try:
            rid = int(request.match_info["robot"])
        except ValueError:
            return web.json_response({"error": "robot must be an integer"}, status=400)
        if rid not in self.feed.alive:
            return web.json_response({"error": f"robot {rid} is not alive"}, status=404)
        self.feed.node.put(msg.key(self.feed.run, "control"), msg.Control("kill", rid), must_arrive=True)
        return web.json_response({"killed": rid})

    async def join(self, request: web.Request) -> web.Response:
        if not self._authorized(request):
            return web.json_response({"error": "bad or missing token"}, status=403)
        env = {k: v for k, v in os.environ.items() if k != TOKEN_ENV}  # the robot needs no token
        p = spawn(python_module("fleet.cli", "join", *option_words(run=self.feed.run, connect=list(self.connect),
                                                                   seed=len(self.joiners))), env=env)
        self.joiners.append(p)
        return web.json_response({"joined_pid": p.pid})

    async def websocket(self, request: web.Request) -> web.WebSocketResponse:
        ws = web.WebSocketResponse(heartbeat=10.0)
        await ws.prepare(request)
        while self.feed.map is None:
            await asyncio.sleep(0.1)
        await ws.send_json(self.feed.init_frame())
        self.sockets.add(ws)
        try:
            async for m in ws:
                if m.type == WSMsgType.ERROR:
                    break
        finally:
            self.sockets.discard(ws)
        return ws

    async def _start(self, app: web.Application) -> None:
        self._task = asyncio.create_task(self._pump())

    async def _stop(self, app: web.Application) -> None:
        self._task.cancel()
        terminate(self.joiners)

    async def _pump(self) -> None:
        """Fetch the map, then send every client the changes ten times a second."""
        while self.feed.map is None:
            if not await asyncio.to_thread(self.feed.fetch_map):
                await asyncio.sleep(0.5)
        while True:
            self.feed.poll()
            frame = self.feed.update_frame()
            for ws in list(self.sockets):
                try:
                    await ws.send_json(frame)
                except (ConnectionResetError, RuntimeError):
                    self.sockets.discard(ws)
            await asyncio.sleep(self.period_s)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="fleet watch", description="A live web dashboard of a running fleet.")
    add_watch_arguments(p)
    a = p.parse_args(argv)
    try:
        msg.check_run_name(a.run)
    except ValueError as exc:
        p.error(str(exc))
    token = a.token or os.environ.get(TOKEN_ENV) or secrets.token_urlsafe(12)
    try:
        node = Node(config_from_args(a, "client"))
    except ConnectionError as exc:
        log.error(f"fleet watch: error: {exc}")
        return 3
    url = f"http://{a.host}:{a.port}/?token={quote(token, safe='')}"

    def listening(_: str) -> None:  # run_app calls it once the port is bound
        print(f"fleet watch: {url}  (the token guards kill and add)", file=sys.stderr, flush=True)

    stop = threading.Event()
    live = None
    with node:
        try:
            if a.foxglove is not None:
                live = start_foxglove(a, stop)
            dash = Dashboard(Feed(node, a.run), a.connect, token)
            try:
                web.run_app(dash.app, host=a.host, port=a.port, print=listening, handle_signals=True)
            except OSError as exc:  # the port is taken, or the address is not this host's
                why = os.strerror(exc.errno) if exc.errno else str(exc)
                log.error(f"fleet watch: error: cannot serve on {a.host}:{a.port}: {why}")
                return 3
            return 0
        except RuntimeError as exc:  # the Foxglove port is taken
            log.error(f"fleet watch: error: {exc}")
            return 3
        finally:
            stop.set()
            if live is not None:
                live[0].join(timeout=5)
                live[1].close()


def start_foxglove(a: argparse.Namespace, stop: threading.Event) -> tuple[threading.Thread, FoxgloveLink]:
    """The Foxglove server and its bridge thread (its own Zenoh session), until ``stop`` is set."""
    from fleet.live import FoxgloveLink, serve

    link = FoxgloveLink(a.host, a.foxglove)
    thread = threading.Thread(target=serve, args=(a.run, a.connect, [link], a.map), kwargs={"stop": stop},
                              name="foxglove", daemon=True)
    thread.start()
    print(f"fleet watch: Foxglove on ws://{a.host}:{link.port}", file=sys.stderr, flush=True)
    return thread, link


if __name__ == "__main__":
    from fleet.options import setup_logging

    setup_logging()
    sys.exit(main())
