"""The studio's web server: a Starlette app served by uvicorn, one websocket per tab.

Routes
------
``GET /``                          the page (``static/index.html``)
``GET /static/...``                the page's scripts and styles (shipped in the package)
``GET /download/{session}/{what}`` ``scene.toml``, ``capture.h5`` (tal HDF5), ``image.npz``,
                                   ``image.png`` (the figure: metre axes, colour bar, the
                                   relay wall / SPADs / laser spot, the mirror region
                                   hatched, as ``refnlos run`` writes it), ``image_raw.png``
                                   (Flatland-style, one pixel per voxel), ``H.png`` (H on
                                   SPAD position and time axes) of a session's current state
``WS  /ws``                        a session: messages of :mod:`refnlos.studio.protocol` in,
                                   JSON status/error/ack texts and binary frames out

Safety (README "Security"):

- **Host allow-list, on every binding.** The Host header must name this server: a loopback
  name or address, and when bound beyond loopback also the machine's names and addresses and
  the ``--allow-host`` names (no DNS rebinding: ``Host: evil.com`` is refused whatever the
  binding). The websocket Origin must be this server (``http(s)://`` + Host).
- **Token.** Bound beyond loopback (or with ``--token``), every request must carry the server's
  token: ``?token=...`` (the URL printed once at start, as Jupyter does; the page then keeps it
  in an HttpOnly, SameSite=Strict cookie), the cookie, or ``Authorization: token ...``.
- **Every message gets an answer** (:class:`TabProtocol`): an ``ack`` (superseded scene edits
  too), the loaded scene, or a one-line ``error``; the tab's handler never dies.
- **Limits**: at most :data:`MAX_TABS` tabs, :data:`MAX_QUEUED_BYTES` of unread messages per
  tab, messages of 16 MiB, the per-tab scene limits of :mod:`refnlos.studio.protocol`, one
  memory budget shared by all tabs (:mod:`refnlos.studio.budget`), :data:`MAX_DOWNLOADS`
  downloads at a time, download names of at most :data:`MAX_NAME_CHARS` characters.
- Messages are parsed in a bounded thread pool (:data:`PARSE_WORKERS`), never in the event
  loop; the engine runs in the bounded :class:`refnlos.studio.session.EnginePool` (a fixed
  number of threads whatever the number of tabs); a closed tab leaves it at once.
"""
from __future__ import annotations

import asyncio
import concurrent.futures
import hmac
import ipaddress
import re
import secrets
import socket
import sys
import tempfile
import threading
import time
import traceback
from collections import deque
from pathlib import Path
from typing import Callable, Dict, Iterable, Optional, Sequence
from urllib.parse import parse_qs

from .. import api
from ..scene import dumps_toml
from ..scene.model import Scene
from . import budget as _budget
from .protocol import (MAX_MESSAGE_BYTES, MessageError, message_type, parse_message,
                       scene_to_message, studio_builtins)
from .session import EnginePool, Session

__all__ = ["create_app", "StudioServer", "TabProtocol", "is_loopback", "allowed_host",
           "machine_host_names", "STATIC_DIR", "MAX_TABS", "MAX_QUEUED_BYTES",
           "MAX_NAME_CHARS", "download_name"]

STATIC_DIR = Path(__file__).parent / "static"
_LOOPBACK_NAMES = {"localhost", "127.0.0.1", "::1", "localhost.localdomain", "ip6-localhost"}
_DOWNLOADS = {"scene.toml": "application/toml", "capture.h5": "application/x-hdf5",
              "image.npz": "application/octet-stream", "image.png": "image/png",
              "image_raw.png": "image/png", "H.png": "image/png"}
#: Most tabs (websocket sessions) of one server at a time; one more is told so and closed.
MAX_TABS = 64
#: Most bytes of messages of one tab waiting to be handled; more are answered with an error
#: and dropped (a tab cannot queue unbounded memory).
MAX_QUEUED_BYTES = 2 * MAX_MESSAGE_BYTES
#: Threads that parse messages (all tabs together; one tab's messages are handled in order).
PARSE_WORKERS = 2
#: Downloads prepared at a time (all tabs together).
MAX_DOWNLOADS = 2
#: Longest scene-name part of a download's file name (characters).
MAX_NAME_CHARS = 80
#: Messages at least this large reserve their parsing memory in the budget first.
BIG_MESSAGE_BYTES = 1 << 20
#: Name of the token cookie (suffixed by the port: cookies are shared by every port of a host).
TOKEN_COOKIE = "refnlos_studio_token"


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


def _normal_host(h: str) -> str:
    return h.strip().strip("[]").rstrip(".").lower()


def machine_host_names(bound: str) -> set:
    """The names and addresses by which this machine may be reached on the interface
    ``bound``: the host name, its fully qualified name and their addresses, and ``bound``
    itself; for a wildcard binding (0.0.0.0, ::) every interface address too (psutil when
    installed, else the host name's addresses)."""
    names = {_normal_host(bound)}
    try:
        hn = socket.gethostname()
        names |= {_normal_host(hn), _normal_host(socket.getfqdn(hn))}
        for info in socket.getaddrinfo(hn, None):
            names.add(_normal_host(info[4][0]))
    except (OSError, UnicodeError):
        pass
    if _normal_host(bound) in ("0.0.0.0", "::", ""):
        try:
            import psutil

            for addrs in psutil.net_if_addrs().values():
                for a in addrs:
                    if a.family in (socket.AF_INET, socket.AF_INET6):
                        names.add(_normal_host(a.address.split("%", 1)[0]))
        except Exception:  # noqa: BLE001 - psutil missing or failing: the names above
            pass
    names.discard("0.0.0.0")
    names.discard("::")
    names.discard("")
    return names


def allowed_host(host_header: str, allowed: Iterable[str]) -> bool:
    """Whether the Host header names this server: a loopback name or address, one of
    ``allowed`` (exact, case-insensitive), or a subdomain of an entry that starts with a dot
    (``.example.org``)."""
    h = _normal_host(_host_name(host_header))
    if not h:
        return False
    if is_loopback(h):
        return True
    for a in allowed:
        a = str(a).strip().lower()
        if a.startswith("."):
            if h.endswith(a) or h == a[1:]:
                return True
        elif _normal_host(a) == h:
            return True
    return False


def _safe_name(name: str) -> str:
    return re.sub(r"[^A-Za-z0-9_.-]+", "_", name[:4 * MAX_NAME_CHARS]).strip("._")[
        :MAX_NAME_CHARS].strip("._") or "scene"


def download_name(scene_name: str, what: str) -> str:
    """The file name of a download: ASCII letters, digits, ``_.-`` only, the scene's part cut
    to :data:`MAX_NAME_CHARS` characters (a 100 000-character scene name gave a
    Content-Disposition header over 64 KiB)."""
    return f"{_safe_name(str(scene_name))}_{what}"


def _request_token(scope, cookie_name: str) -> Optional[str]:
    """The token a request carries: ``?token=``, the cookie, or ``Authorization: token``."""
    qs = parse_qs(scope.get("query_string", b"").decode("latin-1"))
    if qs.get("token"):
        return qs["token"][0]
    headers = dict(scope.get("headers") or [])
    auth = headers.get(b"authorization", b"").decode("latin-1").strip()
    if auth.lower().startswith("token "):
        return auth[6:].strip()
    for part in headers.get(b"cookie", b"").decode("latin-1").split(";"):
        k, _, v = part.strip().partition("=")
        if k == cookie_name:
            return v
    return None


class _Guard:
    """ASGI middleware: refuse requests whose Host header is not this server (every binding)
    and, with a token, requests that do not carry it."""

    def __init__(self, app, allowed_hosts: Sequence[str], token: Optional[str], port: int):
        self.app = app
        self.allowed_hosts = tuple(allowed_hosts)
        self.token = token
        self.cookie = f"{TOKEN_COOKIE}_{port}"

    async def _refuse(self, scope, send, status: int, text: bytes):
        if scope["type"] == "websocket":
            await send({"type": "websocket.close", "code": 1008})
            return
        await send({"type": "http.response.start", "status": status,
                    "headers": [(b"content-type", b"text/plain; charset=utf-8"),
                                (b"cache-control", b"no-store")]})
        await send({"type": "http.response.body", "body": text})

    async def __call__(self, scope, receive, send):
        if scope["type"] not in ("http", "websocket"):
            return await self.app(scope, receive, send)
        host = dict(scope.get("headers") or []).get(b"host", b"").decode("latin-1")
        if not allowed_host(host, self.allowed_hosts):
            return await self._refuse(
                scope, send, 403,
                b"refnlos studio: the Host header must name this server (a loopback name, the "
                b"machine's name or address, or a name given with --allow-host)\n")
        if self.token is not None:
            given = _request_token(scope, self.cookie)
            if given is None or not hmac.compare_digest(given.encode("utf-8", "replace"),
                                                        self.token.encode("utf-8")):
                return await self._refuse(
                    scope, send, 403,
                    b"refnlos studio: this server needs its token: open the URL it printed "
                    b"at start (it ends in ?token=...)\n")
            qs = parse_qs(scope.get("query_string", b"").decode("latin-1"))
            if scope["type"] == "http" and scope.get("path") == "/" and qs.get("token"):
                # keep the token in a cookie and take it out of the address bar
                cookie = (f"{self.cookie}={self.token}; Path=/; HttpOnly; SameSite=Strict")
                await send({"type": "http.response.start", "status": 302,
                            "headers": [(b"location", b"/"),
                                        (b"set-cookie", cookie.encode("latin-1")),
                                        (b"cache-control", b"no-store")]})
                await send({"type": "http.response.body", "body": b""})
                return
        await self.app(scope, receive, send)


class TabProtocol:
    """The messages of one tab: each is parsed (:func:`parse_message`), applied to the tab's
    session and answered; no I/O, no event loop, so that it can be driven directly (the
    fuzz test) as well as by the server.

    Every message gets exactly one answer through ``reply``: ``{"type": "ack", "seq", "of"}``
    (a superseded scene edit: ``"superseded": true``; an opened or uploaded scene: the
    ``scene`` message instead), or ``{"type": "error", "seq", "message"}``. :meth:`handle`
    never raises.

    Parameters
    ----------
    session : the tab's :class:`~refnlos.studio.session.Session` (or an object with its
        ``submit_scene``, ``set_view`` and ``stop``).
    reply : callable(dict), thread-safe.
    budget : the shared :class:`~refnlos.studio.budget.MemoryBudget` (large messages reserve
        their parsing memory first).
    """

    def __init__(self, session, reply: Callable[[dict], None],
                 budget: Optional["_budget.MemoryBudget"] = None):
        self.session = session
        self.reply = reply
        self.budget = budget
        self.handled = 0

    def handle(self, raw, received_at: Optional[float] = None, superseded: bool = False) -> None:
        self.handled += 1
        try:
            self._handle(raw, received_at, superseded)
        except MessageError as e:
            self._error(e.seq, str(e))
        except BaseException as e:  # noqa: BLE001 - the handler never dies, every message
            try:                     # gets an answer
                traceback.print_exception(e, file=sys.stderr)
            except Exception:  # noqa: BLE001
                pass
            self._error(None, f"message: the server could not handle it ({type(e).__name__}; "
                              "logged on the server)")

    def _error(self, seq, text: str) -> None:
        self.reply({"type": "error", "seq": seq, "message": str(text).splitlines()[0][:2000]
                    if text else "error"})

    def _handle(self, raw, received_at, superseded) -> None:
        if superseded:
            self.reply({"type": "ack", "seq": _peek_seq(raw), "of": "scene", "superseded": True})
            return
        size = len(raw) if isinstance(raw, (str, bytes, bytearray)) else 0
        key = None
        if self.budget is not None and size >= BIG_MESSAGE_BYTES:
            key = object()
            if not self.budget.try_reserve(key, _budget.MESSAGE_BYTES_FACTOR * size):
                raise MessageError(
                    f"message: reading {size} bytes needs "
                    f"{_budget.format_bytes(_budget.MESSAGE_BYTES_FACTOR * size)} of memory, "
                    f"more than the studio's memory budget has free now "
                    f"({_budget.format_bytes(self.budget.total - self.budget.used)} of "
                    f"{_budget.format_bytes(self.budget.total)}): try again, close other tabs "
                    "or send a smaller scene")
        try:
            msg = parse_message(raw)
            kind = msg["type"]
            if kind in ("scene", "open", "upload", "facet"):
                if kind != "scene":   # the page takes the loaded scene as its own
                    d = scene_to_message(msg["scene"])
                    # where it came from: an upload named like a built-in is not that built-in
                    origin = {"kind": kind}
                    if kind == "upload":
                        origin["filename"] = msg.get("filename", "")
                    self.reply({"type": "scene", "seq": msg["seq"], "scene": d,
                                "origin": origin})
                    self.session.submit_scene(msg["seq"], msg["scene"], received_at)
                else:
                    self.session.submit_scene(msg["seq"], msg["scene"], received_at)
                    self.reply({"type": "ack", "seq": msg["seq"], "of": kind})
            elif kind == "view":
                try:
                    self.session.set_view(msg["fluence"], msg["phase"], msg.get("overlay", False))
                except TypeError:   # a session object without the overlay
                    self.session.set_view(msg["fluence"], msg["phase"])
                self.reply({"type": "ack", "seq": None, "of": kind})
            elif kind == "stop":
                self.session.stop()
                self.reply({"type": "ack", "seq": None, "of": kind})
        finally:
            if key is not None:
                self.budget.release(key)


def _peek_seq(raw):
    """The ``seq`` of a message known to be a scene edit (None when it cannot be read)."""
    import json

    try:
        seq = json.loads(raw).get("seq")
    except Exception:  # noqa: BLE001
        return None
    return seq if isinstance(seq, int) and not isinstance(seq, bool) else None


def create_app(initial_scene: Scene, *, loopback_only: bool = True,
               allowed_hosts: Sequence[str] = (), token: Optional[str] = None,
               budget: Optional["_budget.MemoryBudget"] = None,
               pool: Optional[EnginePool] = None, port: int = 0, max_tabs: int = MAX_TABS):
    """The studio ASGI app; every new tab starts from ``initial_scene``.

    Parameters
    ----------
    loopback_only : kept for compatibility: the Host check is on for every binding
        (``allowed_hosts`` names what else than loopback is this server).
    allowed_hosts : names and addresses accepted in the Host header besides loopback ones.
    token : required from every request when given.
    budget, pool : the memory budget and the engine pool shared by the tabs (default: new).
    port : the server's port (names the token cookie).
    max_tabs : most tabs at a time.
    """
    from starlette.applications import Starlette
    from starlette.responses import FileResponse, PlainTextResponse, Response
    from starlette.routing import Mount, Route, WebSocketRoute
    from starlette.staticfiles import StaticFiles
    from starlette.websockets import WebSocket, WebSocketDisconnect

    budget = budget if budget is not None else _budget.MemoryBudget()
    pool = pool if pool is not None else EnginePool()
    parse_pool = concurrent.futures.ThreadPoolExecutor(PARSE_WORKERS,
                                                       thread_name_prefix="studio-parse")
    sessions: Dict[str, Session] = {}
    first = scene_to_message(initial_scene)
    builtins = studio_builtins()
    materials = _material_table()
    csp = ("default-src 'self'; img-src 'self' data: blob:; style-src 'self'; "
           "script-src 'self'; connect-src 'self'; object-src 'none'; frame-ancestors 'none'")
    downloads = {"sem": None}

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
        if downloads["sem"] is None:
            downloads["sem"] = asyncio.Semaphore(MAX_DOWNLOADS)
        async with downloads["sem"]:
            try:
                data = await asyncio.to_thread(_download_bytes, s, what)
            except _NothingYet as e:
                return PlainTextResponse(str(e), status_code=409)
            except Exception as e:  # noqa: BLE001 - one line, the server goes on
                if not isinstance(e, (ValueError, MemoryError, OSError)):
                    traceback.print_exception(e, file=sys.stderr)
                return PlainTextResponse(f"download failed: {str(e).splitlines()[0][:300]}"
                                         if str(e) else "download failed", status_code=500)
        name = download_name(s.scene.name, what)
        return Response(data, media_type=_DOWNLOADS[what],
                        headers={"Content-Disposition": f'attachment; filename="{name}"',
                                 "Cache-Control": "no-store"})

    async def ws_endpoint(websocket: WebSocket):
        host = websocket.headers.get("host", "")
        origin = websocket.headers.get("origin")
        if origin is None or origin.rstrip("/").lower() not in (
                f"http://{host}".lower(), f"https://{host}".lower()):
            await websocket.close(code=1008)   # before accept: the handshake gets 403
            return
        await websocket.accept()
        if len(sessions) >= max_tabs:
            await websocket.send_json({"type": "error", "seq": None, "message":
                                       f"the studio has {len(sessions)} tabs open, its limit: "
                                       "close a tab and reload this one"})
            await websocket.close(code=1013)
            return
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
            "scene": first, "limits": {"max_message_bytes": MAX_MESSAGE_BYTES},
            "materials": materials})
        session = Session(sid, emit_json, emit_frame, initial_scene, pool=pool, budget=budget)
        sessions[sid] = session
        tab = TabProtocol(session, emit_json, budget)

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
            except Exception as e:  # noqa: BLE001
                traceback.print_exception(e, file=sys.stderr)

        inbox: deque = deque()          # (raw message, perf_counter at arrival)
        queued = {"bytes": 0}
        got = asyncio.Event()

        async def handler():
            """Handle the messages in order; of several queued scene edits only the last is
            parsed (a drag sends faster than a large scene validates), the others are
            acknowledged as superseded."""
            while True:
                await got.wait()
                got.clear()
                batch = list(inbox)
                inbox.clear()
                try:
                    kinds = [message_type(raw) for raw, _ in batch]
                except Exception:  # noqa: BLE001 - message_type never raises; be sure
                    kinds = [None] * len(batch)
                last_scene = max((i for i, k in enumerate(kinds) if k == "scene"), default=-1)
                for i, (raw, received_at) in enumerate(batch):
                    try:
                        await loop.run_in_executor(
                            parse_pool, tab.handle, raw, received_at,
                            kinds[i] == "scene" and i != last_scene)
                    except asyncio.CancelledError:
                        raise
                    except BaseException as e:  # noqa: BLE001 - the handler never dies
                        traceback.print_exception(e, file=sys.stderr)
                        _push_json({"type": "error", "seq": None,
                                    "message": f"message: the server could not handle it "
                                               f"({type(e).__name__})"})
                    finally:
                        queued["bytes"] -= _size(raw)

        task = asyncio.create_task(sender())
        htask = asyncio.create_task(handler())
        try:
            while True:
                m = await websocket.receive()
                if m["type"] == "websocket.disconnect":
                    break
                raw = m.get("text") if m.get("text") is not None else m.get("bytes")
                n = _size(raw)
                if queued["bytes"] + n > MAX_QUEUED_BYTES:
                    _push_json({"type": "error", "seq": None, "message":
                                f"message: dropped, {queued['bytes']} bytes of this tab's "
                                "messages are still waiting to be handled: send fewer"})
                    continue
                queued["bytes"] += n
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
    app.state.budget = budget
    app.state.pool = pool
    app.state.parse_pool = parse_pool
    return _Guard(app, allowed_hosts, token, port)


def _material_table() -> dict:
    """The materials the page offers: each type's numeric parameters with their defaults, and
    which types the relay wall may have (:func:`refnlos.scene.validate.wall_materials`)."""
    from ..materials import registry
    from ..scene.validate import wall_materials

    types = {}
    for t in registry.types():
        types[t.name] = {p.name: p.default for p in t.params
                         if isinstance(p.default, (int, float)) and not isinstance(p.default,
                                                                                   bool)}
    return {"types": types, "wall": [t.name for t in wall_materials()]}


def _size(raw) -> int:
    return len(raw) if isinstance(raw, (str, bytes, bytearray)) else 0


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
        elif what == "image.png":     # the command line's figure (refnlos run's image.png)
            from ..plot.outputs import save_reconstruction_figure
            from ..plot.setup import setup_of

            save_reconstruction_figure(p, rec, setup=setup_of(cap, scene),
                                       overlay_scene=scene if s.overlay_on else None)
        elif what == "image_raw.png":
            api.save_image(p, rec)
        elif what == "H.png":
            from ..plot.capture import save_H_png

            save_H_png(cap, p)
        else:
            api.save_image(p, rec)
        return p.read_bytes()


class StudioServer:
    """A studio server on a bound socket (port 0 picks a free one), run in a thread or in the
    foreground.

    Parameters
    ----------
    scene : the scene every new tab starts from.
    host, port : where to listen (loopback by default).
    allow_hosts : more names accepted in the Host header (``--allow-host``; a leading dot
        accepts a domain's subdomains), besides loopback ones and, beyond loopback, the
        machine's names and addresses.
    token : the token every request must carry; default: none on loopback, a new random one
        (``secrets.token_urlsafe(32)``) on any other binding. ``url`` includes it.
    memory_budget : bytes of the memory budget shared by the tabs (default
        :func:`refnlos.studio.budget.default_budget_bytes`).
    workers : threads of the engine pool.
    max_tabs : most tabs at a time.
    """

    def __init__(self, scene: Scene, host: str = "127.0.0.1", port: int = 8765, *,
                 allow_hosts: Sequence[str] = (), token: Optional[str] = None,
                 memory_budget: Optional[int] = None, workers: Optional[int] = None,
                 max_tabs: int = MAX_TABS):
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
        if token is not None and not (isinstance(token, str) and
                                      re.fullmatch(r"[A-Za-z0-9_.~-]{16,256}", token)):
            self.sock.close()
            raise ValueError("--token: must be 16-256 characters of A-Z a-z 0-9 _ . ~ -")
        self.token = token if token is not None else (
            None if self.loopback else secrets.token_urlsafe(32))
        self.allowed_hosts = sorted(
            {_normal_host(h) if not str(h).startswith(".") else str(h).lower()
             for h in allow_hosts}
            | (set() if self.loopback else machine_host_names(host)))
        self.budget = _budget.MemoryBudget(memory_budget)
        self.pool = EnginePool(workers) if workers else EnginePool()
        self.app = create_app(scene, loopback_only=self.loopback,
                              allowed_hosts=self.allowed_hosts, token=self.token,
                              budget=self.budget, pool=self.pool, port=self.port,
                              max_tabs=max_tabs)
        # no permessage-deflate: frames are float32 arrays (they barely compress), and
        # compressing a 2048 x 2048 frame took the event loop for seconds (every tab waited)
        cfg = uvicorn.Config(self.app, log_level="warning", ws_max_size=2 * MAX_MESSAGE_BYTES,
                             ws_ping_interval=20.0, ws_ping_timeout=20.0, lifespan="off",
                             ws_per_message_deflate=False)
        self.server = uvicorn.Server(cfg)
        self._thread: Optional[threading.Thread] = None

    @property
    def url(self) -> str:
        """The page's address (with ``?token=`` when the server has a token). Bound to a
        wildcard address, it names the machine."""
        h = self.host
        if h in ("0.0.0.0", "::", ""):
            h = socket.gethostname()
        h = f"[{h}]" if ":" in h else h
        return f"http://{h}:{self.port}/" + (f"?token={self.token}" if self.token else "")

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
        self.pool.shutdown()
        self.app.app.state.parse_pool.shutdown(wait=False)
        self.sock.close()


def serve(config: Optional[str] = None, host: str = "127.0.0.1", port: int = 8765, *,
          allow_hosts: Sequence[str] = (), token: Optional[str] = None,
          memory_budget: Optional[int] = None) -> int:
    """``refnlos studio``: load ``config`` (default: the Bunny), print the URL once, serve."""
    scene = api.load_scene(config or "Bunny")
    srv = StudioServer(scene, host, port, allow_hosts=allow_hosts, token=token,
                       memory_budget=memory_budget)
    if not srv.loopback:
        print(f"refnlos studio: listening on {host}, beyond the loopback interface: requests "
              f"need the token in the URL below; Host names accepted: "
              f"{', '.join(srv.allowed_hosts) or '(loopback only)'} (more: --allow-host)",
              file=sys.stderr)
    print(f"refnlos studio: {scene.name} at {srv.url}  (Ctrl-C stops; memory budget "
          f"{_budget.format_bytes(srv.budget.total)})", flush=True)
    try:
        srv.serve_forever()
    except KeyboardInterrupt:
        pass
    return 0
