"""The estimator's compiled kernels, from wherever they are: the ahead-of-time library
(``gateway.estimator.aot``, no numba or LLVM in the process) when one was built for the current
source, else numba's JIT (``gateway.estimator.kernels``, loaded from numba's on-disk cache).

Use ``from gateway.estimator import compiled as kernels`` and call ``kernels.<name>(...)``:
the same functions, arguments and results as :mod:`gateway.estimator.kernels` documents. A
kernel missing from the library (added to ``kernels.py`` but not to ``aot.SIGNATURES``) comes
from the JIT.
"""

from __future__ import annotations

from types import ModuleType
from typing import Any

from gateway.estimator import aot

_AOT: ModuleType | None = aot.load()
SOURCE = "aot" if _AOT is not None else "jit"


def __getattr__(name: str) -> Any:
    if name.startswith("__"):  # the import system's probes (__path__, __all__, ...)
        raise AttributeError(name)
    fn = getattr(_AOT, name, None) if _AOT is not None else None
    if fn is None:
        from gateway.estimator import kernels

        fn = getattr(kernels, name)
    globals()[name] = fn  # found once; later look-ups are plain module attributes
    return fn
