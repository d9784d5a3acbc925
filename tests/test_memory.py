"""Scans keep freed heap pages: big temporaries do not fault in fresh zeroed pages each time."""

from __future__ import annotations

import resource

import numpy as np
import pytest

from sfmaudit.memory import tune_malloc


def _temporaries() -> None:
    """Pairs of 1, 4 and 16 MB arrays, written and freed, as a camera's attacks make them."""
    for n in (1 << 17, 1 << 19, 1 << 21):
        a, b = np.ones(n), np.ones(n)
        del a, b


def test_big_temporaries_reuse_heap_pages_once_malloc_is_tuned():
    if not tune_malloc():
        pytest.skip("no glibc mallopt here")
    _temporaries()  # the heap grows to hold them once
    before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
    for _ in range(5):
        _temporaries()
    faults = resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before
    assert faults < 1000  # glibc's defaults trim and re-fault them: about 12,700 faults here


def test_tuning_twice_is_one_tuning():
    assert tune_malloc() == tune_malloc()
