"""The co-simulation service behind ``charsim serve``: HTTP + WebSocket sessions.

- :mod:`charsim.service.app`: the FastAPI app (auth, limits, routes, web view);
- :mod:`charsim.service.manager`: sessions, their workers and stream fan-out;
- :mod:`charsim.service.worker`: the worker owning one Session (the only module here that
  touches the simulation);
- :mod:`charsim.service.inference`: the IIN on pairs sent by clients;
- :mod:`charsim.service.models`: the wire (pydantic models).

The client is :class:`charsim.client.Client`.
"""
