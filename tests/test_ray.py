"""--ray: cameras as tasks on a (local) Ray cluster give the summary of --jobs 1."""

from __future__ import annotations

import shutil
import sys
from dataclasses import replace

import pytest
from conftest import REPO, load, run_cli, run_summary, scan_plan, stable

from sfmaudit import cluster
from sfmaudit.errors import InputError

pytestmark = pytest.mark.slow  # starts a Ray instance: about 19 s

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
def models(tmp_path_factory):
    """A models folder outside the package (so its bytes are shipped): zDC nets, VisibNet, the
    decoder, the geometry head, the patch RefineNet and reid."""
    folder = tmp_path_factory.mktemp("models")
    names = ("manifest.json", "coarse_zDC.onnx", "refine_zDC.onnx", "reid_effnetlite0.onnx")
    extra = ("visib_depth.onnx", "decoder.onnx", "geometry.onnx", "geometry_photos.onnx")
    extra += ("patch_refine.onnx",)
    for name in (*names, *extra):
        shutil.copy(REPO / "models" / name, folder / name)
    return folder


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
    run = run_cli("scan", project, "-o", tmp_path / "r", "--ray", "auto")
    assert run.code == 2
    assert (run.out + run.err).strip().splitlines() == [
        'sfmaudit: error: --ray: Ray is not installed: pip install -e ".[ray]"'
    ]


def test_a_ray_scan_gives_the_summary_of_one_job_and_ships_the_map_once(
    ray, project, models, tmp_path, monkeypatch
):
    common = ("scan", str(project), "--models", str(models), *_FAST)
    local = run_summary(*common, "-o", tmp_path / "local", "--jobs", "1", "--threads", "1")
    puts = _counting_puts(ray, monkeypatch)
    remote = run_summary(*common, "-o", tmp_path / "ray", "--ray", "auto")
    assert stable(remote) == stable(local)
    assert remote["aggregate"]["scored"] == 3 and remote["attack"] == "cascade"
    assert all(c["leak"]["rank"] for c in remote["cameras"])  # re-identified on the workers
    assert len(puts) == 1  # the map, gallery and models go once, not once per camera


def test_a_ray_compare_with_the_package_models_matches_one_job(ray, project, tmp_path):
    common = ("compare", str(project), "--models", str(REPO / "models"), "--strip", "color")
    common += (*_FAST, "--no-utility", "--no-reid")
    local = run_summary(*common, "-o", tmp_path / "local", "--jobs", "1", "--threads", "1")
    remote = run_summary(*common, "-o", tmp_path / "ray", "--ray", "auto")
    assert stable(remote) == stable(local)
    assert [v["aggregate"]["scored"] for v in remote["variants"]] == [3, 3]


def test_a_spent_time_budget_stops_a_ray_scan(ray, project, tmp_path):
    out = tmp_path / "tb"
    budget = ("--time-budget", "0.001s", "--ray", "auto")
    summary = run_summary("scan", project, "-o", out, "--size", "64", "-q", "--no-reid", *budget)
    assert summary["aggregate"]["cameras"] == 1
    assert any("time budget" in note for note in summary["view_notes"])


def test_a_worker_rebuilds_the_plan_once_per_payload(ray, project):
    plan, options = scan_plan(load(project), size=64, threads=1, reid=False)
    first = ray.put(cluster.make_payload(plan, options))
    plan_a, scratch = cluster._worker_plan(first)
    assert cluster._worker_plan(first)[0] is plan_a  # cached: no second fetch or rebuild
    assert [v.name for v in plan_a.views] == [v.name for v in plan.views]
    plan_b, _ = cluster._worker_plan(ray.put(cluster.make_payload(plan, options)))
    assert plan_b is not plan_a and not scratch.exists()  # the last scan's scratch is gone


def test_a_worker_refuses_installed_models_other_than_the_drivers_in_one_line(ray, project):
    plan, options = scan_plan(load(project), size=64, threads=1, reid=False)
    other = replace(cluster.make_payload(plan, options), models=cluster.Models("0" * 64, None))
    task = ray.remote(cluster.scan_task).remote((ray.put(other),), 0, None)
    with pytest.raises(InputError, match="same sfmaudit on every node"):
        cluster.RayScan("auto", options, ray, owned=False)._get(task)  # unpickled on the driver


def test_an_address_nothing_answers_at_is_refused_without_waiting():
    assert not cluster._answers("127.0.0.1:1")
    assert not cluster._answers("head-node")  # no port
