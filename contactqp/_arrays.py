"""The few array operations the batched Contact QP (`contactqp.batched`) uses, in a numpy
and a torch flavour with one interface (`array_ops` picks one from the inputs), and the row
selection helpers over its dicts of per-row arrays (`take_rows`, `cat_rows`)."""

from __future__ import annotations

from typing import Any

import numpy as np


class NumpyOps:
    """The few array operations used here, numpy flavour (torch twin below)."""

    linalg = np.linalg
    where = staticmethod(np.where)
    minimum = staticmethod(np.minimum)
    maximum = staticmethod(np.maximum)
    sqrt = staticmethod(np.sqrt)
    isfinite = staticmethod(np.isfinite)
    stack = staticmethod(np.stack)
    device = None

    def asarray(self, x: Any) -> np.ndarray:
        return np.asarray(x, dtype=np.float64)

    def asbool(self, x: Any) -> np.ndarray:
        return np.asarray(x, dtype=bool)

    def zeros(self, shape: Any, dtype: Any = np.float64) -> np.ndarray:
        return np.zeros(shape, dtype=dtype)

    def full(self, shape: Any, value: float) -> np.ndarray:
        return np.full(shape, value, dtype=np.float64)

    def nonzero(self, mask: np.ndarray) -> np.ndarray:
        return np.flatnonzero(mask)

    def arange(self, n: int) -> np.ndarray:
        return np.arange(n)

    def col(self, x: np.ndarray) -> np.ndarray:
        return np.ascontiguousarray(x)

    def argsort_small_ints(self, x: np.ndarray) -> np.ndarray:
        return np.argsort(x.astype(np.int8), kind="stable")

    def bincount(self, x: np.ndarray, n: int) -> list:
        return np.bincount(x.astype(np.int64), minlength=n).tolist()

    def cat(self, xs: list) -> np.ndarray:
        return np.concatenate(xs, -1)

    def int8(self, x: np.ndarray) -> np.ndarray:
        return x.astype(np.int8)

    def long(self, x: np.ndarray) -> np.ndarray:
        return x.astype(np.int64)

    def amin(self, x: np.ndarray) -> np.ndarray:
        return x.min(-1)


class TorchOps:
    def __init__(self, torch: Any, device: Any) -> None:
        self.t, self.device = torch, device
        self.linalg = torch.linalg
        self.minimum, self.maximum = torch.minimum, torch.maximum
        self.sqrt, self.isfinite, self.stack = torch.sqrt, torch.isfinite, torch.stack

    def asarray(self, x: Any) -> Any:
        return self.t.as_tensor(x, dtype=self.t.float64, device=self.device)

    def where(self, cond: Any, a: Any, b: Any) -> Any:
        if isinstance(a, float) and isinstance(b, float):  # keep float64 (torch: float32)
            a = self.t.tensor(a, dtype=self.t.float64, device=self.device)
        return self.t.where(cond, a, b)

    def asbool(self, x: Any) -> Any:
        return self.t.as_tensor(x, dtype=self.t.bool, device=self.device)

    def zeros(self, shape: Any, dtype: Any = None) -> Any:
        return self.t.zeros(shape, dtype=dtype or self.t.float64, device=self.device)

    def full(self, shape: Any, value: float) -> Any:
        shape = (shape,) if isinstance(shape, int) else shape
        return self.t.full(shape, value, dtype=self.t.float64, device=self.device)

    def nonzero(self, mask: Any) -> Any:
        return self.t.nonzero(mask).squeeze(1)

    def arange(self, n: int) -> Any:
        return self.t.arange(n, device=self.device)

    def col(self, x: Any) -> Any:
        return x.contiguous()

    def argsort_small_ints(self, x: Any) -> Any:
        return self.t.argsort(x.to(self.t.int8), stable=True)

    def bincount(self, x: Any, n: int) -> list:
        return self.t.bincount(x.to(self.t.int64), minlength=n).tolist()

    def cat(self, xs: list) -> Any:
        return self.t.cat(xs, -1)

    def int8(self, x: Any) -> Any:
        return x.to(self.t.int8)

    def long(self, x: Any) -> Any:
        return x.to(self.t.int64)

    def amin(self, x: Any) -> Any:
        return x.amin(-1)


def array_ops(*arrays: Any) -> NumpyOps | TorchOps:
    """The torch operations on the device of the first torch tensor among `arrays`, else
    numpy's."""
    for a in arrays:
        if type(a).__module__.split(".")[0] == "torch":
            import torch

            return TorchOps(torch, a.device)
    return NumpyOps()


def take_rows(d: dict, idx: Any) -> dict:
    """Rows ``idx`` of every per-row array (lists: per-contact arrays) of ``d``."""
    out = {}
    for key, v in d.items():
        if isinstance(v, list):
            out[key] = [x[idx] for x in v]
        elif hasattr(v, "ndim") and v.ndim:
            out[key] = v[idx]
        else:
            out[key] = v
    return out


def cat_rows(xp: Any, parts: list) -> dict:
    """The row-wise concatenation of dicts like `take_rows`'s (scalars from the first)."""
    out = {}
    for key, v in parts[0].items():
        if isinstance(v, list):
            out[key] = [xp.cat([p[key][j] for p in parts]) for j in range(len(v))]
        elif hasattr(v, "ndim") and v.ndim:
            out[key] = xp.cat([p[key] for p in parts])
        else:
            out[key] = v
    return out
