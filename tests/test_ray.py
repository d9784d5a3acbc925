"""--ray: cameras as tasks on a (local) Ray cluster give the summary of --jobs 1."""

from __future__ import annotations

import json
import shutil
import sys
from dataclasses import replace
from pathlib import Path

import pytest
from click.testing import CliRunner
from conftest import REPO, make_map
from test_parallel_and_budget import _stable

from sfmaudit import cluster
from sfmaudit.cli import main
from sfmaudit.errors import InputError
from sfmaudit.plan import Gate, ScanOptions, build_plan
from sfmaudit.sfmmap import load_map
from sfmaudit.source import open_source

_FAST = ("--size", "64", "-q", "--max-cameras", "3", "--no-subsets")


@pytest.fixture(scope="module")
def ray():
    """A one-CPU Ray instance for this module, shut down at its end."""
    ray = pytest.importorskip("ray")
    # "local": a fresh instance even where another Ray cluster runs on the machine.
    ray.init(address="local", num_cpus=1, include_dashboard=False, log_to_driver=False)
    yield ray
    ray.shutdown()


@pytest.fixture(scope="module")
def project(tmp_path_factory):
    """A small map with photos."""
    return make_map(tmp_path_factory.mktemp("ray") / "map", num_points=300, photos=True)


@pytest.fixture(scope="module")
def models(tmp_path_factory):
    """A models folder outside the package (so its bytes are shipped): zDC nets, VisibNet, the
    decoder and reid."""
    folder = tmp_path_factory.mktemp("models")
    names = ("manifest.json", "coarse_zDC.onnx", "refine_zDC.onnx", "reid_effnetlite0.onnx")
    for name in (*names, "visib_depth.onnx", "decoder.onnx"):
        shutil.copy(REPO / "models" / name, folder / name)
    return folder


def _run(*args: str) -> dict:
    """Run the CLI and return summary.json from its -o folder."""
    result = CliRunner().invoke(main, list(args), catch_exceptions=False)
    assert result.exit_code in (0, 1), result.output
    out = Path(args[args.index("-o") + 1])
    return json.loads((out / "summary.json").read_text())


def _counting_puts(ray, monkeypatch) -> list:
    """Every object this process puts into Ray's object store, recorded."""
    puts: list = []
    real = ray.put

    def put(value, *args, **kwargs):
        puts.append(value)
        return real(value, *args, **kwargs)

    monkeypatch.setattr(ray, "put", put)
    return puts


def test_without_the_extra_ray_is_a_one_line_error(project, tmp_path, monkeypatch):
    monkeypatch.setitem(sys.modules, "ray", None)  # `import ray` now fails as if not installed
    args = ["scan", str(project), "-o", str(tmp_path / "r"), "--ray", "auto"]
    result = CliRunner().invoke(main, args)
    assert result.exit_code == 2
    assert result.output.strip().splitlines() == [
        'sfmaudit: error: --ray: Ray is not installed: pip install -e ".[ray]"'
    ]


def test_a_ray_scan_gives_the_summary_of_one_job_and_ships_the_map_once(
    ray, project, models, tmp_path, monkeypatch
):
    common = ("scan", str(project), "--models", str(models), *_FAST)
    local = _run(*common, "-o", str(tmp_path / "local"), "--jobs", "1", "--threads", "1")
    puts = _counting_puts(ray, monkeypatch)
    remote = _run(*common, "-o", str(tmp_path / "ray"), "--ray", "auto")
    assert _stable(remote) == _stable(local)
    assert remote["aggregate"]["scored"] == 3 and remote["attack"] == "cascade"
    assert all(c["leak"]["rank"] for c in remote["cameras"])  # re-identified on the workers
    assert len(puts) == 1  # the map, gallery and models go once, not once per camera


def test_a_ray_compare_with_the_package_models_matches_one_job(ray, project, tmp_path):
    common = ("compare", str(project), "--models", str(REPO / "models"), "--strip", "color")
    common += (*_FAST, "--no-utility", "--no-reid")
    local = _run(*common, "-o", str(tmp_path / "local"), "--jobs", "1", "--threads", "1")
    remote = _run(*common, "-o", str(tmp_path / "ray"), "--ray", "auto")
    assert _stable(remote) == _stable(local)
    assert [v["aggregate"]["scored"] for v in remote["variants"]] == [3, 3]


def test_a_spent_time_budget_stops_a_ray_scan(ray, project, tmp_path):
    out = tmp_path / "tb"
    budget = ("--time-budget", "0.001s", "--ray", "auto")
    summary = _run("scan", str(project), "-o", str(out), "--size", "64", "-q", "--no-reid", *budget)
    assert summary["aggregate"]["cameras"] == 1
    assert any("time budget" in note for note in summary["view_notes"])


def test_a_worker_rebuilds_the_plan_once_per_payload(ray, project):
    options = ScanOptions(size=64, threads=1, reid=False)
    with open_source(str(project), None, None, progress=False) as source:
        plan = build_plan(load_map(source), [None], options, Gate.parse(()))
        first = ray.put(cluster.make_payload(plan, options))
        plan_a, scratch = cluster._worker_plan(first)
        assert cluster._worker_plan(first)[0] is plan_a  # cached: no second fetch or rebuild
        assert [v.name for v in plan_a.views] == [v.name for v in plan.views]
        plan_b, _ = cluster._worker_plan(ray.put(cluster.make_payload(plan, options)))
    assert plan_b is not plan_a and not scratch.exists()  # the last scan's scratch is gone


def test_a_worker_refuses_installed_models_other_than_the_drivers_in_one_line(ray, project):
    options = ScanOptions(size=64, threads=1, reid=False)
    with open_source(str(project), None, None, progress=False) as source:
        plan = build_plan(load_map(source), [None], options, Gate.parse(()))
    other = replace(cluster.make_payload(plan, options), models=cluster.Models("0" * 64, None))
    task = ray.remote(cluster.scan_task).remote((ray.put(other),), 0, None)
    with pytest.raises(InputError, match="same sfmaudit on every node"):
        cluster.RayScan("auto", options, ray, owned=False)._get(task)  # unpickled on the driver


def test_an_address_nothing_answers_at_is_refused_without_waiting():
    assert not cluster._answers("127.0.0.1:1")
    assert not cluster._answers("head-node")  # no port
