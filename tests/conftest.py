import os

# One torch/BLAS thread per test process keeps CI timings stable on the 2-core machine.
os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("MKL_NUM_THREADS", "1")
