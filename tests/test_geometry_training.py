"""Training the geometry head on maps' observed keypoints (`train map-keypoints`, `--maps`)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from conftest import EXAMPLE, run_cli

from sfmaudit.keypoints import affine_frames

torch = pytest.importorskip("torch")

from sfmaudit.train.map_keypoints import map_keypoint_set, observed_views  # noqa: E402
from sfmaudit.train.orient import OrientConfig, fit_orient  # noqa: E402


def test_a_map_keypoint_set_holds_each_observed_keypoints_true_shape(tmp_path):
    path = map_keypoint_set(EXAMPLE, EXAMPLE / "images", tmp_path / "room.npz")
    views = list(observed_views(EXAMPLE, EXAMPLE / "images"))
    with np.load(path) as z:
        counts, kp, desc, sides = z["counts"], z["keypoints"], z["descriptors"], z["sides"]
    assert list(counts) == [len(v) for _, _, v in views]
    first = views[0][2]
    np.testing.assert_allclose(affine_frames(kp[: counts[0]]), first.frames, rtol=1e-5, atol=1e-4)
    np.testing.assert_allclose(kp[: counts[0], :2], first.xy, atol=1e-3)
    np.testing.assert_array_equal(desc[: counts[0]], first.descriptors)
    assert sides[0] == views[0][1] > 0


def _keypoint_set(path: Path, photos: int, per: int, seed: int) -> Path:
    """A random keypoint set in `train keypoints`' layout."""
    rng = np.random.default_rng(seed)
    n = photos * per
    kp = np.column_stack(
        [rng.uniform(0, 300, (n, 2)), rng.uniform(1, 8, n), rng.uniform(-np.pi, np.pi, n)]
    )
    desc = rng.integers(0, 120, (n, 128)).astype(np.uint8)
    np.savez(path, counts=np.full(photos, per), keypoints=kp.astype(np.float32), descriptors=desc)
    return path


def test_a_fine_tune_on_maps_must_beat_its_measured_start(tmp_path):
    photos = _keypoint_set(tmp_path / "photos.npz", 6, 40, 0)
    maps = _keypoint_set(tmp_path / "maps.npz", 4, 30, 1)
    cfg = OrientConfig(steps=3, batch=32, embed=8, hidden=8, eval_every=1, schedule_from=0)
    best = fit_orient([photos], [photos], tmp_path / "run", cfg, [maps], [maps])
    log = [json.loads(line) for line in (tmp_path / "run" / "log.jsonl").read_text().splitlines()]
    assert [r["step"] for r in log] == [0, 1, 2, 3]  # step 0: the start, measured on maps
    costs = [r["cost"] for r in log]
    assert best["cost"] == min(costs) and best["step"] == log[int(np.argmin(costs))]["step"]
    cost = log[0]["map_median_deg"] + 36.0 * log[0]["map_scale_median_octaves"]
    assert log[0]["cost"] == pytest.approx(cost)
    state = torch.load(tmp_path / "run" / "last.pt", weights_only=False)
    assert state["maps"] == ["maps"] and state["step"] == 3


def test_map_keypoints_without_a_project_is_one_line_and_exit_2(tmp_path):
    (tmp_path / "scene").mkdir()
    result = run_cli("train", "map-keypoints", tmp_path, "--scenes", "scene")
    assert result.code == 2
    assert "no project" in result.err and len(result.err.strip().splitlines()) == 1


def test_a_head_reading_the_spacing_starts_as_the_head_it_extends():
    from sfmaudit.train.orient import OrientNet, load_weights

    torch.manual_seed(0)
    plain, wide = OrientNet(8, 8), OrientNet(8, 8, spacing=True)
    assert load_weights(wide, plain.state_dict()) and not load_weights(plain, plain.state_dict())
    c, n = torch.randint(0, 120, (5, 128)), torch.randint(0, 120, (5, 16, 128))
    o = torch.randn(5, 16, 2)
    with torch.no_grad():
        want = plain(c, n, o)
        got = wide(c, n, o, torch.tensor([-9.0, -7, -5, -3, -1]))
    for a, b in zip(want, got, strict=True):
        torch.testing.assert_close(a, b)


def test_an_exported_spacing_head_scales_with_how_sparse_its_keypoints_are(tmp_path):
    from sfmaudit.geometry import GeometryHead, load_geometry_entry
    from sfmaudit.train.orient import OrientNet, export_geometry

    torch.manual_seed(0)
    net = OrientNet(8, 8, spacing=True)
    torch.nn.init.normal_(net.spacing[-1].weight)  # trained: the spacing moves the scale
    config = {"embed": 8, "hidden": 8, "steps": 7, "spacing": True}
    torch.save({"model": net.state_dict(), "step": 7, "config": config}, tmp_path / "best.pt")
    models = tmp_path / "models"
    models.mkdir()
    (models / "manifest.json").write_text("{}")
    entry = export_geometry(tmp_path / "best.pt", models)
    assert "spacing" in entry["inputs"] and entry["parity_max_abs_diff"] < 1e-4
    head = GeometryHead(load_geometry_entry(models))
    rng = np.random.default_rng(0)
    xy, desc = rng.uniform(0, 200, (60, 2)), rng.integers(0, 120, (60, 128)).astype(np.uint8)
    small, large = (head.frames(xy, desc, side) for side in (400.0, 1600.0))
    assert head.reads_spacing and not np.allclose(small, large)


def test_a_second_head_is_exported_beside_the_first_and_loaded_with_it(tmp_path):
    from sfmaudit.geometry import GeometryHead, hypotheses, load_geometry_entry
    from sfmaudit.train.orient import OrientNet, export_geometry

    torch.manual_seed(0)
    for name, spacing in (("maps.pt", True), ("photos.pt", False)):
        config = {"embed": 8, "hidden": 8, "steps": 3, "spacing": spacing}
        net = OrientNet(8, 8, spacing=spacing).state_dict()
        torch.save({"model": net, "step": 3, "config": config}, tmp_path / name)
    models = tmp_path / "models"
    models.mkdir()
    (models / "manifest.json").write_text("{}")
    export_geometry(tmp_path / "maps.pt", models, alternative=tmp_path / "photos.pt")
    entry = load_geometry_entry(models)
    assert (
        entry.path.name == "geometry.onnx" and entry.alternative.path.name == "geometry_photos.onnx"
    )
    head = GeometryHead(entry)
    assert head.reads_spacing and not head.alternative.reads_spacing
    found = [(h.entry.path.name, calibrated, name) for h, calibrated, name in hypotheses(head)]
    assert found == [("geometry.onnx", True, ""), ("geometry_photos.onnx", False, "photo head")]
