"""One root seed derives every random stream (numpy, SUMO, torch).

Each consumer asks for a named stream, so adding a new consumer never shifts the
numbers another one sees.
"""

from __future__ import annotations

import zlib

import numpy as np


def stream(seed: int, name: str) -> np.random.Generator:
    """Independent numpy Generator for consumer ``name`` under root ``seed``."""
    return np.random.default_rng(np.random.SeedSequence([int(seed), zlib.crc32(name.encode())]))


def sumo_seed(seed: int) -> int:
    """SUMO's ``--seed`` for root ``seed`` (a 31-bit int)."""
    return int(np.random.SeedSequence([int(seed), 0x5A0]).generate_state(1)[0] % (2**31 - 1))


def torch_seed(seed: int) -> int:
    """Seed for ``torch.manual_seed`` under root ``seed``."""
    return int(np.random.SeedSequence([int(seed), 0x70C]).generate_state(1)[0])
