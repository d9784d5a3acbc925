"""Strip: composable in memory, and a written release model that pycolmap reads back."""

from __future__ import annotations

import numpy as np
import pycolmap
import pytest
from click.testing import CliRunner
from conftest import load, make_map, tree_hash

from sfmaudit import database as db
from sfmaudit.cli import main
from sfmaudit.strip import StripSpec, strip, subsample


def test_strip_spec_parses_and_composes_items():
    spec = StripSpec.parse(["color", "sift,keep=0.5"], keep=0.5, seed=3)
    assert (spec.color, spec.sift, spec.keep, spec.seed) == (True, True, 0.25, 3)
    assert spec.label == "no color, no sift, keep 25%"
    for bad in (["colour-ish"], ["keep=x"], ["keep=0"], ["keep=1.5"]):
        with pytest.raises(ValueError):
            StripSpec.parse(bad)


def test_subsample_is_seeded_and_exact():
    a, b, c = subsample(1000, 0.2, 1), subsample(1000, 0.2, 1), subsample(1000, 0.2, 2)
    assert len(a) == 200 and np.array_equal(a, b) and not np.array_equal(a, c)
    assert np.all(np.diff(a) > 0)


def test_strip_in_memory_removes_attributes_and_keeps_tracks_consistent(tmp_path):
    sfm = load(make_map(tmp_path / "m"))
    out = strip(sfm, StripSpec(color=True, keep=0.5, seed=1))
    assert out.rgb is None and out.descriptors is not None and sfm.rgb is not None
    assert out.num_points == round(0.5 * sfm.num_points)
    assert out.attributes == ("z", "D")
    index = {p: i for i, p in enumerate(sfm.point3D_ids)}
    for j in range(0, out.num_points, 17):
        i = index[out.point3D_ids[j]]
        a = slice(out.track_offsets[j], out.track_offsets[j + 1])
        b = slice(sfm.track_offsets[i], sfm.track_offsets[i + 1])
        assert np.array_equal(out.track_image_ids[a], sfm.track_image_ids[b])
        assert np.array_equal(out.track_point2D_idxs[a], sfm.track_point2D_idxs[b])
        assert np.array_equal(out.descriptors[j], sfm.descriptors[i])
    twice = strip(strip(sfm, StripSpec(keep=0.5)), StripSpec(sift=True))
    assert twice.descriptors is None and twice.rgb is not None


@pytest.mark.parametrize("fmt", ["bin", "txt"])
def test_strip_command_writes_a_model_that_reads_back_as_kept(tmp_path, fmt):
    src = make_map(tmp_path / "m", fmt=fmt)
    before = tree_hash(src)
    out = tmp_path / "release"
    result = CliRunner().invoke(
        main, ["strip", str(src), str(out), "--strip", "color", "--strip", "sift", "--keep", "0.5"]
    )
    assert result.exit_code == 0, result.output
    assert tree_hash(src) == before
    rec = pycolmap.Reconstruction(str(out))
    original = load(src)
    kept = strip(original, StripSpec(color=True, sift=True, keep=0.5))
    assert sorted(rec.points3D.keys()) == sorted(kept.point3D_ids.tolist())
    assert (out / f"points3D.{fmt}").is_file()
    again = load(out)
    assert again.rgb is None and again.descriptors is None
    np.testing.assert_allclose(again.xyz, kept.xyz)
    assert db.count_rows(out / "database.db", "descriptors") == 0
    assert db.count_rows(out / "database.db", "keypoints") == len(rec.images)


def test_strip_keeps_descriptors_when_only_colour_goes(tmp_path):
    src = make_map(tmp_path / "m")
    out = tmp_path / "release"
    result = CliRunner().invoke(main, ["strip", str(src), str(out), "--strip", "color"])
    assert result.exit_code == 0, result.output
    again, original = load(out), load(src)
    assert again.rgb is None
    np.testing.assert_array_equal(again.descriptors, original.descriptors)


def test_strip_refuses_a_non_empty_output_and_output_inside_the_input(tmp_path):
    src = make_map(tmp_path / "m")
    (tmp_path / "full").mkdir()
    (tmp_path / "full" / "x").write_text("keep me")
    for out in (tmp_path / "full", src / "stripped"):
        result = CliRunner().invoke(main, ["strip", str(src), str(out), "--strip", "sift"])
        assert result.exit_code == 2
        assert "Traceback" not in result.output
    assert (tmp_path / "full" / "x").read_text() == "keep me"
    assert not (src / "stripped").exists()


def test_strip_rejects_an_unknown_attribute_as_usage_error(tmp_path):
    src = make_map(tmp_path / "m")
    result = CliRunner().invoke(main, ["strip", str(src), str(tmp_path / "o"), "--strip", "pose"])
    assert result.exit_code == 2 and "unknown strip" in result.output


def test_a_subsample_ships_no_descriptor_of_the_keypoints_it_dropped(tmp_path):
    import sqlite3

    root = make_map(tmp_path / "map", num_points=400, photos=False)
    out = tmp_path / "out"
    result = CliRunner().invoke(main, ["strip", str(root), str(out), "--keep", "0.25"])
    assert result.exit_code == 0, result.output
    kept = load(out)
    pairs = zip(kept.track_image_ids, kept.track_point2D_idxs, strict=True)
    observed = {(int(i), int(k)) for i, k in pairs}
    names = {im.name: i for i, im in kept.images.items()}
    conn = sqlite3.connect(out / "database.db")
    db_names = dict(conn.execute("SELECT image_id, name FROM images"))
    nonzero = set()
    for db_id, rows, cols, data in conn.execute(
        "SELECT image_id, rows, cols, data FROM descriptors"
    ):
        table = np.frombuffer(data, np.uint8).reshape(rows, cols)
        image_id = names[db_names[db_id]]
        nonzero |= {(image_id, int(r)) for r in np.flatnonzero(table.any(axis=1))}
    conn.close()
    assert nonzero and nonzero <= observed  # only the kept points' observations keep appearance
    assert kept.descriptors is not None and kept.descriptors.any(axis=1).all()
