"""``charsim serve``: the co-simulation service (HTTP + WebSocket sessions, live web view)."""

from __future__ import annotations

import ipaddress
import math
import os
import socket
import warnings
from pathlib import Path

import typer
from charsim.cli.common import console, errors_to_exit, interrupt_code

LOOPBACK_NAMES = ("localhost", "localhost.localdomain", "ip6-localhost")
LOG_LEVELS = ("critical", "error", "warning", "info", "debug", "trace")
SEND_BUFFER = 1 << 18  # [bytes] kernel send buffer of every connection


def is_loopback(host: str) -> bool:
    """True if ``host`` only ever means this machine (127.0.0.0/8, ::1, localhost)."""
    if host.lower() in LOOPBACK_NAMES:
        return True
    try:
        return ipaddress.ip_address(host.strip("[]")).is_loopback
    except ValueError:
        return False


def listen_socket(host: str, port: int) -> socket.socket:
    """The service's bound (not yet listening) TCP socket.

    Created with ``IPPROTO_TCP`` explicitly: asyncio sets ``TCP_NODELAY`` only on sockets
    whose ``proto`` says TCP, and accepted sockets inherit it from this one. With proto 0,
    every keep-alive HTTP response (headers and body written apart) waited ~40 ms for the
    client's delayed ACK (Nagle's algorithm): 44 ms per request instead of ~3 ms.

    Raises:
        OSError: the address cannot be bound.
    """
    sock = socket.socket(socket.AF_INET6 if ":" in host else socket.AF_INET, socket.SOCK_STREAM,
                         socket.IPPROTO_TCP)
    try:
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        # A fixed send buffer (accepted connections inherit it) instead of Linux's autotuning
        # to megabytes: a stalled stream subscriber then fills its bounded queue within
        # about a hundred frames and the service drops (and counts) the stale ones.
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, SEND_BUFFER)
        sock.bind((host.strip("[]"), port))
    except OSError:
        sock.close()
        raise
    return sock


# The library's defaults (charsim.service.manager.SLOW_SUBSCRIBER_S and KEEP_ENDED), written
# out so that `charsim --help` does not import the service; a test holds them equal.
STREAM_TIMEOUT_S = 30.0
KEEP_ENDED = 100


def register(app: typer.Typer) -> None:
    @app.command("serve")
    @errors_to_exit
    def serve(
        host: str = typer.Option("127.0.0.1", "--host", help="Address to bind; a non-loopback one needs a token."),
        port: int = typer.Option(8000, "--port", help="TCP port (0 = a free one)."),
        max_sessions: int | None = typer.Option(None, "--max-sessions", help="Sessions at once [default: the CPU count]."),
        token: str | None = typer.Option(None, "--token", envvar="CHARSIM_TOKEN", show_envvar=True,
                                         help="Bearer token every request must carry [default: env CHARSIM_TOKEN]."),
        runs_dir: Path = typer.Option(Path("runs/service"), "--runs-dir", help="Parent of the sessions' run directories."),
        backend: str = typer.Option("process", "--backend", help="process (a spawned worker per session) or ray (a Ray actor per session)."),
        address: str | None = typer.Option(None, "--address", help="Ray cluster address for --backend ray [default: a local instance]."),
        stream_timeout: float = typer.Option(STREAM_TIMEOUT_S, "--stream-timeout", help="[s] How long a lockstep session waits for a stream client that reads nothing; then that client is dropped."),
        keep_ended: int = typer.Option(KEEP_ENDED, "--keep-ended", help="Closed and failed sessions still listed; the longest ended beyond these are forgotten (their run directories stay)."),
        allow_cosim: bool = typer.Option(False, "--allow-cosim", help="On a non-loopback --host, take co-simulation sessions (sim.num_clients > 1: their SUMO waits for TraCI clients on every interface, without auth) and attached ones (the server joins the SUMO at the host and port a client names). Always on for a loopback host."),
        log_level: str = typer.Option("warning", "--log-level", help="uvicorn log level (debug, info, warning, error)."),
    ) -> None:
        """Serve scenario sessions over HTTP + WebSocket, with a live web view.

        Each session runs in its own worker process (or Ray actor); every vehicle's live
        character estimate streams on WS /v1/sessions/{id}/stream. Ctrl-C closes every
        session and finalises its run directory.
        """
        from charsim.errors import ConfigError

        if not 0 <= port <= 65535:
            raise ConfigError(f"--port {port}; need 0..65535")
        if max_sessions is not None and max_sessions < 1:
            raise ConfigError(f"--max-sessions {max_sessions}; need >= 1")
        if backend not in ("process", "ray"):
            raise ConfigError(f"--backend {backend!r}; valid: process, ray")
        if not (math.isfinite(stream_timeout) and stream_timeout > 0):
            raise ConfigError(f"--stream-timeout {stream_timeout:g}; need a number of seconds > 0")
        if keep_ended < 0:
            raise ConfigError(f"--keep-ended {keep_ended}; need a number of sessions >= 0")
        if log_level not in LOG_LEVELS:
            raise ConfigError(f"--log-level {log_level!r}; valid: {', '.join(LOG_LEVELS)}")
        if address is not None and backend != "ray":
            raise ConfigError("--address is for --backend ray")
        if runs_dir.exists() and not runs_dir.is_dir():
            raise ConfigError(f"--runs-dir '{runs_dir}' is a file; need a directory (created "
                              "if missing)")
        try:  # here, not in the app's startup: a failure there is uvicorn's traceback
            runs_dir.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise ConfigError(f"--runs-dir '{runs_dir}': cannot create it: "
                              f"{exc.strerror or exc}") from None
        if not os.access(runs_dir, os.W_OK):
            raise ConfigError(f"--runs-dir '{runs_dir}' is not writable")
        if token is not None and not token.strip():
            token = None
        if not is_loopback(host) and token is None:
            raise ConfigError(f"--host {host} is reachable from other machines: give a token "
                              "(--token or env CHARSIM_TOKEN), or bind 127.0.0.1")
        if backend == "ray":
            try:
                import ray  # noqa: F401
            except ImportError:
                raise ConfigError("--backend ray needs Ray: pip install 'charsim\\[ray]'") from None
        import uvicorn

        from charsim.service.app import ServiceSettings, create_app
        from charsim.service.manager import default_max_sessions
        from charsim.service.server import SessionServer

        settings = ServiceSettings(token=token, max_sessions=max_sessions or default_max_sessions(),
                                   runs_dir=str(runs_dir), backend=backend, address=address,
                                   stream_timeout=stream_timeout, keep_ended=keep_ended,
                                   allow_cosim=allow_cosim or is_loopback(host))
        app_ = create_app(settings)
        try:
            sock = listen_socket(host, port)
        except OSError as exc:
            raise ConfigError(f"cannot bind {host}:{port}: {exc.strerror}") from None
        bound = sock.getsockname()[1]
        shown = "127.0.0.1" if host in ("0.0.0.0", "::") else host
        base = f"http://{'[' + shown + ']' if ':' in shown else shown}:{bound}"
        q = "?token=<token>" if token else ""
        console.print(f"charsim service on [bold]{base}[/] ({settings.max_sessions} session slots, "
                      f"backend {backend}, runs in {runs_dir})", highlight=False)
        console.print(f"  web view: {base}/{q}", highlight=False)
        console.print(f"  API docs: {base}/docs", highlight=False)
        console.print("  Ctrl-C stops the service and finalises every session", highlight=False)
        # No permessage-deflate: successive frames compress to almost nothing against each
        # other, so a stalled subscriber would hide megabytes of stale frames in the kernel's
        # socket buffer instead of having them dropped (and counted) by the service; and
        # compressing every frame for every subscriber costs the server CPU.
        # uvicorn's legacy `websockets` protocol, kept on purpose: its sends wait for the
        # socket (a stalled subscriber's frames pile up in the service, where realtime
        # sessions drop and count them; tests/test_service.py). Its deprecation warning
        # would greet every start; the switch to `websockets-sansio` needs that re-measured.
        warnings.filterwarnings("ignore", message="The `websockets` implementation is deprecated")
        config = uvicorn.Config(app_, log_level=log_level, ws="websockets",
                                ws_per_message_deflate=False, timeout_graceful_shutdown=5,
                                lifespan="on")
        server = SessionServer(config, app_.state.manager)
        # the API process's own numeric work (the inference endpoints) is small batches
        # per message: one BLAS thread, as in the session workers (Session(threads=1))
        from threadpoolctl import threadpool_limits

        threadpool_limits(limits=1)
        try:
            server.run(sockets=[sock])
        except KeyboardInterrupt:  # uvicorn re-raises the Ctrl-C it handled, after shutdown
            left = app_.state.manager.unfinalised
            if left:
                console.print(f"stopped: every session closed; not finalised (their records so "
                              f"far stay in chunks): {', '.join(left)} under '{runs_dir}'")
            else:
                console.print("stopped: every session closed and its run directory finalised")
            raise typer.Exit(code=interrupt_code()) from None

    _ = serve
