"""Python client of the charsim service (``charsim serve``).

    from charsim.client import Client

    with Client("http://127.0.0.1:8000") as c:
        c.create("default", overrides={"sim.steps": 600, "sim.seed": 1})
        c.step(100)                                 # lockstep: 100 simulation steps
        for v in c.vehicles():
            if v["estimate"]:
                seen[v["id"]] = (v["kind"], v["estimate"]["c_mu"])  # every observed vehicle
        for frame in c.stream(limit=50):            # the next 50 frames
            ...
    # leaving the block deletes the sessions this client created

HTTP goes through urllib3 (a keep-alive connection pool; about half the client CPU of
httpx per request, which a lockstep loop pays every step), the stream through the
``websockets`` sync client. Errors from the service raise :class:`ServiceError` with its
status, message and field; a service that cannot be reached raises urllib3's ``HTTPError``
(``MaxRetryError`` naming the cause: no retries are made).
"""

from __future__ import annotations

import json
import time
from collections.abc import Iterator
from typing import Any
from urllib.parse import quote, urlsplit, urlunsplit

import orjson
import urllib3

from charsim.errors import CharsimError


class ServiceError(CharsimError):
    """The service answered with an error (``status``, ``field`` as it named them)."""

    def __init__(self, status: int, message: str, field: str | None = None) -> None:
        super().__init__(f"{status}: {message}")
        self.status = status
        self.message = message
        self.field = field


class Client:
    """A connection to one charsim service.

    Args:
        url: the service's base URL, e.g. ``http://127.0.0.1:8000``.
        token: its bearer token, if it has one.
        timeout: per-request timeout [s] (a long lockstep ``step`` may need more).

    Session methods act on the session last created (or ``session=`` an id).
    """

    def __init__(self, url: str, token: str | None = None, timeout: float = 600.0) -> None:
        self.url = url.rstrip("/")
        self.token = token
        self._headers = {"Authorization": f"Bearer {token}"} if token else {}
        self._json_headers = {**self._headers, "Content-Type": "application/json"}
        self._http = urllib3.PoolManager(num_pools=2, maxsize=4, retries=False,
                                         timeout=urllib3.Timeout(connect=30.0, read=timeout))
        self.session: str | None = None
        self._created: list[str] = []

    # ------------------------------------------------------------------ plumbing
    def _call(self, method: str, path: str, body: Any = None) -> Any:
        if body is None:
            r = self._http.request(method, self.url + path, headers=self._headers)
        else:
            r = self._http.request(method, self.url + path, body=json.dumps(body).encode(),
                                   headers=self._json_headers)
        if r.status >= 400:
            try:
                err = json.loads(r.data)
                raise ServiceError(r.status, str(err.get("error")), err.get("field"))
            except (ValueError, AttributeError):
                raise ServiceError(r.status, r.data.decode("utf-8", "replace")) from None
        return json.loads(r.data)

    def _sid(self, session: str | None) -> str:
        sid = session or self.session
        if sid is None:
            raise ValueError("no session: call create() first or pass session=")
        return sid

    def health(self) -> dict[str, Any]:
        return self._call("GET", "/v1/health")

    # ------------------------------------------------------------------ sessions
    def create(self, scenario: str | dict[str, Any] = "default",
               overrides: dict[str, Any] | None = None, mode: str = "lockstep",
               realtime_factor: float = 1.0, wait: bool = True, timeout: float = 300.0,
               attach: dict[str, Any] | None = None) -> dict[str, Any]:
        """Start a session and make it the current one; with ``wait`` until it is ready.
        ``attach`` (``{"port": 8873, "host": ..., "order": 2, ...}``): join that SUMO instead
        of running a scenario.

        Raises:
            ServiceError: 422 for a bad scenario field, 503 when every slot is in use; a
                session that fails while starting raises with its reason.
        """
        body: dict[str, Any] = {"scenario": scenario, "overrides": overrides or {}, "mode": mode,
                                "realtime_factor": realtime_factor}
        if attach is not None:
            body["attach"] = attach
        s = self._call("POST", "/v1/sessions", body)
        self.session = s["id"]
        self._created.append(s["id"])
        if wait:
            s = self.wait(lambda st: st["state"] != "starting", timeout=timeout)
            if s["state"] == "failed":
                raise ServiceError(409, f"session {s['id']} failed: {s['error']}")
        return s

    def state(self, session: str | None = None) -> dict[str, Any]:
        return self._call("GET", f"/v1/sessions/{self._sid(session)}")

    def sessions(self) -> list[dict[str, Any]]:
        return self._call("GET", "/v1/sessions")

    def wait(self, until: Any, session: str | None = None, timeout: float = 300.0,
             poll: float = 0.1) -> dict[str, Any]:
        """Poll the session's state until ``until(state)`` holds (or ``timeout`` [s])."""
        end = time.monotonic() + timeout
        while True:
            s = self.state(session)
            if until(s) or s["state"] in ("failed", "closed"):
                return s
            if time.monotonic() > end:
                raise TimeoutError(f"session {s['id']} still {s['state']} after {timeout} s")
            time.sleep(poll)

    def step(self, n: int = 1, session: str | None = None) -> dict[str, Any]:
        """Lockstep: run ``n`` steps; returns ``{"step", "time", "frame"}``."""
        return self._call("POST", f"/v1/sessions/{self._sid(session)}/step", {"steps": int(n)})

    def run(self, session: str | None = None) -> dict[str, Any]:
        """Realtime: let the session advance on its own."""
        return self._call("POST", f"/v1/sessions/{self._sid(session)}/run")

    def pause(self, session: str | None = None) -> dict[str, Any]:
        return self._call("POST", f"/v1/sessions/{self._sid(session)}/pause")

    def vehicles(self, session: str | None = None) -> list[dict[str, Any]]:
        """Every vehicle in the network now (true and inferred characters)."""
        return self._call("GET", f"/v1/sessions/{self._sid(session)}/vehicles")["vehicles"]

    def network(self, session: str | None = None) -> dict[str, Any]:
        return self._call("GET", f"/v1/sessions/{self._sid(session)}/network")

    def delete(self, session: str | None = None) -> dict[str, Any]:
        """Stop a session and finalise its run directory."""
        sid = self._sid(session)
        out = self._call("DELETE", f"/v1/sessions/{sid}")
        if sid in self._created:
            self._created.remove(sid)
        if self.session == sid:
            self.session = None
        return out

    def _ws_url(self, path: str, **query: Any) -> str:
        parts = urlsplit(self.url)
        scheme = "wss" if parts.scheme == "https" else "ws"
        q = "&".join(f"{k}={quote(str(v))}" for k, v in query.items() if v is not None)
        return urlunsplit((scheme, parts.netloc, parts.path + path, q, ""))

    def _ws_headers(self) -> dict[str, str] | None:
        return {"Authorization": f"Bearer {self.token}"} if self.token else None

    def stream(self, every: int = 1, limit: int | None = None, session: str | None = None,
               max_queue: int | None = 16, include_end: bool = False) -> Iterator[dict[str, Any]]:
        """Frames of the session as they come (until it ends, or ``limit`` frames).

        Raises :class:`ServiceError` (404, 422) when the service refuses the stream: an
        unknown session, or ``every`` outside 1..100000.

        ``max_queue``: frames buffered client-side before the socket stops reading (a slow
        reader of a realtime session then loses frames, counted in ``dropped``).
        """
        from websockets.sync.client import connect

        url = self._ws_url(f"/v1/sessions/{self._sid(session)}/stream", every=every)
        n = 0
        with _ws_connect(connect, url, additional_headers=self._ws_headers(), max_size=None,
                         max_queue=max_queue, open_timeout=30) as ws:
            for text in ws:
                fr = json.loads(text)
                if fr.get("end"):
                    if fr.get("field"):  # the request was refused: no such session, bad every
                        raise ServiceError(404 if fr["field"] == "id" else 422, str(fr["error"]),
                                           fr["field"])
                    if include_end:
                        yield fr
                    return
                yield fr
                n += 1
                if limit is not None and n >= limit:
                    return

    # ------------------------------------------------------------------ inference
    def infer(self, trajectories: list[dict[str, Any]] | dict[str, Any], model: str = "lstm",
              every_step: bool = False) -> list[dict[str, Any]]:
        """Estimates of whole trajectories: ``[{"id", "pairs": [[o..., a...], ...]}]`` (or
        ``{id: pairs}``); pairs in the layout of :mod:`charsim.spaces`."""
        if isinstance(trajectories, dict):
            trajectories = [{"id": str(k), "pairs": _rows(v)} for k, v in trajectories.items()]
        else:
            trajectories = [{**t, "pairs": _rows(t["pairs"])} for t in trajectories]
        body = {"trajectories": trajectories, "model": model, "every_step": every_step}
        return self._call("POST", "/v1/infer", body)["estimates"]

    def infer_stream(self, model: str = "lstm", precision: str = "float32") -> InferStream:
        """An online inference connection: ``s.push(step, rows)`` -> estimates of those ids
        (``precision``: ``float32`` or ``bfloat16``, the IIN's matrix products)."""
        return InferStream(self._ws_url("/v1/infer/stream", model=model, precision=precision),
                           self._ws_headers())

    # ------------------------------------------------------------------ lifecycle
    def close(self, delete: bool = True) -> None:
        """Delete the sessions this client created (unless ``delete=False``: they keep
        running on the server) and close the connection."""
        for sid in list(self._created) if delete else []:
            try:
                self.delete(sid)
            except (ServiceError, urllib3.exceptions.HTTPError):
                pass
        self._http.clear()

    def __enter__(self) -> Client:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class InferStream:
    """One ``WS /v1/infer/stream`` connection (one online IIN state per vehicle id)."""

    def __init__(self, url: str, headers: dict[str, str] | None) -> None:
        from websockets.sync.client import connect

        self._conn = _ws_connect(connect, url, additional_headers=headers, max_size=None,
                                 open_timeout=30)
        self._ws = self._conn.__enter__()

    def push(self, step: int, rows: list[dict[str, Any]], done: list[str] | None = None) -> list[dict[str, Any]]:
        """Send one step's ``[{"id", "o": [...], "a": [...]}]``; returns their estimates."""
        from websockets.exceptions import ConnectionClosed

        body = _dumps({"step": int(step), "rows": [
            {**r, "o": _floats(r["o"]), "a": _floats(r["a"])} for r in rows], "done": done or []})
        try:
            self._ws.send(body)
        except ConnectionClosed:  # a refused stream (a bad model or precision): the frame
            pass                  # the server sent before closing says why, read below
        msg = json.loads(self._ws.recv())
        if "error" in msg:
            raise ServiceError(422, msg["error"], msg.get("field"))
        return msg["estimates"]

    def close(self) -> None:
        self._conn.__exit__(None, None, None)

    def __enter__(self) -> InferStream:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def _ws_connect(connect: Any, url: str, **kw: Any) -> Any:
    """``websockets`` connect; a refused handshake (401: a missing or wrong token) is the
    :class:`ServiceError` the HTTP calls raise."""
    from websockets.exceptions import InvalidStatus

    try:
        return connect(url, **kw)
    except InvalidStatus as exc:
        status = exc.response.status_code
        try:
            msg = json.loads(exc.response.body or b"{}").get("error") or str(exc)
        except (ValueError, AttributeError):
            msg = str(exc)
        raise ServiceError(status, msg) from None


def _dumps(obj: Any) -> str:
    """JSON text of a message: orjson's (about 5x json's on 100 rows), or json's where the
    two would differ: a NaN or infinity (orjson writes null, and the service would answer
    "a valid number" instead of "a finite number"; a null of the message's own, such as a
    ``decision``, takes this way too) and what orjson does not encode (an integer past 64
    bits; a NumPy scalar, which json refuses too)."""
    try:
        body = orjson.dumps(obj)
    except TypeError:
        return json.dumps(obj)
    return json.dumps(obj) if b"null" in body else body.decode()


def _floats(v: Any) -> list[float]:
    return [float(x) for x in (v.tolist() if hasattr(v, "tolist") else v)]


def _rows(v: Any) -> list[list[float]]:
    return v.tolist() if hasattr(v, "tolist") else [list(map(float, r)) for r in v]
