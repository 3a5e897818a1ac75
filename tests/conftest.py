"""Test-session settings.

One BLAS thread: the test problems are small, and on a shared 2-core machine OpenBLAS threads that
spin-wait for a busy core slowed single scipy calls by up to 100× (measured: 0.2 s → 22 s).
Set before numpy is first imported (pytest imports conftest.py before the test modules).
"""

import os

for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

# cv2 before pycolmap, whichever test module is collected first (see colmap_rig.imageio)
import colmap_rig  # noqa: E402,F401
