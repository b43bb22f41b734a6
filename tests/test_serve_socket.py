"""The service's listening socket: accepted connections send without Nagle's delay."""

from __future__ import annotations

import asyncio
import socket

import pytest

from charsim.cli.serve import listen_socket


def _nodelay_of_an_accepted_connection(sock: socket.socket, loop_factory=None) -> int:  # noqa: ANN001
    """TCP_NODELAY of the transport an event loop makes for a connection (asyncio's own,
    or uvloop's: the one uvicorn picks when it is installed, as charsim's dependencies do)."""

    async def main() -> int:
        loop = asyncio.get_running_loop()
        got: asyncio.Future[int] = loop.create_future()

        class Probe(asyncio.Protocol):
            def connection_made(self, transport: asyncio.BaseTransport) -> None:
                s = transport.get_extra_info("socket")
                got.set_result(s.getsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY))
                transport.close()

        server = await loop.create_server(Probe, sock=sock)
        _, writer = await asyncio.open_connection(*sock.getsockname()[:2])
        try:
            return await asyncio.wait_for(got, 10)
        finally:
            writer.close()
            server.close()
            await server.wait_closed()

    with asyncio.Runner(loop_factory=loop_factory) as runner:
        return runner.run(main())


@pytest.mark.parametrize("loop", ["asyncio", "uvloop"])
def test_accepted_connections_get_tcp_nodelay(loop: str) -> None:
    # Without IPPROTO_TCP on the listening socket asyncio leaves Nagle on, and every
    # keep-alive response waited ~40 ms for the client's delayed ACK.
    factory = None
    if loop == "uvloop":
        import uvloop  # a dependency (uvicorn[standard]) on Linux

        factory = uvloop.new_event_loop
    sock = listen_socket("127.0.0.1", 0)
    sock.listen()
    assert sock.proto == socket.IPPROTO_TCP
    assert _nodelay_of_an_accepted_connection(sock, factory) != 0


def test_a_plain_socket_would_not_get_it() -> None:
    # the cause, shown: the same server on a socket made with proto 0
    sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    sock.bind(("127.0.0.1", 0))
    sock.listen()
    assert _nodelay_of_an_accepted_connection(sock) == 0


def test_a_busy_port_raises_oserror_and_closes_the_socket() -> None:
    taken = listen_socket("127.0.0.1", 0)
    taken.listen()
    port = taken.getsockname()[1]
    try:
        with pytest.raises(OSError):
            listen_socket("127.0.0.1", port)
    finally:
        taken.close()
