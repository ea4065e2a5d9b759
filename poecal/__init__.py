"""poecal: kinematic calibration of humanoid robots from joint encoders and head-camera odometry while walking.

The method: the sole of the support foot is a temporary fixed frame during single support; the chain sole ->
camera is a local product of exponentials whose link twists are identified from relative camera poses.
"""

import os as _os

# Small dense matrices (6x42, 42x42): multi-threaded BLAS only adds synchronisation cost on them.
for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    _os.environ.setdefault(_var, "1")

__version__ = "0.1.0"
