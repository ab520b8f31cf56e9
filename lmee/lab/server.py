"""``lmee serve``: the lab from a browser — an HTTP API over the lab queue, the run catalogue
and the results, and a dashboard over the API.

FastAPI on uvicorn: FastAPI writes the OpenAPI document from the routes themselves (one
source for the API and its description, as the Bluesky HTTP server has it) and runs the
database calls, which block, in its thread pool; uvicorn is the ASGI server FastAPI is
tested with, and takes TLS certificates directly.

The service never drives a hand and never runs in a worker's process: every request that
changes something is a row in the queue (an item, a control request with who asked), and the
workers act on rows (:meth:`lmee.lab.queue.Queue.control`). Security: every route but
``/healthz``, ``/login`` and the dashboard's static script and style sheet needs a token
(``Authorization: Bearer …``, or the session cookie that ``/login`` sets, with a CSRF token on
every request that changes something); ten failed sign-ins or bad tokens a minute from one
client give 429; the pages carry a Content-Security-Policy with no inline script, and every
name that comes from a campaign, a run or a token is escaped by the templates.
"""

from __future__ import annotations

import asyncio
import collections
import hmac
import json
import logging
import secrets
import shlex
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated

from fastapi import Depends, FastAPI, HTTPException, Query, Request
from fastapi.responses import FileResponse, HTMLResponse, JSONResponse, RedirectResponse, StreamingResponse
from starlette.concurrency import run_in_threadpool
from starlette.exceptions import HTTPException as StarletteHTTPException

from lmee.errors import InputError

log = logging.getLogger("lmee")

__all__ = ["ServeSettings", "create_app", "MAX_BODY", "check_bind", "listening_socket", "uvicorn_server"]

MAX_BODY = 1 << 20                 # 1 MiB: a campaign is a few hundred bytes
FAILURES_PER_MINUTE = 10
SESSION_S = 12 * 3600.0
EVENT_POLL_S = 0.2                 # the event stream's look at the queue (a change reaches a client within ~0.3 s)
HEARTBEAT_S = 15.0
#: how long a request waits for a database that does not answer (a restart) before its 503
DB_WAIT_S = 2.0
COOKIE = "lmee_session"
WEB = Path(__file__).with_name("web")
CSP = ("default-src 'self'; script-src 'self'; style-src 'self'; img-src 'self' data:; connect-src 'self'; "
       "frame-ancestors 'none'; base-uri 'none'; form-action 'self'; object-src 'none'")
YAML_TYPES = ("application/yaml", "application/x-yaml", "text/yaml", "text/x-yaml")


@dataclass
class ServeSettings:
    queue: str | None = None                   # the lab queue's URL or path (tokens live there too)
    catalog: str | None = None                 # the run catalogue's URL (None: $LMEE_CATALOG or none)
    results: list[Path] = field(default_factory=list)   # the roots /api/v1/files serves from
    tls: bool = False
    behind_proxy: bool = False
    repo: Path | None = None
    failures_per_minute: int = FAILURES_PER_MINUTE   # failed sign-ins or bad tokens a client may send (then 429)


def check_bind(host: str, tls: bool, behind_proxy: bool) -> None:
    """A non-loopback address without TLS is refused (unless a TLS proxy is declared in front)."""
    import ipaddress

    if host in ("localhost",):
        return
    try:
        loopback = ipaddress.ip_address(host).is_loopback
    except ValueError:
        loopback = False
    if not loopback and not tls and not behind_proxy:
        raise InputError(f"--host {host}: not a loopback address, and no TLS: give --tls-cert FILE --tls-key FILE, "
                         "or --behind-proxy when a reverse proxy with TLS is in front (docs/how-to/lab-service.md)")


def listening_socket(host: str, port: int):
    """A TCP socket bound to ``host:port`` (0: any free port) for :func:`uvicorn_server`."""
    import socket

    sock = socket.socket(socket.AF_INET6 if ":" in host else socket.AF_INET, socket.SOCK_STREAM)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    # inherited by every accepted connection: uvicorn given a bound socket leaves Nagle on, and a
    # response written in two parts then waits for the client's delayed ACK (40 ms a request)
    sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
    try:
        sock.bind((host, port))
    except OSError as exc:
        sock.close()
        raise InputError(f"--host {host} --port {port}: cannot listen there ({exc.strerror or exc})") from None
    return sock


def uvicorn_server(app, tls_cert: str | None = None, tls_key: str | None = None, shutdown_s: float = 3):
    """The uvicorn server of ``app`` (``.run(sockets=[listening_socket(...)])``): quiet, no
    proxy headers of its own (``--behind-proxy`` reads them), a graceful shutdown of at most
    ``shutdown_s`` (the event streams never end by themselves)."""
    import uvicorn

    return uvicorn.Server(uvicorn.Config(app, log_level="warning", access_log=False, ssl_certfile=tls_cert,
                                         ssl_keyfile=tls_key, timeout_graceful_shutdown=shutdown_s,
                                         proxy_headers=False, server_header=False))


# -- what a request may do -------------------------------------------------------------------
class _Failures:
    """Failed sign-ins and bad tokens per client in the last minute."""

    def __init__(self, limit: int, clock=time.monotonic):
        self.limit, self.clock = limit, clock
        self.seen, self.lock = collections.defaultdict(collections.deque), threading.Lock()

    def _trim(self, client: str) -> collections.deque:
        d, now = self.seen[client], self.clock()
        while d and now - d[0] > 60.0:
            d.popleft()
        return d

    def blocked(self, client: str) -> bool:
        with self.lock:
            return len(self._trim(client)) >= self.limit

    def add(self, client: str) -> None:
        with self.lock:
            self._trim(client).append(self.clock())


@dataclass
class _Session:
    token: str
    csrf: str
    expires: float


def _who(token) -> str:
    return f"{token.name} (token)"


# -- the app ---------------------------------------------------------------------------------
def create_app(settings: ServeSettings):
    """The ASGI app (FastAPI) over ``settings``' queue, catalogue and results."""
    from jinja2 import Environment, FileSystemLoader, select_autoescape

    from lmee.lab.queue import Queue, QueueUnavailable
    from lmee.lab.tokens import SCOPES

    # a request waits at most DB_WAIT_S for a database that does not answer, then gets 503
    queue = Queue(settings.queue, repo=settings.repo, retry_s=DB_WAIT_S)
    roots = [Path(r).resolve() for r in settings.results]
    failures, sessions = _Failures(settings.failures_per_minute), {}
    hub = _Hub(queue)
    pages = Environment(loader=FileSystemLoader(WEB), autoescape=select_autoescape(default=True, default_for_string=True))
    pages.filters["when"] = _when
    pages.filters["files_link"] = lambda p: _files_link(p, roots)

    async def lifespan(app):
        task = asyncio.create_task(hub.watch())
        try:
            yield
        finally:
            hub.closing = True
            task.cancel()
            queue.close()

    app = FastAPI(title="LMEE lab service", version=_version(), openapi_url=None, docs_url=None, redoc_url=None,
                  lifespan=lifespan)

    @app.middleware("http")
    async def headers(request: Request, call_next):
        response = await call_next(request)
        response.headers["Content-Security-Policy"] = CSP
        response.headers["X-Frame-Options"] = "DENY"
        response.headers["X-Content-Type-Options"] = "nosniff"
        response.headers["Referrer-Policy"] = "no-referrer"
        response.headers.setdefault("Cache-Control", "no-store")
        if settings.tls or settings.behind_proxy:
            response.headers["Strict-Transport-Security"] = "max-age=31536000"
        return response

    def client_of(request: Request) -> str:
        if settings.behind_proxy:                      # the proxy's own view of the client, its last hop
            fwd = request.headers.get("x-forwarded-for", "")
            if fwd:
                return fwd.split(",")[-1].strip()
        return request.client.host if request.client else "?"

    def token_of(request: Request):
        """The request's token (its row) and whether it came by the session cookie."""
        client = client_of(request)
        if failures.blocked(client):
            raise HTTPException(429, "too many failed sign-ins or bad tokens from this client; wait a minute")
        auth = request.headers.get("authorization")
        if auth:
            kind, _, secret = auth.partition(" ")
            tok = queue.check_token(secret.strip()) if kind.lower() == "bearer" else None
            if tok is None:
                failures.add(client)
                raise HTTPException(401, "a valid token is needed (Authorization: Bearer …)",
                                    headers={"WWW-Authenticate": "Bearer"})
            return tok, None
        sid = request.cookies.get(COOKIE)
        s = sessions.get(sid) if sid else None
        if s is not None and s.expires > time.time():
            tok = queue.check_token(s.token)
            if tok is not None:
                return tok, s
            sessions.pop(sid, None)                    # revoked or expired since the sign-in
        raise HTTPException(401, "sign in (/login) or send a token (Authorization: Bearer …)",
                            headers={"WWW-Authenticate": "Bearer"})

    def need(scope: str):
        def dep(request: Request):
            tok, session = token_of(request)
            if session is not None and request.method not in ("GET", "HEAD"):
                given = request.headers.get("x-csrf-token", "")
                if not hmac.compare_digest(given.encode(), session.csrf.encode()):
                    raise HTTPException(403, "the CSRF token is missing or wrong (X-CSRF-Token)")
            if not tok.allows(scope):
                raise HTTPException(403, f"token {tok.name!r} has scope {tok.scope}; this needs {scope}")
            request.state.session = session
            return tok
        return dep

    def on_rig(tok, scope: str, rig: str | None) -> None:
        if not tok.allows(scope, rig):
            raise HTTPException(403, f"token {tok.name!r} may {scope} only on rigs {', '.join(tok.rigs)}, "
                                     f"not {rig}")

    def item_or_404(item_id: int):
        try:
            return queue.get(item_id)
        except InputError:
            raise HTTPException(404, f"queue item {item_id}: no such item") from None

    @app.exception_handler(InputError)
    async def input_error(request: Request, exc: InputError):
        return JSONResponse({"detail": str(exc)}, status_code=422)

    @app.exception_handler(QueueUnavailable)
    async def database_away(request: Request, exc: QueueUnavailable):
        # (a PostgreSQL restart, a locked SQLite file: a delay, said in one line; the client may ask again)
        log.warning("lmee serve: %s %s: %s", request.method, request.url.path, exc)
        return JSONResponse({"detail": str(exc)}, status_code=503, headers={"Retry-After": "2"})

    @app.exception_handler(StarletteHTTPException)
    async def http_error(request: Request, exc: StarletteHTTPException):
        wants_page = request.method == "GET" and not request.url.path.startswith("/api/") \
            and "text/html" in request.headers.get("accept", "")
        if exc.status_code == 401 and wants_page:
            return RedirectResponse("/login", status_code=303)
        return JSONResponse({"detail": exc.detail}, status_code=exc.status_code, headers=exc.headers)

    # -- open routes
    @app.get("/healthz", include_in_schema=False)
    async def healthz():                    # (on the event loop: no thread of the pool, whatever they wait on)
        return {"ok": True}

    @app.get("/static/{name}", include_in_schema=False)
    def static(name: str):
        if name not in ("dashboard.js", "dashboard.css"):
            raise HTTPException(404, "not found")
        return FileResponse(WEB / name, headers={"Cache-Control": "no-cache"},
                            media_type="text/javascript" if name.endswith(".js") else "text/css")

    @app.get("/login", include_in_schema=False, response_class=HTMLResponse)
    def login_page():
        return pages.get_template("login.html").render(error=None)

    @app.post("/login", include_in_schema=False)
    async def login(request: Request):
        from urllib.parse import parse_qs

        client = client_of(request)
        if failures.blocked(client):
            raise HTTPException(429, "too many failed sign-ins or bad tokens from this client; wait a minute")
        body = await _body(request, 8192)
        given = (parse_qs(body.decode("utf-8", "replace")).get("token") or [""])[0]
        tok = await run_in_threadpool(queue.check_token, given)
        if tok is None:
            failures.add(client)
            return HTMLResponse(pages.get_template("login.html").render(error="That token is not valid."),
                                status_code=401)
        now = time.time()
        for old in [k for k, v in sessions.items() if v.expires <= now]:    # the expired ones, forgotten
            sessions.pop(old, None)
        sid = secrets.token_urlsafe(32)
        sessions[sid] = _Session(given.strip(), secrets.token_urlsafe(32), now + SESSION_S)
        r = RedirectResponse("/", status_code=303)
        r.set_cookie(COOKIE, sid, max_age=int(SESSION_S), httponly=True, samesite="strict",
                     secure=settings.tls or settings.behind_proxy, path="/")
        return r

    @app.post("/logout", include_in_schema=False)
    def logout(request: Request, tok=Depends(need("read"))):
        sessions.pop(request.cookies.get(COOKIE), None)
        r = JSONResponse({"ok": True})
        r.delete_cookie(COOKIE, path="/")
        return r

    # -- the API
    @app.get("/api/v1/openapi.json", include_in_schema=False)
    def openapi(tok=Depends(need("read"))):
        return app.openapi()

    @app.get("/api/v1/status", summary="each rig: its workers, current item and run (operation, step/total)")
    def status(tok=Depends(need("read"))):
        return JSONResponse(_status(queue))

    @app.get("/api/v1/queue", summary="the pending and running items, in order")
    def items(rig: Annotated[list[str] | None, Query()] = None, tok=Depends(need("read"))):
        return JSONResponse([i.as_dict() for i in queue.items(rigs=rig or None)])

    @app.post("/api/v1/queue", status_code=201,
              summary="queue a campaign: its YAML (Content-Type: application/yaml) or JSON; "
                      "name, on_failure, retries, rig and set (KEY=VALUE, repeatable) as query parameters, "
                      "or a JSON envelope {campaign: {...}, name, on_failure, retries, rig, set, adaptive}")
    async def add(request: Request, name: str | None = None, on_failure: str = "stop", retries: int = 0,
                  rig: str | None = None, set: Annotated[list[str] | None, Query()] = None,
                  tok=Depends(need("queue"))):
        from lmee.config import parse_yaml
        from lmee.lab.cli import campaign_config, check_adaptive
        from lmee.lab.queue import item_rig

        if int(request.headers.get("content-length") or 0) > MAX_BODY:
            raise HTTPException(413, f"a campaign is at most {MAX_BODY} bytes")
        body = (await _body(request, MAX_BODY)).decode("utf-8", "replace")
        ctype = request.headers.get("content-type", "").split(";")[0].strip().lower()
        where = f"campaign sent by {tok.name}"
        adaptive, sets = None, list(set or [])
        if ctype == "application/json":
            try:
                data = json.loads(body)
            except ValueError as exc:
                raise InputError(f"{where}: not valid JSON ({exc})") from None
            if isinstance(data, dict) and isinstance(data.get("campaign"), dict):      # the envelope
                env = data
                data = env["campaign"]
                name, on_failure = env.get("name", name), env.get("on_failure", on_failure)
                retries, rig = env.get("retries", retries), env.get("rig", rig)
                sets += list(env.get("set") or [])
                adaptive = env.get("adaptive")
        elif ctype in YAML_TYPES:
            data = parse_yaml(body, where, "campaign config")
        else:
            raise HTTPException(415, "send the campaign as application/yaml or application/json")
        if rig is not None:
            if not isinstance(data, dict):
                raise InputError(f"{where}: a campaign is a mapping of keys")
            data = {**data, "rig": rig}
        config, overrides = await run_in_threadpool(campaign_config, data, where, sets, adaptive)
        check_adaptive(config, where)
        on_rig(tok, "queue", item_rig(config, settings.repo))
        iid = await run_in_threadpool(lambda: queue.add(config, f"api:{tok.name}", overrides, name=name,
                                                        on_failure=on_failure, retries=retries, asked_by=_who(tok)))
        return {"id": iid}

    @app.delete("/api/v1/queue/{item_id}", summary="remove a pending item")
    def remove(item_id: int, tok=Depends(need("queue"))):
        on_rig(tok, "queue", item_or_404(item_id).rig)
        try:
            queue.remove(item_id, asked_by=_who(tok))
        except InputError as exc:
            raise HTTPException(409, str(exc)) from None
        return {"ok": True}

    @app.post("/api/v1/queue/{item_id}/move", summary="move a pending item to a position (1 = next)")
    def move(item_id: int, to: int, tok=Depends(need("queue"))):
        on_rig(tok, "queue", item_or_404(item_id).rig)
        try:
            queue.move(item_id, to, asked_by=_who(tok))
        except InputError as exc:
            raise HTTPException(409, str(exc)) from None
        return {"ok": True}

    @app.post("/api/v1/queue/{item_id}/abort", summary="abort a running item, on whatever PC runs it")
    def abort(item_id: int, tok=Depends(need("operate"))):
        on_rig(tok, "operate", item_or_404(item_id).rig)
        try:
            keys = queue.control("abort", item_id, asked_by=_who(tok))
        except InputError as exc:
            raise HTTPException(409, str(exc)) from None
        return {"ok": True, "requests": keys, "workers_alive": _alive(queue)}

    @app.post("/api/v1/rigs/{rig}/{action}", summary="pause, resume or stop a rig's worker (rig * : every rig)")
    def rig_control(rig: str, action: str, tok=Depends(need("operate"))):
        if action not in ("pause", "resume", "stop"):
            raise HTTPException(404, f"{action}: not a rig action (pause, resume, stop)")
        if rig == "*" and tok.rigs is not None:
            raise HTTPException(403, f"token {tok.name!r} may operate only on rigs {', '.join(tok.rigs)}, not every rig")
        on_rig(tok, "operate", None if rig == "*" else rig)
        keys = queue.control(action, rigs=None if rig == "*" else [rig], asked_by=_who(tok))
        return {"ok": True, "requests": keys, "workers_alive": _alive(queue)}

    @app.get("/api/v1/history", summary="every ended attempt: outcome, who asked")
    def history(tok=Depends(need("read"))):
        return JSONResponse(queue.history())

    @app.get("/api/v1/requests", summary="the latest changes people asked for: who, when, what (newest first)")
    def requests(limit: int = 200, tok=Depends(need("read"))):
        return JSONResponse(queue.requests(limit))

    @app.get("/api/v1/runs", summary="the run catalogue's rows matching every q (KEY OP VALUE, as lmee runs list)")
    def runs(q: Annotated[list[str] | None, Query()] = None, since: str | None = None, until: str | None = None,
             tok=Depends(need("read"))):
        return JSONResponse(_runs(settings.catalog, q or [], since, until))

    @app.get("/api/v1/runs/{run_id}", summary="one run's catalogue rows (by run id or path)")
    def run(run_id: str, tok=Depends(need("read"))):
        from lmee.catalog import jsonable

        rows = _catalog(settings.catalog).show(run_id)
        if not rows:
            raise HTTPException(404, f"{run_id}: no such run in the catalogue")
        return [jsonable(r) for r in rows]

    @app.get("/api/v1/files/{path:path}", summary="a file under the --results roots (report, summary, figures, runs)")
    def files(path: str, tok=Depends(need("read"))):
        p = _under_roots(path, roots)
        if p is None:
            raise HTTPException(404, "not found")
        return FileResponse(p, media_type=_media_type(p))

    @app.get("/api/v1/events", summary="Server-Sent Events: status, queue and history, each when it changes")
    async def events(request: Request, tok=Depends(need("read"))):
        return StreamingResponse(hub.stream(request), media_type="text/event-stream",
                                 headers={"Cache-Control": "no-cache", "X-Accel-Buffering": "no"})

    # -- the dashboard
    def page(name: str, request: Request, tok, session, **ctx):
        return HTMLResponse(pages.get_template(name).render(
            token=tok, csrf=session.csrf if session else "", can=lambda scope, rig=None: tok.allows(scope, rig),
            scopes=SCOPES, nav=name, **ctx))

    def page_dep(request: Request):
        tok = need("read")(request)
        return tok, request.state.session

    @app.get("/", include_in_schema=False, response_class=HTMLResponse)
    def index(request: Request, who=Depends(page_dep)):
        return page("index.html", request, *who, status=_status(queue), items=queue.items())

    @app.get("/history", include_in_schema=False, response_class=HTMLResponse)
    def history_page(request: Request, who=Depends(page_dep)):
        return page("history.html", request, *who, history=list(reversed(queue.history())),
                    requests=queue.requests(100))

    @app.get("/runs", include_in_schema=False, response_class=HTMLResponse)
    def runs_page(request: Request, q: str = "", who=Depends(page_dep)):
        error, rows = None, []
        try:
            rows = _runs(settings.catalog, shlex.split(q), None, None)
        except ValueError as exc:                    # InputError among them: the catalogue's own words
            error = str(exc) if isinstance(exc, InputError) else f"filters {q!r}: {exc}"
        except HTTPException as exc:
            error = exc.detail
        for r in rows:
            r["review"] = _review_of(r.get("path"))
        return page("runs.html", request, *who, q=q, rows=rows, error=error)

    @app.get("/campaigns/{item_id}", include_in_schema=False, response_class=HTMLResponse)
    def campaign_page(request: Request, item_id: int, who=Depends(page_dep)):
        item = item_or_404(item_id)
        attempts = queue.history(item_id)
        report = next((a["report"] for a in reversed(attempts) if a["report"]), None)
        claims, summary = _claims_near(report)
        return page("campaign.html", request, *who, item=item, attempts=attempts, report=report, claims=claims,
                    summary=summary)

    @app.get("/fragments/{name}", include_in_schema=False, response_class=HTMLResponse)
    def fragment(request: Request, name: str, who=Depends(page_dep)):
        tok, session = who
        if name == "rigs":
            return page("_rigs.html", request, tok, session, status=_status(queue))
        if name == "queue":
            return page("_queue.html", request, tok, session, items=queue.items())
        if name == "history":
            return page("_history.html", request, tok, session, history=list(reversed(queue.history())),
                        requests=queue.requests(100))
        raise HTTPException(404, "no such fragment")

    app.state.queue, app.state.hub, app.state.sessions = queue, hub, sessions
    return app


# -- the event stream ------------------------------------------------------------------------
class _Hub:
    """One look at the queue every EVENT_POLL_S for every client: a change of the status, the
    queue or the history is sent to each client's stream as an event of that name."""

    def __init__(self, queue):
        self.queue, self.clients, self.closing = queue, set(), False
        self.last: dict[str, str] = {}           # name → what the last change was (its comparison key)
        self.sent: dict[str, str] = {}           # name → the last event sent, for a client that connects

    def snapshot(self) -> dict:
        st = _status(self.queue)
        return {"status": st, "queue": [i.as_dict() for i in self.queue.items()],
                "history": self.queue.history_mark() + [self.queue.requests(1)]}

    @staticmethod
    def _key(name: str, doc) -> str:
        if name == "status":                             # renewals alone are not a change people see
            doc = {**doc, "rigs": [{**r, "workers": [{k: v for k, v in w.items() if k != "renewed"}
                                                     for w in r["workers"]]} for r in doc["rigs"]]}
        return json.dumps(doc, sort_keys=True, default=str)

    async def watch(self) -> None:
        while not self.closing:
            try:
                snap = await run_in_threadpool(self.snapshot)
            except Exception as exc:                     # noqa: BLE001 - the database away: said, looked at again
                log.warning("lmee serve: cannot read the queue: %s", exc)
                await asyncio.sleep(1.0)
                continue
            for name, doc in snap.items():
                key = self._key(name, doc)
                if self.last.get(name) != key:
                    self.last[name] = key
                    self.publish(name, doc)
            await asyncio.sleep(EVENT_POLL_S)

    def publish(self, name: str, doc) -> None:
        msg = self.sent[name] = f"event: {name}\ndata: {json.dumps(doc, default=str)}\n\n"
        for q in list(self.clients):
            if q.full():                                 # a client that does not read: its oldest event dropped
                q.get_nowait()
            q.put_nowait(msg)

    async def stream(self, request):
        q: asyncio.Queue = asyncio.Queue(maxsize=64)
        self.clients.add(q)
        try:
            yield "retry: 1000\n\n"
            for name in ("status", "queue", "history"):     # where things stand, then each change
                if name in self.sent:
                    yield self.sent[name]
            while not self.closing:
                try:
                    yield await asyncio.wait_for(q.get(), HEARTBEAT_S)
                except asyncio.TimeoutError:
                    if await request.is_disconnected():
                        break
                    yield ": heartbeat\n\n"
        finally:
            self.clients.discard(q)


# -- helpers (pure, or reading one thing) ------------------------------------------------------
# (the API's documents are JSON already: JSONResponse, not FastAPI's encoder walking each value,
# five times slower on a history of 1 000 attempts)
def _version() -> str:
    from lmee import __version__
    return __version__


def _alive(queue) -> int:
    return len([w for w in queue.workers() if w["alive"]])


def _status(queue) -> dict:
    from lmee.lab.worker import status_of
    return status_of(queue)


async def _body(request, limit: int) -> bytes:
    out = bytearray()
    async for chunk in request.stream():
        out += chunk
        if len(out) > limit:
            raise HTTPException(413, f"the request body is over {limit} bytes")
    return bytes(out)


def _catalog(url: str | None):
    from lmee.catalog import Catalog

    try:
        return Catalog(url, create=False)
    except InputError as exc:
        raise HTTPException(404, f"no run catalogue: {exc}") from None


def _runs(url, filters, since, until) -> list[dict]:
    from lmee.catalog import jsonable, parse_filter

    parsed = [parse_filter(f) for f in filters]
    return [jsonable(r) for r in _catalog(url).query(parsed, since, until)]


def _under_roots(path: str, roots: list[Path]) -> Path | None:
    """``path`` (relative) under one of ``roots``, symlinks resolved; None if it leaves them,
    is absolute or is not a file."""
    rel = Path(path)
    if rel.is_absolute() or ".." in rel.parts or not path:
        return None
    for root in roots:
        try:
            p = (root / rel).resolve(strict=True)
        except (OSError, RuntimeError):
            continue
        if p.is_file() and p.is_relative_to(root):
            return p
    return None


def _files_link(path, roots: list[Path]) -> str | None:
    """The /api/v1/files link of a file under one of ``roots`` (None: it is not under them)."""
    if not path:
        return None
    from urllib.parse import quote

    p = Path(path)
    try:
        p = p.resolve()
    except OSError:
        return None
    for root in roots:
        if p.is_relative_to(root):
            return "/api/v1/files/" + quote(str(p.relative_to(root)))
    return None


def _media_type(p: Path) -> str:
    return {".html": "text/html; charset=utf-8", ".md": "text/markdown; charset=utf-8",
            ".csv": "text/csv; charset=utf-8", ".json": "application/json", ".png": "image/png",
            ".svg": "image/svg+xml", ".pdf": "application/pdf", ".mcap": "application/octet-stream",
            ".txt": "text/plain; charset=utf-8", ".log": "text/plain; charset=utf-8"}.get(p.suffix.lower(),
                                                                                          "application/octet-stream")


def _review_of(run_path: str | None) -> str | None:
    """The workflow's review file of a run (``…/review/RUN.mcap`` beside ``…/runs/``), if made."""
    if not run_path:
        return None
    p = Path(run_path)
    r = p.parent.parent / "review" / (p.name.split(".")[0] + ".mcap")
    return str(r) if r.is_file() else None


def _claims_near(report: str | None) -> tuple[list[dict], str | None]:
    """The paper's claims judged (claims.json beside a campaign's report) and its summary.md."""
    if not report:
        return [], None
    d = Path(report).parent
    try:
        claims = json.loads((d / "claims.json").read_text()).get("claims", [])
    except (OSError, ValueError):
        claims = []
    summary = d / "summary.md"
    return claims, (str(summary) if summary.is_file() else None)


def _when(t) -> str:
    if t is None:
        return ""
    if isinstance(t, (int, float)):
        return time.strftime("%Y-%m-%d %H:%M:%S", time.localtime(t))
    return str(t).replace("T", " ")[:19]
