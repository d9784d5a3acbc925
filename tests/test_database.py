"""The database is read strictly read-only, for COLMAP 3.x and 4.x schemas alike."""

from __future__ import annotations

import sqlite3

import numpy as np
import pytest
from conftest import make_map, map_source, tree_hash

from sfmaudit import database as db
from sfmaudit.errors import InputError
from sfmaudit.sfmmap import choose_track_elements, load_map

# The schema COLMAP 3.x (before rigs, frames and typed descriptors) wrote.
COLMAP3_SCHEMA = """
CREATE TABLE cameras (camera_id INTEGER PRIMARY KEY AUTOINCREMENT NOT NULL,
  model INTEGER NOT NULL, width INTEGER NOT NULL, height INTEGER NOT NULL, params BLOB,
  prior_focal_length INTEGER NOT NULL);
CREATE TABLE images (image_id INTEGER PRIMARY KEY AUTOINCREMENT NOT NULL, name TEXT NOT NULL UNIQUE,
  camera_id INTEGER NOT NULL, prior_qw REAL, prior_qx REAL, prior_qy REAL, prior_qz REAL,
  prior_tx REAL, prior_ty REAL, prior_tz REAL);
CREATE TABLE keypoints (image_id INTEGER PRIMARY KEY NOT NULL, rows INTEGER NOT NULL,
  cols INTEGER NOT NULL, data BLOB);
CREATE TABLE descriptors (image_id INTEGER PRIMARY KEY NOT NULL, rows INTEGER NOT NULL,
  cols INTEGER NOT NULL, data BLOB);
CREATE TABLE matches (pair_id INTEGER PRIMARY KEY NOT NULL, rows INTEGER NOT NULL,
  cols INTEGER NOT NULL, data BLOB);
"""


def _to_colmap3(src, dst):
    """Rewrite a 4.x database in the 3.x schema, shuffling image ids to test name matching."""
    old = sqlite3.connect(src)
    new = sqlite3.connect(dst)
    new.executescript(COLMAP3_SCHEMA)
    rows = old.execute("SELECT image_id, name, camera_id FROM images").fetchall()
    remap = {i: 100 + k for k, (i, _, _) in enumerate(reversed(rows))}
    for image_id, name, camera_id in rows:
        new.execute(
            "INSERT INTO images (image_id, name, camera_id) VALUES (?, ?, ?)",
            (remap[image_id], name, camera_id),
        )
    for image_id, r, c, data in old.execute("SELECT image_id, rows, cols, data FROM descriptors"):
        new.execute("INSERT INTO descriptors VALUES (?, ?, ?, ?)", (remap[image_id], r, c, data))
    new.commit()
    new.close()
    old.close()


def test_colmap3_and_colmap4_databases_give_the_same_descriptors(tmp_path):
    root = make_map(tmp_path / "m")
    _to_colmap3(root / "database.db", tmp_path / "old.db")
    new = load_map(map_source(root), seed=5)
    old = load_map(map_source(root, database=tmp_path / "old.db"), seed=5)
    np.testing.assert_array_equal(new.descriptors, old.descriptors)


def test_each_descriptor_comes_from_an_element_of_its_track_chosen_by_the_seed(tmp_path):
    root = make_map(tmp_path / "m")
    sfm = load_map(map_source(root), seed=1)
    tables = db.read_descriptors(root / "database.db")  # synthetic: db ids equal model ids
    chosen = choose_track_elements(sfm.track_offsets, 1)
    for i in range(0, sfm.num_points, 23):
        e = chosen[i]
        assert sfm.track_offsets[i] <= e < sfm.track_offsets[i + 1]
        expected = tables[int(sfm.track_image_ids[e])][sfm.track_point2D_idxs[e]]
        np.testing.assert_array_equal(sfm.descriptors[i], expected)
    again = load_map(map_source(root), seed=1)
    np.testing.assert_array_equal(sfm.descriptors, again.descriptors)
    # The synthesizer gives all observations of a point one descriptor, so compare the choice.
    assert not np.array_equal(chosen, choose_track_elements(sfm.track_offsets, 2))


def test_reading_leaves_the_database_bytes_and_folder_untouched(tmp_path):
    root = make_map(tmp_path / "m")
    before = tree_hash(root)
    load_map(map_source(root))
    db.count_rows(root / "database.db", "keypoints")
    assert tree_hash(root) == before
    assert sorted(p.name for p in root.iterdir()) == ["database.db", "sparse"]


def test_non_sift_descriptors_are_skipped_with_a_note(tmp_path):
    root = make_map(tmp_path / "m")
    path = tmp_path / "aliked.db"
    db.copy_database(root / "database.db", path)
    conn = sqlite3.connect(path)
    conn.execute("UPDATE descriptors SET type = 1")
    conn.commit()
    conn.close()
    sfm = load_map(map_source(root, database=path))
    assert sfm.descriptors is None and any("no SIFT descriptors" in n for n in sfm.notes)


def test_a_database_with_an_unmerged_wal_is_refused_not_misread(tmp_path):
    root = make_map(tmp_path / "m")
    (tmp_path / "m" / "database.db-wal").write_bytes(b"x" * 32)
    with pytest.raises(InputError, match="write-ahead log"):
        db.read_images(root / "database.db")


def test_garbage_and_foreign_databases_raise_input_errors(tmp_path):
    garbage = tmp_path / "garbage.db"
    garbage.write_bytes(b"this is not sqlite" * 100)
    with pytest.raises(InputError, match="garbage.db"):
        db.read_images(garbage)
    foreign = tmp_path / "foreign.db"
    with sqlite3.connect(foreign) as conn:
        conn.execute("CREATE TABLE t (x)")
    with pytest.raises(InputError, match="no 'images' table"):
        db.read_images(foreign)
