"""mjtestbed: a MuJoCo physics-in-the-loop quadrotor testbed for life-long informative paths."""

import os

# One BLAS/OpenMP thread: the work is many small solves (speed LP, NMPC QP, 25 x 25 systems) where a
# second thread only contends for the other core (HPIPM ran 5x slower than its CPU time without it).
# This must happen before numpy or casadi are first imported; a user's own setting wins.
for _variable in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_variable, "1")

__version__ = "0.1.0"
