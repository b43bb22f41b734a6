"""The FastAPI app of ``charsim serve``: sessions, streams, inference and the web view.

    app = create_app(ServiceSettings(token="s3cret", max_sessions=4))
    uvicorn.run(app, host="127.0.0.1", port=8000)

Everything under ``/v1`` is JSON (pydantic models in :mod:`charsim.service.models`,
OpenAPI at ``/openapi.json``, docs at ``/docs``). Errors are ``{"error", "field"}`` with a
4xx code; bad input never gives a 5xx. This module never imports libsumo: sessions run in
workers (:mod:`charsim.service.worker`).
"""

from __future__ import annotations

import asyncio
import hmac
import json
import logging
import math
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager
from dataclasses import dataclass
from importlib.resources import files
from pathlib import Path
from typing import Any

import orjson
from fastapi import FastAPI, Query, Request, WebSocket, WebSocketDisconnect
from fastapi.exceptions import RequestValidationError
from fastapi.responses import HTMLResponse, JSONResponse, Response
from pydantic import ValidationError
from starlette.exceptions import HTTPException as StarletteHTTPException
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from charsim import __version__, spaces
from charsim.service import models as m
from charsim.service.manager import (
    KEEP_ENDED,
    SLOW_SUBSCRIBER_S,
    ServiceError,
    SessionManager,
    default_max_sessions,
)

log = logging.getLogger(__name__)

MAX_BODY = 1 << 20  # [bytes] request bodies over 1 MiB -> 413
MAX_WS_MESSAGE = 1 << 20  # [bytes]
MAX_EVERY = 100_000  # [steps] the longest stride of a stream (?every=)
# Fields a remote client may not set: they name files on the server.
SERVER_PATHS = ("net", "vtypes", "control.model")
SHIPPED_IINS = ("lstm", "ff")
# charsim.iin.kernel.PRECISIONS, spelt out: that module's package loads torch, which the
# loop must not wait for (StreamInference loads it in an executor)
INFER_PRECISIONS = ("float32", "bfloat16")


@dataclass(frozen=True)
class ServiceSettings:
    """Settings of one server.

    Attributes:
        token: the bearer token every request needs (``None``: no auth, loopback only).
        max_sessions: sessions at once (each holds a worker and a CPU).
        runs_dir: parent of the sessions' run directories.
        backend: ``process`` or ``ray``; ``address``: the Ray cluster for ``ray``.
        stream_timeout: how long a lockstep session waits for room at a stream client
            that reads nothing before it drops that client [s].
        allow_cosim: take sessions with ``sim.num_clients`` > 1 (their SUMO listens for
            TraCI clients on every interface, without auth; SUMO has no bind address) and
            attached sessions (the server joins any host and port a client names).
        keep_ended: closed and failed sessions still listed (the longest ended beyond
            these are forgotten; their run directories stay).
    """

    token: str | None = None
    max_sessions: int = default_max_sessions()
    runs_dir: str = "runs/service"
    backend: str = "process"
    address: str | None = None
    stream_timeout: float = SLOW_SUBSCRIBER_S
    allow_cosim: bool = True
    keep_ended: int = KEEP_ENDED


# ---------------------------------------------------------------------- scenario resolution
def _field_of(loc: tuple[Any, ...] | list[Any]) -> str:
    return ".".join(str(p) for p in loc)


def _at(tree: Any, key: str) -> Any:
    """``tree[a][b]`` for ``key`` = ``"a.b"``; None where the path is missing or not a dict."""
    for part in key.split("."):
        tree = tree.get(part) if isinstance(tree, dict) else None
    return tree


def resolve_scenario(body: m.SessionCreate, allow_cosim: bool = True) -> dict[str, Any]:
    """The validated scenario (plain dict) of a create request.

    Args:
        allow_cosim: accept ``sim.num_clients`` > 1 (SUMO's TraCI port then waits for
            other clients on every interface, without auth).

    Raises:
        ServiceError: 422 naming the field (``scenario.<path>`` or ``overrides.<key>``).
    """
    from charsim.config import ScenarioConfig, example_scenarios, read_yaml_mapping

    if isinstance(body.scenario, str):
        shipped = example_scenarios()
        if body.scenario not in shipped:
            raise ServiceError(422, f"scenario {body.scenario!r} is not a shipped scenario; "
                                    f"shipped: {', '.join(sorted(shipped))} (or give one inline)",
                               field="scenario")
        data = read_yaml_mapping(shipped[body.scenario], what="scenario")
        where = "scenario"
    else:
        data = dict(body.scenario)
        where = "scenario"
    try:
        base = ScenarioConfig.model_validate(data)
    except ValidationError as exc:
        raise _config_error(exc, where) from None
    for key in SERVER_PATHS:
        if _at(data, key) is not None:
            raise ServiceError(422, f"{where}.{key}: the service runs shipped networks and models "
                                    "only; files on the server cannot be chosen", field=f"{where}.{key}")
    merged = base.model_dump(mode="json")
    fixed = {key: _at(merged, key) for key in SERVER_PATHS}
    for key, value in body.overrides.items():
        parts = key.split(".")
        if key in SERVER_PATHS:
            raise ServiceError(422, f"overrides.{key}: the service runs shipped networks and "
                                    "models only; files on the server cannot be chosen",
                               field=f"overrides.{key}")
        node = merged
        for depth, part in enumerate(parts[:-1]):
            child = node.get(part) if isinstance(node, dict) else None
            if not isinstance(child, dict):
                raise ServiceError(422, f"overrides.{key}: unknown config section "
                                        f"{'.'.join(parts[:depth + 1])!r}", field=f"overrides.{key}")
            node = child
        if parts[-1] not in node:
            raise ServiceError(422, f"overrides.{key}: unknown field {parts[-1]!r}",
                               field=f"overrides.{key}")
        node[parts[-1]] = value
    def origin(key: str) -> str:  # where the request set it, as every other field is named
        given = next((k for k in body.overrides if key == k or key.startswith(k + ".")), None)
        return f"overrides.{given}" if given else f"{where}.{key}"

    for path, was in fixed.items():  # also when a whole section was overridden
        if _at(merged, path) != was:
            raise ServiceError(422, f"{origin(path)}: sets {path}; the service runs shipped "
                                    "networks and models only; files on the server cannot be "
                                    "chosen", field=origin(path))

    def shown(key: str) -> str:  # the field, and the key of the request that set it
        o = origin(key)
        return o if o.endswith("." + key) else f"{o}: {key}"

    model = _at(merged, "inference.model")
    if model is not None:
        if model not in SHIPPED_IINS:
            raise ServiceError(422, f"{shown('inference.model')}={model!r}: the service runs the "
                                    f"shipped IINs only; valid: {', '.join(SHIPPED_IINS)}",
                               field=origin("inference.model"))
        from charsim.iin.model import shipped_iin_path

        merged["inference"]["model"] = str(shipped_iin_path(model))
    if _at(merged, "sim.gui") is True:
        raise ServiceError(422, f"{shown('sim.gui')}=true: the service runs headless",
                           field=origin("sim.gui"))
    try:
        cfg = ScenarioConfig.model_validate(merged)
    except ValidationError as exc:
        raise _config_error(exc, "overrides" if body.overrides else where) from None
    from charsim.controllers import CONTROLLERS

    if cfg.control.controller not in CONTROLLERS:
        raise ServiceError(422, f"{shown('control.controller')}={cfg.control.controller!r}: "
                                f"unknown controller; valid: {', '.join(CONTROLLERS.names())}",
                           field=origin("control.controller"))
    if cfg.inference.enabled and cfg.inference.window is not None and \
            _shipped_readout(model or "lstm") == "last":
        raise ServiceError(422, f"{shown('inference.window')}={cfg.inference.window}: the "
                                f"{model or 'lstm'} IIN reads its estimate from its latest "
                                "output, not an average; leave inference.window unset (a "
                                "window is for inference.model 'ff')",
                           field=origin("inference.window"))
    if cfg.sim.num_clients > 1 and not allow_cosim:
        raise ServiceError(422, f"{shown('sim.num_clients')}={cfg.sim.num_clients}: this server "
                                "takes no co-simulation sessions (SUMO would wait for TraCI "
                                "clients on every interface, without auth); start it with "
                                "--allow-cosim to allow them", field=origin("sim.num_clients"))
    return cfg.model_dump(mode="json")


ATTACH_NAME = "attach"
"""The ``scenario`` of an attached session."""


def resolve_attach(body: m.SessionCreate, allow_cosim: bool = True) -> dict[str, Any]:
    """The worker's description of an attach request: ``{"name", "sim", "attach"}``, where
    ``attach`` holds :func:`charsim.pipeline.attach_session`'s arguments.

    Raises:
        ServiceError: 422 naming ``attach`` (or ``scenario`` / ``overrides``, which an
            attached session does not take).
    """
    a = body.attach
    assert a is not None
    if body.overrides or body.scenario != "default":
        field = "overrides" if body.overrides else "scenario"
        raise ServiceError(422, f"{field}: an attached session runs the scenario of the SUMO it "
                                "joins; give attach alone (attach.model picks the IIN)",
                           field=field)
    if not allow_cosim:
        raise ServiceError(422, "attach: this server makes no TraCI connections for its clients "
                                "(it would join any host and port a client names); start it "
                                "with --allow-cosim to allow them", field="attach")
    from charsim.iin.model import shipped_iin_path

    steps = a.steps if a.steps is not None else 2**31 - 1
    return {"name": ATTACH_NAME, "sim": {"seed": 0, "steps": steps},
            "attach": {"host": a.host, "port": a.port, "order": a.order, "steps": a.steps,
                       "client_timeout": a.client_timeout, "model": str(shipped_iin_path(a.model))}}


def _shipped_readout(name: str) -> str | None:
    """The readout of a shipped IIN (``last``: no ``inference.window``), from its card."""
    from charsim.iin.model import shipped_iin_path

    card = json.loads((shipped_iin_path(name).parent / "card.json").read_text())  # type: ignore[arg-type]
    return card.get("train_config", {}).get("readout")


def _config_error(exc: ValidationError, where: str) -> ServiceError:
    err = exc.errors()[0]
    loc = _field_of(err["loc"])
    field = f"{where}.{loc}" if loc else where
    if err["type"] == "extra_forbidden":
        return ServiceError(422, f"{field}: unknown field", field=field)
    msg = err["msg"].removeprefix("Value error, ")
    value = err.get("input")
    shown = "" if isinstance(value, dict) else f"={value!r}"
    return ServiceError(422, f"{field}{shown}: {msg}", field=field)


# ---------------------------------------------------------------------- ASGI middleware
def _json_bytes(status: int, error: str, field: str | None = None) -> bytes:
    return json.dumps({"error": error, "field": field}).encode()


class LimitsAndAuth:
    """Pure ASGI middleware: bearer-token auth (HTTP and WebSocket) and the body limit.

    The token is compared in constant time (:func:`hmac.compare_digest`). HTML pages and
    WebSockets also take it as ``?token=`` (a browser cannot set headers on those); the
    schema, the docs page and static assets carry no data and need none.
    """

    PUBLIC = ("/openapi.json", "/docs", "/docs/oauth2-redirect", "/redoc", "/favicon.ico")

    def __init__(self, app: ASGIApp, token: str | None, max_body: int = MAX_BODY) -> None:
        self.app = app
        self.token = token.encode() if token else None
        self.max_body = max_body

    def _authorised(self, scope: Scope, allow_query: bool) -> bool:
        if self.token is None:
            return True
        got: bytes | None = None
        for k, v in scope.get("headers", []):
            if k == b"authorization" and v[:7].lower() == b"bearer ":
                got = v[7:].strip()
        if got is None and allow_query:
            from urllib.parse import parse_qs

            q = parse_qs(scope.get("query_string", b"").decode("latin-1"))
            if q.get("token"):
                got = q["token"][0].encode()
        return got is not None and hmac.compare_digest(got, self.token)

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        kind = scope["type"]
        if kind == "websocket":
            if not self._authorised(scope, allow_query=True):
                await receive()  # websocket.connect
                if "websocket.http.response" in scope.get("extensions", {}):
                    await send({"type": "websocket.http.response.start", "status": 401,
                                "headers": [(b"content-type", b"application/json")]})
                    await send({"type": "websocket.http.response.body",
                                "body": _json_bytes(401, "missing or wrong token")})
                else:
                    await send({"type": "websocket.close", "code": 1008})
                return
            await self.app(scope, receive, send)
            return
        if kind != "http":
            await self.app(scope, receive, send)
            return
        path = scope["path"]
        page = scope["method"] == "GET" and not path.startswith("/v1/")
        if path not in self.PUBLIC and not path.startswith("/static/") \
                and not self._authorised(scope, allow_query=page):
            await _respond(send, 401, "missing or wrong token: send 'Authorization: Bearer <token>'",
                           headers=[(b"www-authenticate", b"Bearer")])
            return
        for k, v in scope.get("headers", []):
            if k == b"content-length":
                try:
                    too_big = int(v) > self.max_body
                except ValueError:
                    too_big = False
                if too_big:
                    await _respond(send, 413, f"request body over {self.max_body} bytes")
                    return
        # Read the body up to the limit (chunked uploads have no length), then replay it.
        chunks: list[bytes] = []
        size = 0
        more = True
        while more:
            msg = await receive()
            if msg["type"] == "http.disconnect":
                return
            body = msg.get("body", b"")
            size += len(body)
            if size > self.max_body:
                await _respond(send, 413, f"request body over {self.max_body} bytes")
                return
            chunks.append(body)
            more = msg.get("more_body", False)
        await self.app(scope, _replay(b"".join(chunks), receive), send)


def _replay(data: bytes, receive: Receive) -> Receive:
    """An ASGI ``receive`` that gives the body already read (in one message), then the
    connection's own messages (``http.disconnect``)."""
    sent = False

    async def replay() -> Message:
        nonlocal sent
        if not sent:
            sent = True
            return {"type": "http.request", "body": data, "more_body": False}
        return await receive()

    return replay


def _plain_steps(content_type: bytes | None, body: bytes) -> int | None:
    """``steps`` of a step request in its plain form (no body, or ``{"steps": <int>}`` as
    JSON within 1..MAX_STEPS_PER_REQUEST); None for anything else (FastAPI answers those)."""
    if not body.strip():
        return 1
    if content_type is None or not content_type.lower().startswith(b"application/json"):
        return None
    try:
        obj = orjson.loads(body)
    except orjson.JSONDecodeError:
        return None
    if not isinstance(obj, dict) or set(obj) - {"steps"}:
        return None
    n = obj.get("steps", 1)
    if type(n) is not int or not 1 <= n <= m.MAX_STEPS_PER_REQUEST:
        return None
    return n


class LockstepFastPath:
    """Pure ASGI: ``POST /v1/sessions/{id}/step`` in its plain form, answered without
    FastAPI's routing, dependency solving and validation: 0.42 ms (median) from this
    middleware to the route's first line on the 2-core VM, per request.

    The reply is the worker's :class:`~charsim.service.models.StepOut` text as it is, the
    same bytes as the FastAPI route's. Anything else, a bad body and an unknown session
    included, goes on to FastAPI (its route and its errors), with the body replayed.
    """

    def __init__(self, app: ASGIApp, manager: SessionManager) -> None:
        self.app = app
        self.manager = manager

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        path = scope.get("path", "")
        if scope["type"] != "http" or scope["method"] != "POST" or not path.endswith("/step") \
                or not path.startswith("/v1/sessions/"):
            await self.app(scope, receive, send)
            return
        h = self.manager.sessions.get(path[len("/v1/sessions/"):-len("/step")])
        chunks: list[bytes] = []
        while True:
            msg = await receive()
            if msg["type"] == "http.disconnect":
                return
            chunks.append(msg.get("body", b""))
            if not msg.get("more_body", False):
                break
        data = b"".join(chunks)
        ctype = next((v for k, v in scope.get("headers", []) if k == b"content-type"), None)
        n = _plain_steps(ctype, data) if h is not None else None
        if n is None:
            await self.app(scope, _replay(data, receive), send)
            return
        try:
            body = (await h.request("step", n)).encode()
        except ServiceError as exc:
            await _respond(send, exc.status, str(exc), exc.field)
            return
        await send({"type": "http.response.start", "status": 200,
                    "headers": [(b"content-type", b"application/json"),
                                (b"content-length", str(len(body)).encode())]})
        await send({"type": "http.response.body", "body": body})


async def _respond(send: Send, status: int, error: str, field: str | None = None,
                   headers: list[tuple[bytes, bytes]] | None = None) -> None:
    body = _json_bytes(status, error, field)
    await send({"type": "http.response.start", "status": status,
                "headers": [(b"content-type", b"application/json"),
                            (b"content-length", str(len(body)).encode()), *(headers or [])]})
    await send({"type": "http.response.body", "body": body})


# ---------------------------------------------------------------------- the app
ERRORS = {c: {"model": m.ErrorOut} for c in (401, 404, 409, 413, 422, 503)}


def create_app(settings: ServiceSettings | None = None) -> FastAPI:
    """Build the service app (its sessions start with the app's lifespan)."""
    settings = settings or ServiceSettings()
    manager = SessionManager(settings.max_sessions, settings.runs_dir, settings.backend,
                             settings.address, settings.stream_timeout, settings.keep_ended)

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        await manager.startup()
        try:
            yield
        finally:
            await manager.shutdown()

    app = FastAPI(title="charsim", version=__version__, lifespan=lifespan,
                  description="SUMO co-simulation sessions streaming every vehicle's live "
                  "character estimate; inference as a service.", responses=ERRORS)
    app.state.manager = manager
    app.state.settings = settings

    # ------------------------------------------------------------------ errors
    @app.exception_handler(ServiceError)
    async def _service_error(_: Request, exc: ServiceError) -> JSONResponse:
        return JSONResponse({"error": str(exc), "field": exc.field}, status_code=exc.status)

    @app.exception_handler(RequestValidationError)
    async def _validation_error(_: Request, exc: RequestValidationError) -> JSONResponse:
        err = exc.errors()[0] if exc.errors() else {"loc": (), "msg": "invalid request"}
        # pydantic names the member of a union it tried ("scenario.str"): not a field
        loc = [p for p in err.get("loc", ()) if p != "body" and not (
            isinstance(p, str) and ("[" in p or p in ("str", "int", "float", "bool", "dict")))]
        field = _field_of(loc) or None
        kind = err.get("type")
        if kind == "json_invalid":
            return JSONResponse({"error": "request body is not valid JSON", "field": None},
                                status_code=422)
        if kind == "missing" and not loc:
            return JSONResponse({"error": "the request needs a JSON body (an object; {} for the "
                                          "defaults)", "field": None}, status_code=422)
        if kind == "extra_forbidden":
            msg = f"{field}: unknown field"
        elif kind == "finite_number" or (kind and "input" in err and isinstance(
                err["input"], float) and not math.isfinite(err["input"])):
            msg = f"{field}={err['input']!r}: need a finite number"
        else:
            msg = f"{field}: {err.get('msg')}" if field else str(err.get("msg"))
        return JSONResponse({"error": msg, "field": field}, status_code=422)

    @app.exception_handler(StarletteHTTPException)
    async def _http_error(_: Request, exc: StarletteHTTPException) -> JSONResponse:
        detail = exc.detail if isinstance(exc.detail, str) else json.dumps(exc.detail)
        if exc.status_code == 404 and detail == "Not Found":
            detail = "no such resource"
        return JSONResponse({"error": detail, "field": None}, status_code=exc.status_code,
                            headers=getattr(exc, "headers", None))

    @app.exception_handler(ValueError)
    async def _value_error(_: Request, exc: ValueError) -> JSONResponse:
        text = str(exc)
        field = text.split(":", 1)[0] if ":" in text and " " not in text.split(":", 1)[0] else None
        return JSONResponse({"error": text, "field": field}, status_code=422)

    @app.exception_handler(Exception)
    async def _internal(_: Request, exc: Exception) -> JSONResponse:  # pragma: no cover
        log.exception("internal error")
        return JSONResponse({"error": f"internal error: {type(exc).__name__}", "field": None},
                            status_code=500)

    # ------------------------------------------------------------------ health and sessions
    @app.get("/v1/health", response_model=m.HealthOut, tags=["service"])
    async def health() -> dict[str, Any]:
        """Liveness: version and sessions holding a slot."""
        return {"status": "ok", "version": __version__, "sessions": manager.active,
                "max_sessions": manager.max_sessions}

    @app.post("/v1/sessions", status_code=201, response_model=m.SessionOut, tags=["sessions"])
    async def create_session(body: m.SessionCreate) -> dict[str, Any]:
        """Start a session (state ``starting`` until its worker has SUMO running)."""
        cfg = (resolve_attach(body, allow_cosim=settings.allow_cosim) if body.attach is not None
               else resolve_scenario(body, allow_cosim=settings.allow_cosim))
        h = await manager.create(cfg, body.mode, body.realtime_factor)
        return h.describe()

    @app.get("/v1/sessions", response_model=list[m.SessionOut], tags=["sessions"])
    async def list_sessions() -> list[dict[str, Any]]:
        return [h.describe() for h in manager.sessions.values()]

    @app.get("/v1/sessions/{sid}", response_model=m.SessionOut, tags=["sessions"])
    async def get_session(sid: str) -> dict[str, Any]:
        return manager.get(sid).describe()

    @app.post("/v1/sessions/{sid}/step", response_model=m.StepOut, tags=["sessions"])
    async def step_session(sid: str, body: m.StepRequest | None = None) -> Any:
        """Lockstep: run ``steps`` simulation steps; answers with the last frame."""
        h = manager.get(sid)
        # the worker's reply is the StepOut's JSON text already (one frame of every vehicle):
        # sent as it is, not validated and encoded again per request
        text = await h.request("step", (body or m.StepRequest()).steps)
        return Response(text, media_type="application/json")

    @app.post("/v1/sessions/{sid}/run", response_model=m.SessionOut, tags=["sessions"])
    async def run_session(sid: str) -> dict[str, Any]:
        """Realtime: advance on its own at ``realtime_factor`` x wall clock."""
        h = manager.get(sid)
        h._set_status(await h.request("run"))
        return h.describe()

    @app.post("/v1/sessions/{sid}/pause", response_model=m.SessionOut, tags=["sessions"])
    async def pause_session(sid: str) -> dict[str, Any]:
        h = manager.get(sid)
        h._set_status(await h.request("pause"))
        return h.describe()

    @app.get("/v1/sessions/{sid}/vehicles", response_model=m.VehiclesOut, tags=["sessions"])
    async def session_vehicles(sid: str) -> Any:
        """Every vehicle in the network now, with true and inferred characters."""
        return await manager.get(sid).request("vehicles")

    @app.get("/v1/sessions/{sid}/network", response_model=m.NetworkOut, tags=["sessions"])
    async def session_network(sid: str) -> Any:
        """The lanes of the session's network (shapes from its .net.xml) [m]."""
        return await manager.get(sid).request("network")

    @app.delete("/v1/sessions/{sid}", response_model=m.SessionOut, tags=["sessions"])
    async def delete_session(sid: str) -> dict[str, Any]:
        """Stop the session, finalise its run directory, free its slot."""
        return (await manager.delete(sid)).describe()

    @app.websocket("/v1/sessions/{sid}/stream")
    async def stream(ws: WebSocket, sid: str, every: str = Query("1")) -> None:
        """One JSON frame per step (or every ``every``-th); a final ``{"end": true}``."""
        h = manager.sessions.get(sid)
        await ws.accept()
        # checked here, not by FastAPI: a refused handshake is a bare HTTP 403 that names
        # nothing; after the accept the client reads why, as for an unknown session
        try:
            n = int(every)
        except ValueError:  # "x", "2.5", "²" (a digit to str.isdigit, not to int)
            n = 0
        error = (f"no session {sid!r}" if h is None else
                 None if 1 <= n <= MAX_EVERY else
                 f"every={every!r}: need a whole number of steps from 1 to {MAX_EVERY}")
        if error is not None:
            await ws.send_json({"end": True, "state": "closed" if h is None else h.state,
                                "error": error, "field": "id" if h is None else "every"})
            await ws.close(code=1008)
            return
        sub = h.subscribe(n)
        sub.task = asyncio.current_task()
        gone = asyncio.ensure_future(_until_disconnect(ws))

        def hang_up(_: asyncio.Future) -> None:  # the client left: wake the loop below
            h.unsubscribe(sub)  # closed and emptied: no frame is queued for it any more
            sub.queue.put_nowait(None)

        # one await per frame (not a task and a wait() per frame); the watcher above
        # ends the loop with None
        gone.add_done_callback(hang_up)
        try:
            while True:
                item = await sub.queue.get()
                if item is None:
                    break
                if not isinstance(item, str):
                    await ws.send_text(h.end_frame())
                    await ws.close()
                    break
                await ws.send_text(h.encode(sub, item))
        except (WebSocketDisconnect, RuntimeError, OSError):
            pass
        except asyncio.CancelledError:
            if not sub.closed:  # the server's own cancellation: let it go on
                raise
            # dropped (its client read nothing): the connection is cut at once (a close
            # handshake would wait on the full socket for uvicorn's close timeout)
            task = asyncio.current_task()
            if task is not None:
                task.uncancel()
            _abort_connection(ws)
        finally:
            gone.cancel()
            h.unsubscribe(sub)

    # ------------------------------------------------------------------ inference
    @app.post("/v1/infer", response_model=m.InferOut, tags=["inference"])
    def infer(body: m.InferRequest) -> dict[str, Any]:
        """Character estimates of whole trajectories (what ``charsim infer`` computes)."""
        from charsim.service.inference import infer_trajectories

        est = infer_trajectories(body.model, [t.model_dump() for t in body.trajectories],
                                 every_step=body.every_step)
        return {"model": body.model, "obs_names": list(spaces.OBS_NAMES),
                "action_names": list(spaces.ACTION_NAMES), "estimates": est}

    @app.websocket("/v1/infer/stream")
    async def infer_stream(ws: WebSocket, model: str = Query("lstm"),
                           precision: str = Query("float32")) -> None:
        """Push ``{"step", "rows": [{"id", "o", "a"}]}``; each answer has those ids' estimates.

        ``precision``: the online IIN's matrix products, ``float32`` or ``bfloat16`` (as a
        scenario's ``inference.precision``)."""
        from charsim.service.inference import StreamInference

        await ws.accept()
        if model not in SHIPPED_IINS:
            await ws.send_json({"error": f"model {model!r}; valid: {', '.join(SHIPPED_IINS)}",
                                "field": "model"})
            await ws.close(code=1008)
            return
        if precision not in INFER_PRECISIONS:
            await ws.send_json({"error": f"precision {precision!r}; valid: "
                                         f"{', '.join(INFER_PRECISIONS)}", "field": "precision"})
            await ws.close(code=1008)
            return
        state = await asyncio.get_running_loop().run_in_executor(None, StreamInference, model,
                                                                 precision)
        try:
            while True:
                frame = await ws.receive()
                if frame["type"] == "websocket.disconnect":
                    break
                text = frame.get("text")
                if text is None:
                    await ws.send_json({"error": "a binary frame: send each message as JSON in "
                                                 "a text frame", "field": None})
                    continue
                if len(text) > MAX_WS_MESSAGE:
                    await ws.send_json({"error": f"message over {MAX_WS_MESSAGE} bytes",
                                        "field": None})
                    continue
                try:
                    msg = m.InferStreamIn.model_validate_json(text)
                    est = state.update(msg.step, msg.rows, msg.done)
                except ValidationError as exc:
                    err = exc.errors()[0]
                    field = _field_of(err["loc"]) or None
                    await ws.send_json({"error": f"{field}: {err['msg']}" if field else err["msg"],
                                        "field": field})
                    continue
                except ValueError as exc:
                    await ws.send_json({"error": str(exc), "field": str(exc).split(":", 1)[0]})
                    continue
                # orjson: ~10x json.dumps on 100 estimates (0.7 ms a message)
                await ws.send_text(orjson.dumps({"step": msg.step, "estimates": est}).decode())
        except (WebSocketDisconnect, RuntimeError):
            pass

    # ------------------------------------------------------------------ web view
    static = files("charsim.service") / "static"

    @app.get("/", response_class=HTMLResponse, include_in_schema=False)
    async def index() -> HTMLResponse:
        return HTMLResponse((static / "index.html").read_text(encoding="utf-8"))

    @app.get("/sessions/{sid}/view", response_class=HTMLResponse, include_in_schema=False)
    async def view(sid: str) -> HTMLResponse:
        manager.get(sid)
        return HTMLResponse((static / "view.html").read_text(encoding="utf-8"))

    @app.get("/static/{name}", include_in_schema=False)
    async def asset(name: str) -> Response:
        types = {".js": "text/javascript", ".css": "text/css"}
        suffix = Path(name).suffix
        if "/" in name or suffix not in types or not (static / name).is_file():
            raise ServiceError(404, f"no asset {name!r}")
        return Response((static / name).read_text(encoding="utf-8"), media_type=types[suffix])

    app.add_middleware(LockstepFastPath, manager=manager)
    app.add_middleware(LimitsAndAuth, token=settings.token)  # the outer one: runs first
    return app


def _abort_connection(ws: WebSocket) -> None:
    """Cut a WebSocket's TCP connection without a close handshake.

    ASGI has no way to say it: the transport is the server's. uvicorn's protocol object
    holds it, and ``send`` reaches it through Starlette's wrappers (closures) as a bound
    method of that object; it is looked for there, a few links deep. Under another server,
    or if it is not found, nothing is done (the server's own close timeout applies).
    """
    seen: set[int] = set()
    todo: list[tuple[Any, int]] = [(ws._send, 0)]  # noqa: SLF001
    while todo:
        obj, depth = todo.pop()
        if id(obj) in seen or depth > 6:
            continue
        seen.add(id(obj))
        transport = getattr(obj, "transport", None)
        if callable(getattr(transport, "abort", None)) and hasattr(transport, "get_extra_info"):
            transport.abort()  # asyncio's or uvloop's (not an asyncio.Transport subclass)
            return
        owner = getattr(obj, "__self__", None)
        if owner is not None:
            todo.append((owner, depth + 1))
        for cell in getattr(obj, "__closure__", None) or ():
            try:
                todo.append((cell.cell_contents, depth + 1))
            except ValueError:  # an empty cell
                continue


async def _until_disconnect(ws: WebSocket) -> None:
    """Return once the client closes (frames it sends on a stream are ignored)."""
    while True:
        msg = await ws.receive()
        if msg["type"] == "websocket.disconnect":
            return
