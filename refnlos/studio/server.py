"""The studio's web server: a Starlette app served by uvicorn, one websocket per tab.

Routes
------
``GET /``                          the page (``static/index.html``)
``GET /static/...``                the page's scripts and styles (shipped in the package)
``GET /download/{session}/{what}`` ``scene.toml``, ``capture.h5`` (tal HDF5), ``image.npz``,
                                   ``image.png`` of a session's current state
``WS  /ws``                        a session: messages of :mod:`refnlos.studio.protocol` in,
                                   JSON status/error texts and binary frames out

Safety: the Host header must name the loopback interface when the server is bound to it (no DNS
rebinding); the websocket Origin must be this server (``http://`` + Host); every message is
validated before use (:func:`refnlos.studio.protocol.parse_message`), in a worker thread so large
messages never block the event loop; a session's engine work runs in its own thread
(:class:`refnlos.studio.session.Session`) and stops when its tab goes.
"""
from __future__ import annotations

import asyncio
import ipaddress
import re
import secrets
import socket
import sys
import tempfile
import threading
import time
from collections import deque
from pathlib import Path
from typing import Dict, Optional

from .. import api
from ..scene import dumps_toml
from ..scene.model import Scene
from .protocol import (MAX_MESSAGE_BYTES, MessageError, message_type, parse_message,
                       scene_to_message, studio_builtins)
from .session import Session

__all__ = ["create_app", "StudioServer", "is_loopback", "STATIC_DIR"]

STATIC_DIR = Path(__file__).parent / "static"
_LOOPBACK_NAMES = {"localhost", "127.0.0.1", "::1"}
_DOWNLOADS = {"scene.toml": "application/toml", "capture.h5": "application/x-hdf5",
              "image.npz": "application/octet-stream", "image.png": "image/png"}


def is_loopback(host: str) -> bool:
    """Whether ``host`` (a name or an address) is the loopback interface."""
    if host in _LOOPBACK_NAMES:
        return True
    try:
        return ipaddress.ip_address(host.strip("[]")).is_loopback
    except ValueError:
        return False


def _host_name(host_header: str) -> str:
    h = host_header.strip().lower()
    if h.startswith("["):
        return h[1:h.find("]")] if "]" in h else h
    return h.rsplit(":", 1)[0] if h.count(":") == 1 else h


def _safe_name(name: str) -> str:
    return re.sub(r"[^A-Za-z0-9_.-]+", "_", name).strip("._") or "scene"


class _HostCheck:
    """ASGI middleware: refuse requests whose Host header is not this (loopback) server."""

    def __init__(self, app, loopback_only: bool):
        self.app = app
        self.loopback_only = loopback_only

    async def __call__(self, scope, receive, send):
        if scope["type"] in ("http", "websocket") and self.loopback_only:
            host = dict(scope.get("headers") or []).get(b"host", b"").decode("latin-1")
            if not is_loopback(_host_name(host)):
                if scope["type"] == "websocket":
                    await send({"type": "websocket.close", "code": 1008})
                    return
                await send({"type": "http.response.start", "status": 403,
                            "headers": [(b"content-type", b"text/plain")]})
                await send({"type": "http.response.body",
                            "body": b"refnlos studio: the Host header must name the loopback "
                                    b"interface (127.0.0.1 / localhost)\n"})
                return
        await self.app(scope, receive, send)


def create_app(initial_scene: Scene, *, loopback_only: bool = True):
    """The studio ASGI app; every new tab starts from ``initial_scene``."""
    from starlette.applications import Starlette
    from starlette.responses import FileResponse, PlainTextResponse, Response
    from starlette.routing import Mount, Route, WebSocketRoute
    from starlette.staticfiles import StaticFiles
    from starlette.websockets import WebSocket, WebSocketDisconnect

    sessions: Dict[str, Session] = {}
    first = scene_to_message(initial_scene)
    builtins = studio_builtins()
    csp = ("default-src 'self'; img-src 'self' data: blob:; style-src 'self'; "
           "script-src 'self'; connect-src 'self'; object-src 'none'; frame-ancestors 'none'")

    async def index(request):
        return FileResponse(STATIC_DIR / "index.html",
                            headers={"Content-Security-Policy": csp,
                                     "Cache-Control": "no-store"})

    async def download(request):
        sid = request.path_params["sid"]
        what = request.path_params["what"]
        s = sessions.get(sid)
        if s is None or what not in _DOWNLOADS:
            return PlainTextResponse("unknown session or download", status_code=404)
        try:
            data = await asyncio.to_thread(_download_bytes, s, what)
        except _NothingYet as e:
            return PlainTextResponse(str(e), status_code=409)
        name = f"{_safe_name(s.scene.name)}_{what}"
        return Response(data, media_type=_DOWNLOADS[what],
                        headers={"Content-Disposition": f'attachment; filename="{name}"'})

    async def ws_endpoint(websocket: WebSocket):
        host = websocket.headers.get("host", "")
        origin = websocket.headers.get("origin")
        if origin is None or origin.rstrip("/").lower() != f"http://{host}".lower():
            await websocket.close(code=1008)   # before accept: the handshake gets 403
            return
        await websocket.accept()
        loop = asyncio.get_running_loop()
        texts: deque = deque()
        latest = {"frame": None}
        wake = asyncio.Event()

        def _push_json(d):
            texts.append(d)
            wake.set()

        def _push_frame(b):
            latest["frame"] = b
            wake.set()

        def emit_json(d):
            try:
                loop.call_soon_threadsafe(_push_json, d)
            except RuntimeError:  # the loop is gone: the tab closed
                pass

        def emit_frame(b):
            try:
                loop.call_soon_threadsafe(_push_frame, b)
            except RuntimeError:
                pass

        sid = secrets.token_urlsafe(16)
        await websocket.send_json({
            "type": "hello", "session": sid, "builtins": builtins, "seq": 0,
            "scene": first, "limits": {"max_message_bytes": MAX_MESSAGE_BYTES}})
        session = Session(sid, emit_json, emit_frame, initial_scene)
        sessions[sid] = session

        async def sender():
            try:
                while True:
                    await wake.wait()
                    wake.clear()
                    while texts:
                        await websocket.send_json(texts.popleft())
                    f, latest["frame"] = latest["frame"], None
                    if f is not None:
                        await websocket.send_bytes(f)
            except (WebSocketDisconnect, RuntimeError, OSError):
                pass   # the tab went away mid-send: the receive loop ends the session

        inbox: deque = deque()          # (raw message, perf_counter at arrival)
        got = asyncio.Event()

        async def handler():
            """Validate and apply the messages in order; of several queued scene edits only
            the last is validated (a drag sends faster than a large scene validates)."""
            while True:
                await got.wait()
                got.clear()
                batch = list(inbox)
                inbox.clear()
                kinds = [message_type(raw) for raw, _ in batch]
                last_scene = max((i for i, k in enumerate(kinds) if k == "scene"), default=-1)
                for i, (raw, received_at) in enumerate(batch):
                    if kinds[i] == "scene" and i != last_scene:
                        continue   # superseded by a later edit in the queue
                    try:
                        msg = await asyncio.to_thread(parse_message, raw)
                    except MessageError as e:
                        _push_json({"type": "error", "message": str(e)})
                        continue
                    kind = msg["type"]
                    if kind in ("scene", "open", "upload"):
                        if kind != "scene":   # the page takes the loaded scene as its own
                            d = await asyncio.to_thread(scene_to_message, msg["scene"])
                            _push_json({"type": "scene", "seq": msg["seq"], "scene": d})
                        session.submit_scene(msg["seq"], msg["scene"], received_at)
                    elif kind == "view":
                        session.set_view(msg["fluence"], msg["phase"])
                    elif kind == "stop":
                        session.stop()

        task = asyncio.create_task(sender())
        htask = asyncio.create_task(handler())
        try:
            while True:
                m = await websocket.receive()
                if m["type"] == "websocket.disconnect":
                    break
                raw = m.get("text") if m.get("text") is not None else m.get("bytes")
                inbox.append((raw, time.perf_counter()))
                got.set()
        except WebSocketDisconnect:
            pass
        finally:
            task.cancel()
            htask.cancel()
            sessions.pop(sid, None)
            await asyncio.to_thread(session.close)

    async def favicon(request):
        return Response(status_code=204)

    app = Starlette(routes=[
        Route("/", index),
        Route("/favicon.ico", favicon),
        Route("/download/{sid}/{what}", download),
        Mount("/static", StaticFiles(directory=str(STATIC_DIR)), name="static"),
        WebSocketRoute("/ws", ws_endpoint),
    ])
    app.state.sessions = sessions
    return _HostCheck(app, loopback_only)


class _NothingYet(Exception):
    pass


def _download_bytes(s: Session, what: str) -> bytes:
    scene = s.scene
    if what == "scene.toml":
        return dumps_toml(scene).encode("utf-8")
    cap, rec = s.capture, s.recon
    if cap is None or rec is None:
        raise _NothingYet("nothing rendered yet: wait for the first batch")
    with tempfile.TemporaryDirectory(prefix="refnlos-studio-") as d:
        p = Path(d) / what
        if what == "capture.h5":
            api.save_capture(p, cap, scene_text=dumps_toml(scene), scene_format="refnlos-toml")
        else:
            api.save_image(p, rec)
        return p.read_bytes()


class StudioServer:
    """A studio server on a bound socket (port 0 picks a free one), run in a thread or in the
    foreground.

    Parameters
    ----------
    scene : the scene every new tab starts from.
    host, port : where to listen (loopback by default; another host is warned about).
    """

    def __init__(self, scene: Scene, host: str = "127.0.0.1", port: int = 8765):
        import uvicorn

        self.loopback = is_loopback(host)
        fam = socket.AF_INET6 if ":" in host else socket.AF_INET
        self.sock = socket.socket(fam, socket.SOCK_STREAM)
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            self.sock.bind((host, int(port)))
            self.sock.listen(128)   # connections wait for the server from now on
        except OSError as e:
            self.sock.close()
            raise OSError(f"--port {port}: cannot listen on {host}:{port} ({e.strerror or e}); "
                          "pick another port (0 = any free one)") from None
        self.host = host
        self.port = self.sock.getsockname()[1]
        self.app = create_app(scene, loopback_only=self.loopback)
        cfg = uvicorn.Config(self.app, log_level="warning", ws_max_size=2 * MAX_MESSAGE_BYTES,
                             ws_ping_interval=20.0, ws_ping_timeout=20.0, lifespan="off")
        self.server = uvicorn.Server(cfg)
        self._thread: Optional[threading.Thread] = None

    @property
    def url(self) -> str:
        h = f"[{self.host}]" if ":" in self.host else self.host
        return f"http://{h}:{self.port}/"

    @property
    def sessions(self) -> Dict[str, Session]:
        return self.app.app.state.sessions

    def serve_forever(self) -> None:
        """Serve in the foreground until Ctrl-C."""
        self.server.run(sockets=[self.sock])

    def start(self) -> "StudioServer":
        """Serve in a background thread (tests, benchmarks); returns when it accepts."""
        self._thread = threading.Thread(target=self.server.run, kwargs={"sockets": [self.sock]},
                                        daemon=True, name="studio-server")
        self._thread.start()
        t0 = time.monotonic()
        while not self.server.started:
            if not self._thread.is_alive() or time.monotonic() - t0 > 30:
                raise RuntimeError("the studio server did not start")
            time.sleep(0.02)
        return self

    def stop(self) -> None:
        self.server.should_exit = True
        if self._thread is not None:
            self._thread.join(15)
        for s in list(self.sessions.values()):
            s.close()
        self.sock.close()


def serve(config: Optional[str] = None, host: str = "127.0.0.1", port: int = 8765) -> int:
    """``refnlos studio``: load ``config`` (default: the Bunny), print the URL, serve."""
    scene = api.load_scene(config or "Bunny")
    srv = StudioServer(scene, host, port)
    if not srv.loopback:
        print(f"refnlos studio: warning: listening on {host}, not the loopback interface: "
              "anyone who can reach this machine can use the studio", file=sys.stderr)
    print(f"refnlos studio: {scene.name} at {srv.url}  (Ctrl-C stops)", flush=True)
    try:
        srv.serve_forever()
    except KeyboardInterrupt:
        pass
    return 0
