"""The range-only kernels (:mod:`gateway.estimator.kernels_range`), loaded on first use.

They are not in the ahead-of-time library (``gateway.estimator.aot.SIGNATURES``), so they come
from numba's JIT (its on-disk cache): numba and LLVM are imported only by a process that takes
range-only readings, not by every daemon at start. Use
``from gateway.estimator import compiled_range as kernels_range``: the same functions,
arguments and results as ``kernels_range`` documents.
"""

from __future__ import annotations

from typing import Any


def __getattr__(name: str) -> Any:
    if name.startswith("__"):  # the import system's probes (__path__, __all__, ...)
        raise AttributeError(name)
    from gateway.estimator import kernels_range

    fn = getattr(kernels_range, name)
    globals()[name] = fn  # found once; later look-ups are plain module attributes
    return fn
