"""Several TraCI commands in one message: one socket round trip instead of one per call.

The TraCI protocol carries a list of commands in each message, and SUMO answers them in
order, each with its status and, for a ``get``, its result (a failed command answers its
error status alone; SUMO skips its bytes and goes on with the next). traci's Python client
sends one command per message, so a world that asks for 44 vehicles' side neighbours
waits for 44 round trips; :class:`TraciBatch` packs them into one. The values are those
of the single calls (they are the same commands, read by traci's own parsers).

libsumo has no socket: there the world calls its functions directly.

    batch = TraciBatch(conn)
    batch.get(conn.vehicle, tc.VAR_NEIGHBORS, "veh0", "B", 2)
    batch.set(conn.vehicle, tc.VAR_SPEED, "veh0", "d", 12.0)
    values = batch.send()   # [((("veh3", 8.1),)), None]
"""

from __future__ import annotations

import struct
from typing import Any

__all__ = ["TraciBatch"]


class TraciBatch:
    """Queue TraCI ``get``/``set`` commands, then :meth:`send` them as one message.

    Args:
        conn: a traci ``Connection`` (its ``_sendExact`` is the one place a message goes
            out, guarded by charsim against a lost SUMO).
    """

    def __init__(self, conn: Any) -> None:
        self._conn = conn
        self._parts: list[bytes] = []
        # per command: (the domain whose parsers read a get's result, its variable, its
        # object) or None for a set
        self._reads: list[tuple[Any, int, str] | None] = []

    def __len__(self) -> int:
        return len(self._reads)

    def _add(self, cmd_id: int, var_id: int, obj_id: str, fmt: str, values: tuple) -> None:
        packed = self._conn._pack(fmt, *values)  # traci's own typed encoding
        obj = obj_id.encode("utf8")
        length = 1 + 1 + 1 + 4 + len(obj) + len(packed)  # as traci's _sendCmd frames it
        head = (struct.pack("!BB", length, cmd_id) if length <= 255
                else struct.pack("!BiB", 0, length + 4, cmd_id))
        self._parts.append(head + struct.pack("!Bi", var_id, len(obj)) + obj + packed)

    def get(self, domain: Any, var_id: int, obj_id: str = "", fmt: str = "", *values: Any) -> None:
        """Queue ``domain``'s get of variable ``var_id`` of ``obj_id`` (with parameters)."""
        self._add(domain._cmdGetID, var_id, obj_id, fmt, values)
        self._reads.append((domain, var_id, obj_id))

    def set(self, domain: Any, var_id: int, obj_id: str, fmt: str = "", *values: Any) -> None:
        """Queue ``domain``'s set of variable ``var_id`` of ``obj_id`` to ``values``."""
        self._add(domain._cmdSetID, var_id, obj_id, fmt, values)
        self._reads.append(None)

    def send(self, missing_ok: bool = False) -> list[Any]:
        """Send the queued commands as one message; their values in order (``None`` for a
        set). Empties the batch.

        Args:
            missing_ok: a command SUMO refused (a vehicle another client just removed)
                gives ``None`` in its place instead of raising.

        Raises:
            traci.exceptions.TraCIException: the first command SUMO refused (a vehicle that
                is not known...), after every command of the message was answered (unless
                ``missing_ok``).
        """
        from traci import connection as tconn  # its exception classes: what a single call raises
        from traci.domain import _parse

        reads, parts = self._reads, self._parts
        self._reads, self._parts = [], []
        if not reads:
            return []
        conn = self._conn
        with conn._lock:
            conn._string = b"".join(parts)
            conn._queue = []  # the answers are read here: traci's loop expects statuses only
            answer = conn._sendExact()
        out: list[Any] = []
        error: Exception | None = None
        for read in reads:
            _, cmd, status = answer.read("!BBB")
            text = answer.readString()
            if status or text:
                if error is None:
                    error = tconn.TraCIException(text, cmd, tconn._RESULTS.get(status, "Error"))
                out.append(None)
                continue
            if read is None:
                out.append(None)
                continue
            domain, var_id, obj_id = read
            answer.readLength()
            response, ret_var = answer.read("!BB")
            ret_obj = answer.readString()
            if response - domain._cmdGetID != 16 or ret_var != var_id or ret_obj != obj_id:
                raise tconn.FatalTraCIError(f"Received answer {response},{ret_var},{ret_obj} "
                                            f"for command {domain._cmdGetID},{var_id},{obj_id}.")
            out.append(_parse(domain._retValFunc, var_id, answer))
        if error is not None and not missing_ok:
            raise error
        return out
