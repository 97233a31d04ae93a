"""Make the estimator's compiled kernels ready, so that no robot event waits for a compiler.

:func:`install` is ``zigloc warm-up`` (run by ``make install`` and the systemd unit's
``ExecStartPre``): it builds the ahead-of-time library (``gateway.estimator.aot``; the daemon
then runs without numba or LLVM) or, where that cannot be built (no C compiler), fills numba's
on-disk cache (``NUMBA_CACHE_DIR``, or ``__pycache__`` beside the sources) so that later starts
only load it. :func:`warm_up` runs every kernel once: the daemon does it on the estimator's
worker thread, while its socket already answers (``estimator_phase: compiling``).
"""

from __future__ import annotations

import time

import numpy as np
import structlog

log = structlog.get_logger("zigloc.estimator")


def warm_up(ranges: bool = False) -> float:
    """Run every estimator's kernels once with the argument types of real use (``ranges``:
    the range-only kernels too, as ``zigloc warm-up`` does); seconds taken (the ahead-of-time
    library or a cached JIT load: well under a second; compiling: a minute)."""
    from gateway.estimator.config import MotionNoise
    from gateway.estimator.fastslam import warm_up as warm_up_particles
    from gateway.estimator.models import integrate

    t0 = time.perf_counter()
    warm_up_particles(ranges=ranges)
    integrate(np.zeros((2, 3)), np.array([[0.1, 0.2, 0.1], [0.1, 0.2, 0.0]]), MotionNoise())
    return time.perf_counter() - t0


def install() -> tuple[str, float]:
    """Build the ahead-of-time kernels if they are missing (else JIT-compile into numba's
    cache); returns ("aot" | "jit", seconds)."""
    from gateway.estimator import aot

    t0 = time.perf_counter()
    if aot.load() is None:
        try:
            path = aot.build()
            log.info("kernels_built", path=str(path))
        except Exception as exc:  # no compiler, read-only install: the JIT cache instead
            log.warning("kernels_aot_build_failed_using_jit", error=str(exc)[:300])
    from gateway.estimator import compiled

    warm_up(ranges=True)
    return compiled.SOURCE, time.perf_counter() - t0
