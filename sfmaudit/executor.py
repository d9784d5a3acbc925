"""One executor for a plan's views, in this process, in forked workers or on a Ray cluster.

Whatever runs the views, the deadline of `--time-budget`, the progress and the order of the
results (view order, variants in plan order) are handled here once.
"""

from __future__ import annotations

import multiprocessing
import os
import signal
import time
from collections.abc import Callable, Iterator
from typing import TYPE_CHECKING

from .plan import ScanPlan
from .results import CameraResult
from .scan import THUMB, scan_one_view

if TYPE_CHECKING:
    from .cluster import RayScan

Progress = Callable[[str], None]
STAGES = ("render", "inference", "scoring")  # what the progress bar counts per result

_WORKER_PLAN: ScanPlan | None = None  # the plan a forked worker inherited


def run_views(
    plan: ScanPlan,
    *,
    jobs: int = 1,
    cluster: RayScan | None = None,
    thumb: int = THUMB,
    progress: Progress | None = None,
) -> Iterator[tuple[int, CameraResult]]:
    """(variant index, result) for every view and variant, in view order.

    With `jobs` > 1 the views run in forked worker processes that inherit the plan (map,
    sessions, gallery); results are the same as with one job, apart from timings. The plan's
    onnxruntime sessions must then use one thread each (`ScanOptions.threads=1`): a forked
    process has no copy of a session's thread pool. A time budget stops before a view is
    started once it is spent (views come in spread order).
    """
    step = progress or (lambda stage: None)
    deadline = None if plan.time_budget is None else time.monotonic() + plan.time_budget
    local = cluster is None and (jobs <= 1 or len(plan.views) <= 1)
    if cluster is not None:
        source = cluster.view_results(plan, thumb)
    elif local:
        source = ((i, scan_one_view(plan, v, thumb, progress)) for i, v in enumerate(plan.views))
    else:
        source = _forked(plan, jobs)
    try:
        for index, results in source:
            for i, result in enumerate(results):
                result.view = plan.views[index]
                if not local:  # a local view reports its own stages as it goes
                    for stage in STAGES:
                        step(stage)
                yield i, result
            if deadline is not None and time.monotonic() > deadline:
                return
    finally:
        source.close()  # a pool or a cluster's queued tasks end here, early or not


def _quiet() -> None:
    """A worker ends silently when the pool stops it: pycolmap's glog would print a stack
    trace on SIGTERM, and the parent alone answers Ctrl-C."""
    signal.signal(signal.SIGTERM, lambda *_: os._exit(0))
    signal.signal(signal.SIGINT, signal.SIG_IGN)


def _worker(index: int) -> list[CameraResult]:
    """One view in a worker process; the view itself stays behind (the parent has it)."""
    assert _WORKER_PLAN is not None
    results = scan_one_view(_WORKER_PLAN, _WORKER_PLAN.views[index])
    for r in results:
        r.view = None  # pycolmap cameras need not cross the pipe
    return results


def _forked(plan: ScanPlan, jobs: int) -> Iterator[tuple[int, list[CameraResult]]]:
    """Every view's results from `jobs` forked workers, in view order."""
    global _WORKER_PLAN
    _WORKER_PLAN = plan
    pool = multiprocessing.get_context("fork").Pool(jobs, initializer=_quiet)
    finished = False
    try:
        yield from enumerate(pool.imap(_worker, range(len(plan.views))))
        finished = True
    finally:
        _WORKER_PLAN = None
        if finished:
            pool.close()
        else:
            pool.terminate()  # the views still running are not needed
        pool.join()
