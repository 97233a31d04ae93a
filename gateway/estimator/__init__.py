"""The estimators (pure numpy/numba, no I/O): PSO-FastSLAM, FastSLAM, EKF-SLAM, dead reckoning.

``ESTIMATORS`` and ``PSO_MODES`` are the one list of names the CLI and the configuration read.
"""

from gateway.estimator.config import ESTIMATORS, PSO_MODES

__all__ = ["ESTIMATORS", "PSO_MODES"]
