"""Map readers and feature stores as plug-ins: a toy format found, loaded, described and
stripped like a COLMAP map; the COLMAP reader's release round trip; the database store."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pycolmap
import pytest
from click.testing import CliRunner
from conftest import make_map

from sfmaudit import database as db
from sfmaudit.cli import main
from sfmaudit.colmap_io import ColmapModel, ImageArrays, PointArrays, read_model, read_points3D
from sfmaudit.errors import InputError
from sfmaudit.features import STORES, ColmapDatabase, open_store
from sfmaudit.files import atomic_write
from sfmaudit.readers import READERS, ColmapReader, ReleaseEdits, reader_of
from sfmaudit.sfmmap import build_map, choose_track_elements, load_map
from sfmaudit.source import open_source
from sfmaudit.strip import StripSpec, release_size, strip, write_stripped
from sfmaudit.utility import database_descriptors, sift_settings_from_database

TOY = "toy.json"


class ToyReader:
    """A whole map in one JSON file: what a new format's reader is (one class, one line)."""

    name = "toy"
    formats = ("json",)

    def detect(self, folder: Path) -> tuple[Path, str] | None:
        """The folder itself, when it holds toy.json."""
        return (folder, "json") if (folder / TOY).is_file() else None

    def load(self, source, seed: int = 0, read_descriptors: bool = True):
        """The JSON's arrays through the same checks and feature store as a COLMAP model."""
        doc = json.loads((source.model_dir / TOY).read_text())
        cameras = {
            c["id"]: pycolmap.Camera(
                model=c["model"], width=c["w"], height=c["h"], params=c["params"], camera_id=c["id"]
            )
            for c in doc["cameras"]
        }
        im = doc["images"]
        images = ImageArrays(
            image_ids=np.asarray(im["ids"], np.int64),
            camera_ids=np.asarray(im["cameras"], np.int64),
            quaternions=np.asarray(im["q"], np.float64).reshape(-1, 4),
            translations=np.asarray(im["t"], np.float64).reshape(-1, 3),
            names=[n.encode() for n in im["names"]],
            points2D_offsets=np.asarray(im["offsets"], np.int64),
            points2D_xy=np.asarray(im["xy"], np.float32).reshape(-1, 2),
            points2D_point3D_ids=np.asarray(im["point3D_ids"], np.int64),
        )
        pt = doc["points"]
        points = PointArrays(
            point3D_ids=np.asarray(pt["ids"], np.int64),
            xyz=np.asarray(pt["xyz"], np.float64).reshape(-1, 3),
            rgb=np.asarray(pt["rgb"], np.uint8).reshape(-1, 3),
            error=np.asarray(pt["error"], np.float64),
            track_offsets=np.asarray(pt["offsets"], np.int64),
            track_image_ids=np.asarray(pt["image_ids"], np.int64),
            track_point2D_idxs=np.asarray(pt["idxs"], np.int64),
        )
        model = ColmapModel(source.model_dir, "json", cameras, images)
        return build_map(source, model, points, seed, read_descriptors=read_descriptors)

    def write_release(self, source, stripped, edits: ReleaseEdits, folder: Path) -> None:
        """The JSON with only the kept points (black without colour), the database as is."""
        doc = json.loads((source.model_dir / TOY).read_text())
        pt = doc["points"]
        keep = np.isin(pt["ids"], edits.point3D_ids)
        lengths = np.diff(pt["offsets"])
        elements = np.repeat(keep, lengths)
        pt["ids"] = np.asarray(pt["ids"])[keep].tolist()
        pt["xyz"] = np.asarray(pt["xyz"])[keep].tolist()
        pt["rgb"] = (np.asarray(pt["rgb"])[keep] * (not edits.drop_color)).tolist()
        pt["error"] = np.asarray(pt["error"])[keep].tolist()
        pt["offsets"] = np.concatenate([[0], np.cumsum(lengths[keep])]).tolist()
        pt["image_ids"] = np.asarray(pt["image_ids"])[elements].tolist()
        pt["idxs"] = np.asarray(pt["idxs"])[elements].tolist()
        atomic_write(folder / TOY, json.dumps(doc))
        if source.database is not None:
            shutil.copyfile(source.database, folder / "database.db")

    def model_bytes(self, folder: Path) -> int:
        """The JSON's size."""
        return (folder / TOY).stat().st_size


def _to_toy(model_dir: Path, out: Path) -> Path:
    """A COLMAP model rewritten as toy.json in `out`."""
    model, points = read_model(model_dir, "bin"), read_points3D(model_dir, "bin")
    im = model.images
    doc = {
        "cameras": [
            {"id": i, "model": c.model.name, "w": c.width, "h": c.height, "params": list(c.params)}
            for i, c in model.cameras.items()
        ],
        "images": {
            "ids": im.image_ids.tolist(),
            "cameras": im.camera_ids.tolist(),
            "q": im.quaternions.tolist(),
            "t": im.translations.tolist(),
            "names": [n.decode() for n in im.names],
            "offsets": im.points2D_offsets.tolist(),
            "xy": im.points2D_xy.tolist(),
            "point3D_ids": im.points2D_point3D_ids.tolist(),
        },
        "points": {
            "ids": points.point3D_ids.tolist(),
            "xyz": points.xyz.tolist(),
            "rgb": points.rgb.tolist(),
            "error": points.error.tolist(),
            "offsets": points.track_offsets.tolist(),
            "image_ids": points.track_image_ids.tolist(),
            "idxs": points.track_point2D_idxs.tolist(),
        },
    }
    out.mkdir(parents=True)
    (out / TOY).write_text(json.dumps(doc))
    return out


@pytest.fixture
def toy(tmp_path, monkeypatch):
    """A COLMAP project and the same map in the toy format (with its database), the toy
    reader registered after COLMAP's."""
    monkeypatch.setitem(READERS, ToyReader.name, ToyReader())
    project = make_map(tmp_path / "colmap")
    folder = _to_toy(project / "sparse" / "0", tmp_path / "toy")
    shutil.copyfile(project / "database.db", folder / "database.db")
    return project, folder


def _load(spec, **kwargs):
    with open_source(spec, progress=False) as source:
        return source, load_map(source, **kwargs)


def _info(spec) -> dict:
    result = CliRunner().invoke(main, ["info", str(spec), "--json"])
    assert result.exit_code == 0, result.output
    return json.loads(result.stdout)


def test_colmap_is_the_first_reader_and_the_database_the_first_store():
    assert list(READERS)[0] == "colmap" and list(STORES)[0] == "colmap"


def test_a_registered_reader_is_detected_loaded_and_described(toy):
    project, folder = toy
    source, sfm = _load(folder)
    assert (source.reader, source.model_format, source.model_dir) == ("toy", "json", folder)
    assert source.database == folder / "database.db"
    _, ref = _load(project)
    np.testing.assert_array_equal(sfm.point3D_ids, ref.point3D_ids)
    np.testing.assert_array_equal(sfm.descriptors, ref.descriptors)  # through the store
    assert sfm.attributes == ref.attributes == ("z", "D", "C")
    facts, want = _info(folder), _info(project)
    assert facts["model_format"] == "json" and want["model_format"] == "bin"
    same = ("points3D", "registered_images", "cameras", "attributes", "track_length")
    assert {k: facts[k] for k in same} == {k: want[k] for k in same}
    assert facts["resolved"]["model"] == f"{folder} (json)"


def test_a_registered_reader_writes_its_release(toy, tmp_path):
    _, folder = toy
    _, sfm = _load(folder)
    out = tmp_path / "out"
    write_stripped(sfm, StripSpec(color=True, keep=0.5, seed=1), out)
    assert sorted(p.name for p in out.iterdir()) == ["database.db", TOY]
    _, back = _load(out)
    assert back.num_points == round(sfm.num_points * 0.5) and back.rgb is None
    assert release_size(sfm, None) == {
        "model_bytes": (folder / TOY).stat().st_size,
        "database_bytes": (folder / "database.db").stat().st_size,
    }
    black = release_size(sfm, StripSpec(color=True))  # written to a scratch folder
    assert 0 < black["model_bytes"] < (folder / TOY).stat().st_size


def test_colmap_rules_keep_their_words_beside_other_readers(toy, tmp_path):
    (tmp_path / "partial").mkdir()
    (tmp_path / "partial" / "cameras.bin").write_bytes(b"")
    with pytest.raises(InputError) as err:
        _load(tmp_path / "partial")
    assert err.value.problem.startswith("missing (found cameras.bin; cameras, images and")
    (tmp_path / "empty").mkdir()
    with pytest.raises(InputError) as err:
        _load(tmp_path / "empty")
    assert err.value.problem.startswith("not a COLMAP model: no cameras.bin/cameras.txt")


def test_the_colmap_reader_round_trips_a_release(tmp_path):
    source, sfm = _load(make_map(tmp_path / "m", num_points=300))
    stripped = strip(sfm, StripSpec(color=True, keep=0.3, seed=2))
    edits = ReleaseEdits(
        stripped.point3D_ids,
        drop_color=True,
        drop_descriptors=False,
        drop_shapes=True,
        observed_only=True,
    )
    out = tmp_path / "release"
    out.mkdir()
    reader = reader_of(source)
    assert isinstance(reader, ColmapReader)
    reader.write_release(source, stripped, edits, out)
    assert reader.detect(out) == (out, "bin")
    files = [out / f"{n}.bin" for n in ("cameras", "images", "points3D")]
    assert reader.model_bytes(out) == sum(f.stat().st_size for f in files)
    assert read_model(out, "bin").images.names == read_model(source.model_dir, "bin").images.names
    _, back = _load(out)
    np.testing.assert_array_equal(back.point3D_ids, stripped.point3D_ids)
    np.testing.assert_array_equal(back.xyz, stripped.xyz)
    assert back.rgb is None and back.descriptors is not None and back.keypoints is None
    assert db.keypoint_columns(out / "database.db") == 2  # positions only
    # Only the kept points' observations keep their descriptor rows.
    by_name = db.read_images(out / "database.db")
    shipped = db.read_descriptors(out / "database.db")
    for image_id, image in stripped.images.items():
        rows = shipped[by_name[image.name].image_id].any(1)
        seen = np.unique(stripped.track_point2D_idxs[stripped.track_image_ids == image_id])
        np.testing.assert_array_equal(np.flatnonzero(rows), seen)


def test_the_database_store_serves_what_database_py_reads(tmp_path):
    source, sfm = _load(make_map(tmp_path / "m"))
    path = source.database
    store = open_store(path)
    assert isinstance(store, ColmapDatabase) and store.path == path
    assert store.image_ids() == {n: r.image_id for n, r in db.read_images(path).items()}
    whole = db.read_descriptors(path)
    streamed = dict(store.iter_descriptors(sorted(whole)))
    assert streamed.keys() == whole.keys()
    for image_id, table in whole.items():
        np.testing.assert_array_equal(streamed[image_id], table)
    assert store.descriptor_counts() == {i: len(t) for i, t in whole.items()}
    # The map's one descriptor per point is the store's row of each point's chosen element.
    chosen = choose_track_elements(sfm.track_offsets, 0)
    to_db = {i: store.image_ids()[im.name] for i, im in sfm.images.items()}
    ids = np.asarray([to_db[i] for i in sfm.track_image_ids[chosen].tolist()])
    idxs = sfm.track_point2D_idxs[chosen]
    np.testing.assert_array_equal(store.element_descriptors(ids, idxs), sfm.descriptors)
    np.testing.assert_array_equal(
        store.element_descriptors(ids, idxs), db.read_keypoint_descriptors(path, ids, idxs)
    )
    kp, desc = store.image_features(int(ids[0]))
    np.testing.assert_array_equal(desc, whole[int(ids[0])])
    assert kp.shape[0] == desc.shape[0] and store.keypoint_counts() == db.keypoint_counts(path)
    assert store.has_shapes() == (db.keypoint_columns(path) in (4, 6))
    assert store.extraction_settings() == sift_settings_from_database(path)
    elements = database_descriptors(sfm)
    every = np.asarray([to_db[i] for i in sfm.track_image_ids.tolist()])
    np.testing.assert_array_equal(
        elements.lookup(sfm.track_image_ids, sfm.track_point2D_idxs),
        db.read_keypoint_descriptors(path, every, sfm.track_point2D_idxs),
    )


def test_a_file_no_store_recognises_reads_as_a_database_as_before(tmp_path):
    bad = tmp_path / "database.db"
    bad.write_bytes(b"not sqlite at all, long enough to have a header")
    store = open_store(bad)
    assert isinstance(store, ColmapDatabase)
    with pytest.raises(InputError, match="not a readable SQLite database"):
        store.image_ids()
    assert open_store(None) is None


def test_atomic_write_replaces_whole_files(tmp_path):
    path = tmp_path / "a.json"
    atomic_write(path, "one")
    atomic_write(path, b"two")
    assert path.read_text() == "two" and [p.name for p in tmp_path.iterdir()] == ["a.json"]
