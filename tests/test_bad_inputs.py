"""Bad input: one line naming the file, exit code 2, no traceback, input untouched."""

from __future__ import annotations

import shutil
import sqlite3

import numpy as np
import pycolmap
import pytest
from click.testing import CliRunner
from conftest import make_map, tree_hash

from sfmaudit.cli import main


def _truncate(path, keep=0.6):
    data = path.read_bytes()
    path.write_bytes(data[: int(len(data) * keep)])


def _truncated_points(root):
    _truncate(root / "sparse/0/points3D.bin")
    return "points3D.bin"


def _truncated_images(root):
    _truncate(root / "sparse/0/images.bin")
    return "images.bin"


def _missing_cameras(root):
    (root / "sparse/0/cameras.bin").unlink()
    return "cameras.bin"


def _nan_coordinates(root):
    rec = pycolmap.Reconstruction(str(root / "sparse/0"))
    point = next(iter(rec.points3D.values()))
    point.xyz = np.array([np.nan, 0.0, 1.0])
    rec.write_binary(str(root / "sparse/0"))
    return "points3D.bin"


def _empty_model(root):
    rec = pycolmap.Reconstruction(str(root / "sparse/0"))
    rec.delete_all_points2D_and_points3D()
    rec.write_binary(str(root / "sparse/0"))
    return "points3D.bin"


def _image_missing_from_database(root):
    conn = sqlite3.connect(root / "database.db")
    name = conn.execute("SELECT name FROM images LIMIT 1").fetchone()[0]
    conn.execute("PRAGMA foreign_keys = OFF")
    conn.execute("DELETE FROM images WHERE name = ?", (name,))
    conn.commit()
    conn.close()
    return "database.db"


def _not_a_model(root):
    shutil.rmtree(root / "sparse")
    (root / "notes.txt").write_text("hello")
    return root.name


def _unreadable_database(root):
    (root / "database.db").write_bytes(b"\x00garbage" * 512)
    return "database.db"


def _descriptor_out_of_range(root):
    conn = sqlite3.connect(root / "database.db")
    image_id, rows, data = conn.execute("SELECT image_id, rows, data FROM descriptors").fetchone()
    conn.execute(
        "UPDATE descriptors SET rows = ?, data = ? WHERE image_id = ?",
        (rows // 2, data[: (rows // 2) * 128], image_id),
    )
    conn.commit()
    conn.close()
    return "database.db"


BREAKAGES = [
    _truncated_points,
    _truncated_images,
    _missing_cameras,
    _nan_coordinates,
    _empty_model,
    _image_missing_from_database,
    _not_a_model,
    _unreadable_database,
    _descriptor_out_of_range,
]


@pytest.mark.parametrize("breakage", BREAKAGES, ids=lambda f: f.__name__.strip("_"))
@pytest.mark.parametrize("command", ["info", "strip"])
def test_bad_input_exits_2_with_one_line_naming_the_file(tmp_path, breakage, command):
    root = make_map(tmp_path / "project")
    named = breakage(root)
    before = tree_hash(root)
    args = [command, str(root)]
    args += [str(tmp_path / "out"), "--strip", "color"] if command == "strip" else []
    result = CliRunner().invoke(main, args)
    assert result.exit_code == 2, result.output
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("sfmaudit: error: "), result.stderr
    assert named in lines[0]
    assert "Traceback" not in result.output + result.stderr
    assert tree_hash(root) == before
    assert not (tmp_path / "out").exists()


def test_a_missing_path_is_a_one_line_error(tmp_path):
    result = CliRunner().invoke(main, ["info", str(tmp_path / "nowhere")])
    assert result.exit_code == 2 and "no such file" in result.stderr


def test_info_reports_the_map_and_leaves_it_untouched(tmp_path):
    root = make_map(tmp_path / "project", photos=True)
    before = tree_hash(root)
    result = CliRunner().invoke(main, ["info", str(root)])
    assert result.exit_code == 0, result.output
    for word in ("points3D", "400", "SIMPLE_RADIAL", "colour", "SIFT", "6 of 6", "track length"):
        assert word in result.output
    assert tree_hash(root) == before


def test_info_says_plainly_when_there_is_no_database(tmp_path):
    root = make_map(tmp_path / "project", database=False, colours=False)
    result = CliRunner().invoke(main, ["info", "--json", str(root)])
    assert result.exit_code == 0, result.output
    import json

    facts = json.loads(result.stdout)
    want = {"color": False, "descriptors": False, "keypoint_shapes": False, "photos": 0}
    assert facts["attributes"] == want
    assert any("no database" in n for n in facts["notes"])
