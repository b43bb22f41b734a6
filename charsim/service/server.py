"""The HTTP server of ``charsim serve``: uvicorn's, ending the sessions first at shutdown.

On Ctrl-C or SIGTERM uvicorn alone closes every open connection (WebSockets with code
1012) and only then runs the app's lifespan shutdown, which closes the sessions: a stream
subscriber never got the final ``{"end": true, "state"}`` frame the API promises. Here the
sessions are closed first, while the sockets are still open, and each stream gets its end
frame before uvicorn closes what is left.
"""

from __future__ import annotations

import socket

import uvicorn

from charsim.service.manager import SessionManager

__all__ = ["SessionServer"]

END_FRAMES_S = 2.0
"""[s] The longest the shutdown waits for the streams to send their end frames."""


class SessionServer(uvicorn.Server):
    """A uvicorn server that closes ``manager``'s sessions before its connections."""

    def __init__(self, config: uvicorn.Config, manager: SessionManager) -> None:
        super().__init__(config)
        self.manager = manager

    async def shutdown(self, sockets: list[socket.socket] | None = None) -> None:
        for server in self.servers:  # no new connections (uvicorn's shutdown does it again)
            server.close()
        await self.manager.shutdown()  # each session's subscribers get their end frame
        await self.manager.streams_ended(END_FRAMES_S)
        await super().shutdown(sockets)
