"""Imported first by every benchmark script, before numpy: one thread per pool (OpenBLAS, OpenMP, MKL
and numba read these once, at import; nothing measured here is multi-threaded otherwise) and the
checkout on ``sys.path``, so that a script runs as ``python benchmarks/NAME.py`` from a checkout."""

import os
import sys
from pathlib import Path

for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS", "NUMBA_NUM_THREADS"):
    os.environ[_var] = "1"

ROOT = Path(__file__).resolve().parent.parent
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))
