"""sfmaudit: audit how much of a scene an SfM map leaks to an inversion attack."""

import os

# Must run before numpy loads OpenBLAS. Its threads spin against each other on busy cores: SciPy's
# Delaunay barycentric transforms (the interpolation attack) took 2.6 s instead of 0.5 ms per
# 64² view on a loaded 2-core machine. Nothing here needs multithreaded BLAS; onnxruntime and
# torch have their own thread pools. An explicit setting by the user wins.
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
# onnxruntime writes its telemetry ($TMPDIR/.ses, ~/.cache/Microsoft/...) when it is imported,
# wherever that happens (scan, train export): only this variable, set first, stops it.
os.environ.setdefault("ORT_DISABLE_TELEMETRY", "1")

from pathlib import Path  # noqa: E402

__version__ = "0.1.0"


def data_dir(name: str) -> Path:
    """`templates` or `models`: beside the package in a checkout, inside it once installed."""
    checkout = Path(__file__).resolve().parents[1] / name
    return checkout if checkout.is_dir() else Path(__file__).resolve().parent / name
