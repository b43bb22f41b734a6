"""charsim: SUMO roundabout co-simulation with online character inference.

The top-level package imports nothing heavy (no libsumo, no torch) so that the
character maths and the IIN stay usable on recorded data without SUMO.
"""

from __future__ import annotations

import logging

__version__ = "0.1.0"

logging.getLogger(__name__).addHandler(logging.NullHandler())
