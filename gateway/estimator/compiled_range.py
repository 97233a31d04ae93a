"""The range-only kernels (:mod:`gateway.estimator.kernels_range`), from wherever they are.

The ahead-of-time library (``gateway.estimator.aot``, built by ``zigloc warm-up``) holds them as
``range_<name>``: no numba or LLVM in the process, nothing compiled at the first range reading.
Without a library (or for a kernel missing from it) they come from numba's JIT (its on-disk
cache), imported only by a process that takes range-only readings. Use
``from gateway.estimator import compiled_range as kernels_range``: the same functions,
arguments and results as ``kernels_range`` documents.
"""

from __future__ import annotations

from typing import Any

from gateway.estimator import aot, compiled


def __getattr__(name: str) -> Any:
    if name.startswith("__"):  # the import system's probes (__path__, __all__, ...)
        raise AttributeError(name)
    lib = compiled._AOT
    fn = getattr(lib, aot.RANGE_PREFIX + name, None) if lib is not None else None
    if fn is None:
        from gateway.estimator import kernels_range

        fn = getattr(kernels_range, name)
    globals()[name] = fn  # found once; later look-ups are plain module attributes
    return fn
