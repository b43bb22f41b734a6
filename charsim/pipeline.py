"""The scenario pipeline: a :class:`~charsim.session.Session` with the hooks its config asks for.

The session is the bare run loop (world + controller + records); what watches it is
composed here, above both, so the loop never imports inference:

    session = build_session(cfg)       # + live inference when cfg.inference.enabled
    live = session.hooks.get("inference")
"""

from __future__ import annotations

from charsim.config import ScenarioConfig
from charsim.controllers import Controller
from charsim.iin.live import LiveInference
from charsim.session import Session


def build_session(cfg: ScenarioConfig, controller: Controller | None = None,
                  record: bool = True, inference: LiveInference | None = None) -> Session:
    """A session for ``cfg``: its controller (or ``controller``) and, when
    ``cfg.inference.enabled`` (or given ``inference``), the observer + online IIN hook
    under the name ``"inference"``.

    Raises:
        ConfigError: the IIN model cannot be loaded or does not fit the scenario.
    """
    session = Session(cfg, controller=controller, record=record)
    if inference is None and cfg.inference.enabled:
        try:
            inference = LiveInference.from_config(cfg, centre=session.world.centre, record=record)
        except BaseException:
            session.close()
            raise
    if inference is not None:
        session.add_hook(inference, "inference")
    return session
