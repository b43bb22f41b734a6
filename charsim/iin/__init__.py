"""Instant Inference Network (paper section 3): models, training, offline and online inference.

SUMO-free: works on arrays and recorded trajectories only.
"""

from charsim.iin.model import IINNet, IINSpec, load_iin, save_iin, shipped_iin_path
from charsim.iin.online import Estimate, OnlineIIN

__all__ = ["Estimate", "IINNet", "IINSpec", "OnlineIIN", "load_iin", "save_iin", "shipped_iin_path"]
