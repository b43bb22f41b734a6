"""Array namespaces: the character maths is written once and evaluated with numpy or torch.

:data:`NP` evaluates with numpy/scipy; :func:`torch_ops` returns the torch namespace
(differentiable), built lazily so that importing :mod:`charsim.character` never imports torch.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
from numpy.typing import NDArray
from scipy import special as sp

__all__ = ["NP", "FloatArray", "NumpyOps", "TorchOps", "torch_ops", "torch_params"]

FloatArray = NDArray[np.float64]


class NumpyOps:
    """numpy/scipy implementations of the few primitives the maths needs."""

    log = staticmethod(np.log)
    exp = staticmethod(np.exp)
    sqrt = staticmethod(np.sqrt)
    log1p = staticmethod(np.log1p)
    expm1 = staticmethod(np.expm1)
    square = staticmethod(np.square)
    floor = staticmethod(np.floor)
    where = staticmethod(np.where)
    log_ndtr = staticmethod(sp.log_ndtr)
    lgamma = staticmethod(sp.gammaln)
    digamma = staticmethod(sp.digamma)
    xlogy = staticmethod(sp.xlogy)

    @staticmethod
    def clip(x: Any, lo: float, hi: float) -> Any:
        return np.clip(x, lo, hi)

    @staticmethod
    def maximum0(x: Any) -> Any:
        return np.maximum(x, 0.0)

    @staticmethod
    def zeros_like(x: Any) -> Any:
        return np.zeros_like(x)

    @staticmethod
    def full_like(x: Any, v: float) -> Any:
        return np.full_like(x, v)

    @staticmethod
    def arange_like(x: Any, n: int) -> Any:
        return np.arange(n, dtype=float)

    @staticmethod
    def max_value(x: Any) -> float:
        return float(np.max(x)) if np.size(x) else 0.0

    @staticmethod
    def sum_last(x: Any) -> Any:
        return np.sum(x, axis=-1)

    @staticmethod
    def expand_last(x: Any) -> Any:
        return x[..., None]


class TorchOps:
    """torch implementations; gradients flow through every primitive used."""

    def __init__(self) -> None:
        import torch  # lazy: keep `import charsim.character` light

        self.t = torch
        self.log = torch.log
        self.exp = torch.exp
        self.sqrt = torch.sqrt
        self.log1p = torch.log1p
        self.expm1 = torch.expm1
        self.square = torch.square
        self.floor = torch.floor
        self.where = torch.where
        self.log_ndtr = torch.special.log_ndtr
        self.lgamma = torch.lgamma
        self.digamma = torch.digamma
        self.xlogy = torch.special.xlogy

    def clip(self, x: Any, lo: float, hi: float) -> Any:
        return self.t.clamp(
            x, min=None if lo == -math.inf else lo, max=None if hi == math.inf else hi
        )

    def maximum0(self, x: Any) -> Any:
        return self.t.clamp(x, min=0.0)

    def zeros_like(self, x: Any) -> Any:
        return self.t.zeros_like(x)

    def full_like(self, x: Any, v: float) -> Any:
        return self.t.full_like(x, v)

    def arange_like(self, x: Any, n: int) -> Any:
        return self.t.arange(n, dtype=x.dtype, device=x.device)

    def max_value(self, x: Any) -> float:
        return float(x.detach().max()) if x.numel() else 0.0

    def sum_last(self, x: Any) -> Any:
        return x.sum(dim=-1)

    def expand_last(self, x: Any) -> Any:
        return x.unsqueeze(-1)


NP = NumpyOps()
_TORCH: TorchOps | None = None


def torch_ops() -> TorchOps:
    global _TORCH
    if _TORCH is None:
        _TORCH = TorchOps()
    return _TORCH


def torch_params(*xs: Any) -> list[Any]:
    """Broadcast tensors (or numbers) to one shape and a common floating dtype."""
    torch = torch_ops().t
    ts = [x if isinstance(x, torch.Tensor) else torch.as_tensor(x) for x in xs]
    dtype = torch.promote_types(torch.float32, ts[0].dtype)
    for t in ts[1:]:
        dtype = torch.promote_types(dtype, t.dtype)
    ts = [t.to(dtype) for t in ts]
    return list(torch.broadcast_tensors(*ts))
