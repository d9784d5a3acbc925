"""The geometry head's scale calibration: its formula, its fit, and a malformed one refused."""

from __future__ import annotations

import json
import shutil
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from conftest import EXAMPLE, REPO, run_cli

from sfmaudit.geometry import GeometryEntry, calibrated, load_geometry_entry
from sfmaudit.train.scale_calibration import errors, fit_lad

ENTRY = GeometryEntry(Path("geometry.onnx"), "0" * 64, 36, 16)


def test_without_a_calibration_the_scale_is_the_heads_times_the_spacing():
    relative, radius = np.array([0.5, 1.0, 2.0]), np.array([10.0, 20.0, 40.0])
    assert np.allclose(calibrated(relative, radius, 1000.0, ENTRY), relative * radius)
    cal = replace(ENTRY, scale_calibration=(-4.0, 0.3, 0.6))
    assert np.allclose(calibrated(relative, radius, None, cal), relative * radius)  # no side


def test_the_calibration_follows_its_formula_and_scales_with_the_image():
    cal = replace(ENTRY, scale_calibration=(-4.0, 0.3, 0.6))
    relative, radius = np.array([0.5, 1.0, 2.0]), np.array([10.0, 20.0, 40.0])
    got = calibrated(relative, radius, 1000.0, cal)
    want = 1000.0 * 2 ** (-4.0 + 0.3 * np.log2(radius / 1000.0) + 0.6 * np.log2(relative))
    assert np.allclose(got, want)
    # The same image at twice the resolution: twice the spacing, twice the scale.
    assert np.allclose(calibrated(relative, 2 * radius, 2000.0, cal), 2 * got)


def test_the_fit_recovers_the_coefficients_despite_outliers():
    rng = np.random.default_rng(0)
    x = rng.normal(size=(4000, 2))
    y = -4.5 + 0.35 * x[:, 0] + 0.65 * x[:, 1] + rng.laplace(scale=0.1, size=4000)
    y[:400] += 6  # a tenth of wild keypoints
    rows = np.column_stack([y, x])
    coef = fit_lad(rows)
    assert np.allclose(coef, [-4.5, 0.35, 0.65], atol=0.03)
    assert errors(rows, coef)["median_abs_octaves"] < errors(rows, None)["median_abs_octaves"]


def _refused(tmp_path: Path, change) -> str:
    """What a compare with a copy of the shipped models, its geometry entry changed by
    `change`, printed; it must exit 2 in one message without a traceback or a report."""
    models = tmp_path / "models"
    shutil.copytree(REPO / "models", models)
    manifest = json.loads((models / "manifest.json").read_text())
    change(manifest["geometry"])
    (models / "manifest.json").write_text(json.dumps(manifest))
    result = run_cli(
        "compare", str(EXAMPLE), "--strip", "keypoints", "--models", str(models),
        "--max-cameras", "1", "--size", "128", "--no-reid", "-o", str(tmp_path / "r"),
    )  # fmt: skip
    output = result.out + result.err
    assert result.code == 2 and "Traceback" not in output and not (tmp_path / "r").exists()
    return output


@pytest.mark.skipif(load_geometry_entry(REPO / "models") is None, reason="no geometry head")
def test_a_malformed_scale_calibration_is_one_line_and_exit_2(tmp_path):
    bad = {"intercept": "small", "log_spacing": 0.3}
    assert "scale_calibration" in _refused(tmp_path, lambda g: g.update(scale_calibration=bad))


@pytest.mark.skipif(load_geometry_entry(REPO / "models") is None, reason="no geometry head")
def test_the_second_hypothesis_is_the_photo_head_else_the_head_scale_where_calibrated(tmp_path):
    from conftest import load, scan_plan

    from sfmaudit.strip import StripSpec

    def names(models: Path) -> set[str]:
        sfm = load(EXAMPLE)
        plan, _ = scan_plan(sfm, [StripSpec.parse(["keypoints"])], models_dir=models, reid=False)
        return {
            a.name for a in plan.variants[0].attacks if type(a).__name__ == "InferredPatchAttack"
        }

    def variant(models: Path, change) -> Path:
        out = tmp_path / f"models{len(list(tmp_path.iterdir()))}"
        shutil.copytree(models, out)
        manifest = json.loads((out / "manifest.json").read_text())
        change(manifest["geometry"])
        (out / "manifest.json").write_text(json.dumps(manifest))
        return out

    shipped = load_geometry_entry(REPO / "models")
    if shipped.alternative is None:
        pytest.skip("no second head ships")
    both = lambda suffix: {f"patches zD+G{suffix}", f"patches zDC+G{suffix}"}  # noqa: E731
    assert names(REPO / "models") == both("") | both(", photo head")
    one = variant(REPO / "models", lambda g: g.pop("alternative"))
    assert names(one) == both("") | both(", head scale")
    plain = variant(one, lambda g: g.pop("scale_calibration", None))
    assert names(plain) == both("")


@pytest.mark.skipif(
    load_geometry_entry(REPO / "models") is None
    or load_geometry_entry(REPO / "models").alternative is None,
    reason="no second geometry head",
)
def test_a_tampered_second_head_is_one_line_and_exit_2(tmp_path):
    output = _refused(tmp_path, lambda g: g["alternative"].update(sha256="0" * 64))
    assert "geometry_photos.onnx" in output
