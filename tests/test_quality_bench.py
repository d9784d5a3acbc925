"""bench/quality.py on the bundled example (tiny models trained here, or none) and the gallery."""

from __future__ import annotations

import importlib.util
import json
import shutil
import sys
from pathlib import Path

import pytest
from conftest import EXAMPLE, REPO

from sfmaudit.errors import InputError
from sfmaudit.train.build import BuildOptions, build_scene

pytestmark = [
    pytest.mark.slow,  # builds a scene cache and trains tiny models: about 40 s
    pytest.mark.skipif(not (EXAMPLE / "sparse").is_dir(), reason="example map absent"),
]

SIZE = 64
TABLE4_KEYS = {
    "method",
    "variant",
    "keep",
    "measured",
    "note",
    "attack",
    "visibility",
    "nets",
    "cameras",
    "mae",
    "ssim",
    "psnr",
    "median_ssim",
    "per_camera",
}


def _module(path: Path):
    """Import a script by path (bench/ and examples/ are not packages)."""
    spec = importlib.util.spec_from_file_location(path.stem, path)
    module = importlib.util.module_from_spec(spec)
    sys.modules[path.stem] = module  # dataclasses look their module up while being made
    spec.loader.exec_module(module)
    return module


quality = _module(REPO / "bench" / "quality.py")
gallery = _module(REPO / "examples" / "make_gallery.py")
visibility = _module(REPO / "bench" / "visibility.py")
data_scaling = _module(REPO / "bench" / "data_scaling.py")


@pytest.fixture(scope="module")
def cache(tmp_path_factory) -> Path:
    """The example cached as a training scene (existing model: no SfM)."""
    root = tmp_path_factory.mktemp("cache")
    build_scene(EXAMPLE, root, BuildOptions())
    return root


def _train_tiny(
    cache: Path, runs: Path, models: Path, net: str, scenes: tuple[str, ...], steps: int = 2
) -> None:
    """A tiny shared `net` trained on `scenes`, validated on room, exported into `models`."""
    torch = pytest.importorskip("torch")
    from sfmaudit.train.export import export_checkpoint
    from sfmaudit.train.fit import FitConfig, Trainer

    before = torch.get_num_threads()
    torch.set_num_threads(1)  # tiny nets: threads only add OpenMP waits on a busy CPU
    try:
        cfg = FitConfig(
            net=net,
            size=SIZE,
            width=1 / 16,
            batch=2,
            steps=steps,
            val_every=1,
            val_images=1,
            train_scenes=scenes,
            val_scenes=("room",),
        )
        Trainer(cfg, cache, runs / net).fit(progress=False)
        export_checkpoint(runs / net / "last.pt", models)
    finally:
        torch.set_num_threads(before)


@pytest.fixture(scope="module")
def tiny(cache, tmp_path_factory) -> tuple[Path, Path]:
    """A 2-step shared VisibNet and CoarseNet (no RefineNet), exported: (models, runs)."""
    root = tmp_path_factory.mktemp("tiny")
    for net in ("visib", "coarse"):
        _train_tiny(cache, root / "runs", root / "models", net, ("room",))
    return root / "models", root / "runs"


def _tiny_coarse(cache: Path, out: Path, scenes: tuple[str, ...], steps: int = 2) -> Path:
    """A tiny CoarseNet trained on `scenes` alone, exported: its models folder."""
    _train_tiny(cache, out / "runs", out / "models", "coarse", scenes, steps)
    return out / "models"


def _measure(cache: Path, models: Path, **kw) -> dict:
    """The bench at test size: 2 cameras of the example, one thread."""
    return quality.measure(cache, models, size=SIZE, max_images=2, seed=0, threads=1, **kw)


def test_bench_rows_are_complete_and_deterministic(cache, tiny, tmp_path):
    models, runs = tiny
    doc = _measure(cache, models, runs_dir=runs)  # scenes: the manifest's validation scenes
    assert doc == _measure(cache, models, runs_dir=runs)
    assert set(doc) == {
        "format",
        "settings",
        "models",
        "cameras",
        "skipped",
        "table4",
        "by_scene",
        "table2",
        "table3",
        "release",
        "reference",
        "targets",
        "validation_curves",
    }
    assert doc["settings"]["scenes"] == ["room"] and len(doc["cameras"]) == 2
    assert doc["models"]["not_held_out"] == ["room"]
    assert doc["models"]["installed"]["refine"] == []

    rows = doc["table4"]
    combos = {(r["method"], r["variant"], r["keep"]) for r in rows}
    assert len(rows) == len(combos) == 3 * 4 * 3
    for r in rows:
        assert set(r) == TABLE4_KEYS and r["measured"] and r["cameras"] == 2, r
        assert 0 <= r["mae"] <= 1 and -1 <= r["ssim"] <= 1 and r["psnr"] > 0
        assert [c["camera"] for c in r["per_camera"]] == [c["camera"] for c in doc["cameras"]]
        want = {
            "interpolation": ([], "sparse"),
            "coarse": (["coarse"], "none"),
            "cascade": (["visib", "coarse"], "net"),  # the cascade the manifest provides
        }[r["method"]]
        assert (r["nets"], r["visibility"]) == want
    # Fewer points, fewer points in every camera's window.
    full = quality._find(rows, "cascade", "zDC", 1.0)["per_camera"]
    fifth = quality._find(rows, "cascade", "zDC", 0.2)["per_camera"]
    assert all(a["points"] < b["points"] for a, b in zip(fifth, full, strict=True))

    # The by-scene split is Table 4's z+D+C rows regrouped: one scene here, so the same means.
    assert len(doc["by_scene"]) == 3 * 3
    for r in doc["by_scene"]:
        row = quality._find(rows, r["method"], "zDC", r["keep"])
        assert (r["scene"], r["cameras"]) == ("room", 2)
        assert r["ssim"] == pytest.approx(row["ssim"], abs=1e-5)  # means of rounded cameras
        assert r["points"] == pytest.approx(sum(c["points"] for c in row["per_camera"]) / 2)

    assert [(r["method"], r["variant"]) for r in doc["table2"]] == [
        ("VisibSparse", None),
        *(("VisibNet", v) for v in ("z", "zC", "zD", "zDC")),
    ]
    for r in doc["table2"]:
        assert r["measured"] and r["labelled"] > r["occluded"] > 0
        assert 0 <= r["accuracy"] <= 1 and 0 <= r["balanced_accuracy"] <= 1
    assert [r["visibility"] for r in doc["table3"]] == ["none", "sparse", "net"]
    assert doc["table3"][0] == quality._find(rows, "coarse", "zDC", 1.0)
    assert len(doc["targets"]) == 9  # the paper's four, issue 12's five
    assert all(t["status"] in ("PASS", "MISS") for t in doc["targets"])
    # No decoder in the tiny models: the release rows say so and measure nothing.
    assert [r["setting"] for r in doc["release"]][:4] == [
        "paper",
        "release",
        "stronger",
        "strip keypoints",
    ]
    assert all(r["cameras"] == 0 and "decoder" in r["note"] for r in doc["release"])
    curves = {c["run"]: c for c in doc["validation_curves"]}
    assert set(curves) == {"visib", "coarse"}
    assert [r["step"] for r in curves["coarse"]["rows"]] == [1, 2]
    assert set(curves["coarse"]["rows"][-1]["variants"]) == {"z", "zC", "zD", "zDC"}

    md, js = quality.write_results(doc, tmp_path)
    assert json.loads(js.read_text()) == doc
    text = md.read_text()
    headings = ("## Targets", "## Table 4", "by scene and point density", "## Table 2")
    for heading in (*headings, "## Table 3", "training steps"):
        assert heading in text
    assert "**Not held out**" in text and "visib → coarse" in text


def test_visibility_sweep_drops_more_with_a_wider_window_and_matches_table3(cache, tiny):
    models, _ = tiny
    doc = visibility.measure(
        cache, models, None, size=SIZE, max_images=2, kernels=[3, 7], threads=1
    )
    rows = doc["rows"]
    assert [r["step"] for r in rows][:3] == ["none", "VisibSparse 3×3", "VisibSparse 7×7"]
    assert [r["step"] for r in rows][3:] == [f"VisibNet {v}" for v in ("z", "z+C", "z+D", "z+D+C")]
    labels = [r["labels"] for r in rows[:3]]
    assert labels[0]["occluded_recall"] == 0 and labels[0]["visible_recall"] == 1
    recalls = [lab["occluded_recall"] for lab in labels]
    assert recalls == sorted(recalls) and recalls[-1] > 0  # a wider window only drops more
    kept = [lab["visible_recall"] for lab in labels]
    assert kept == sorted(kept, reverse=True)
    table3 = {r["visibility"]: r for r in _measure(cache, models)["table3"]}
    for r, vis in zip(rows[:2], ("none", "sparse"), strict=True):  # VisibNet rows follow
        assert r["keep_1"]["ssim"] == table3[vis]["ssim"] and r["keep_1"]["cameras"] == 2
    assert "VisibSparse 7×7" in visibility.markdown(doc)


def test_bench_without_models_measures_the_baseline_and_misses_every_target(cache, tmp_path):
    with pytest.raises(InputError, match="give --scenes"):
        _measure(cache, tmp_path)
    doc = _measure(cache, tmp_path, scenes=["room"])
    for r in doc["table4"]:
        assert r["measured"] == (r["method"] == "interpolation"), r
        if not r["measured"]:
            assert r["note"] == "no models installed" and r["mae"] is None
    # No colour to spread: the z and z+D baselines are the same flat grey at every density.
    grey = {
        quality._find(doc["table4"], "interpolation", v, f)["mae"]
        for v in ("z", "zD")
        for f in quality.FRACTIONS
    }
    assert len(grey) == 1
    assert [t["status"] for t in doc["targets"]] == ["MISS"] * 5
    assert [r["measured"] for r in doc["table2"]] == [True] + [False] * 4
    assert all(not r["cameras"] for r in doc["release"])  # no cascade, no decoder: unmeasured
    text = quality.markdown(doc)
    assert "No models installed" in text and "5 of 5 targets missed" in text


def _rows(ssim: dict[str, float], base: float = 0.2) -> list[dict]:
    """Synthetic Table 4 rows: interpolation at `base`, both nets at `ssim[variant]`."""
    rows = []
    for method in quality.METHODS:
        for attrs in quality.VARIANTS:
            v = "".join(attrs)
            s = base if method == "interpolation" else ssim[v]
            for f in quality.FRACTIONS:
                rows.append(
                    {"method": method, "variant": v, "keep": f, "measured": True}
                    | {"ssim": s, "mae": 0.5 - s}
                )
    return rows


def test_targets_pass_and_miss_on_the_numbers():
    good = {"z": 0.3, "zC": 0.4, "zD": 0.45, "zDC": 0.46}
    paper = ["PASS"] * 4
    issue12 = [t["status"] for t in quality.targets(_rows(good))[4:]]
    assert [t["status"] for t in quality.targets(_rows(good))[:4]] == paper
    assert issue12 == ["PASS", "PASS", "PASS", "PASS", "PASS"]
    bad = quality.targets(_rows(good | {"zDC": 0.41}))
    assert [t["status"] for t in bad][:4] == ["PASS", "MISS", "MISS", "MISS"]
    assert "z+D 0.450 vs z+D+C 0.410" in bad[2]["detail"]
    weak_d = quality.targets(_rows(good | {"zD": 0.38}))[4:]
    assert [t["status"] for t in weak_d] == ["MISS", "MISS", "MISS", "PASS", "PASS"]
    assert "z+D 0.380, z+C 0.400: -0.020" in weak_d[0]["detail"]
    worse = quality.targets(_rows(good | {"z": 0.1}))
    assert worse[0]["status"] == "MISS" and "loses z 20%, z 60%, z 100%" in worse[0]["detail"]


def test_gallery_rewrites_only_the_marked_section():
    start, end = gallery.START, gallery.END
    text = f"# Title\n\nintro\n\n## Gallery\n\n{start}\nold table\n{end}\n\n## After\n\ntail\n"
    new = gallery.replace_section(text, "new table\n")
    assert new == text.replace("old table", "new table")
    assert gallery.replace_section(new, "new table") == new

    plain = "# Title\n\nbody\n"
    added = gallery.replace_section(plain, "rows")
    assert added == f"# Title\n\nbody\n\n## Gallery\n\n{start}\nrows\n{end}\n"
    assert gallery.replace_section(added, "other").count("## Gallery") == 1


def test_gallery_strips_come_from_spread_cameras(tmp_path):
    (tmp_path / "stale.png").write_bytes(b"")
    rows, attack, release = gallery.make_gallery(tmp_path / "no-models", 2, SIZE, 0, 1, tmp_path)
    assert attack.family == "interpolation" and len(rows) == 2 and not release
    assert sorted(p.name for p in tmp_path.glob("*.png")) == sorted(
        Path(r["png"]).name for r in rows
    )
    import cv2

    strip = cv2.imread(str(tmp_path / Path(rows[0]["png"]).name))
    # points | paper z+D | paper z+D+C | photo: without a decoder no release-setting panels
    assert strip.shape == (SIZE, 4 * SIZE + 3 * gallery.GAP, 3)
    body = gallery.gallery_body(rows, attack, tmp_path / "no-models", _args(), release)
    assert "interpolation fallback" in body and "release setting is not shown" in body
    assert sum(line.startswith("| view_") for line in body.splitlines()) == 2
    assert "| paper z+D | paper z+D+C |" in body and "release z+D" not in body.split("SSIM")[-1]


def _args():
    """The gallery's command-line namespace at test size."""
    import argparse

    return argparse.Namespace(size=SIZE, seed=0)


def test_data_scaling_compares_sets_on_the_same_cameras_and_flags_recipe_changes(
    cache, tiny, tmp_path
):
    # The room copied under other names: training scenes apart from the validation scene.
    own = tmp_path / "cache"
    for name in ("room", "room_a", "room_b"):
        shutil.copytree(cache / "room", own / name)
    cache = own
    one = _tiny_coarse(cache, tmp_path / "one", ("room_a",))
    two = _tiny_coarse(cache, tmp_path / "two", ("room_a", "room_b"))
    kw = {"size": SIZE, "max_images": 2, "threads": 1}
    doc = data_scaling.measure(cache, [("two", two), ("one", one)], None, **kw)
    assert [e["name"] for e in doc["sets"]] == ["one", "two"]  # fewest photos first
    photos = [e["photos"] for e in doc["sets"]]
    assert photos[1] == 2 * photos[0] > 0 and doc["recipe_differs"] == []
    for e in doc["sets"]:
        assert len(e["rows"]) == 4 * 3
        assert all(r["cameras"] == 2 for r in e["rows"].values())
    assert doc["sets"][1]["vs_largest"] == {"mean": 0.0, "se": 0.0, "better": 0, "cameras": 2}
    # The same cameras as quality.py's CoarseNet-alone rows.
    row = quality._find(_measure(cache, two)["table4"], "coarse", "zDC", 1.0)
    assert doc["sets"][1]["rows"]["zDC@1"]["ssim"] == row["ssim"]
    assert doc["fit"] is not None and "Sets: one: room_a; two: room_a, room_b" in (
        data_scaling.markdown(doc)
    )

    longer = _tiny_coarse(cache, tmp_path / "longer", ("room_b",), steps=3)
    mixed = data_scaling.measure(cache, [("one", one), ("longer", longer)], None, **kw)
    assert mixed["recipe_differs"] == ["steps"] and mixed["fit"] is None  # same photo count
    assert "**Recipes differ** in steps" in data_scaling.markdown(mixed)
    with pytest.raises(InputError, match="also trained on: room"):
        data_scaling.measure(cache, [("one", one), ("tiny", tiny[0])], None, **kw)


def test_data_scaling_fit_extrapolates_the_log_trend_or_declines():
    fit = data_scaling.log_fit([10, 100, 1000], [0.25, 0.30, 0.35])
    assert fit["slope_per_decade"] == pytest.approx(0.05)
    assert fit["log10_photos_for_target"] == pytest.approx(5)  # 0.45 = 0.20 + 0.05 * 5
    assert data_scaling.log_fit([10, 100], [0.3, 0.3])["log10_photos_for_target"] is None
    assert data_scaling.log_fit([10, 100], [0.3, 0.29])["log10_photos_for_target"] is None
    assert data_scaling.log_fit([10, 10], [0.3, 0.4]) is None
    with pytest.raises(ValueError, match="NAME=DIR"):
        data_scaling.parse_set("models")
