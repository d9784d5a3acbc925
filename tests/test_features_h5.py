"""hloc's features.h5 beside a COLMAP model: found as database.db is, SIFT read as COLMAP's
uint8 (the conversion measured against pycolmap's own extraction), other descriptors reported
and never read as SIFT, h5py's absence one line naming the extra."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import pycolmap
import pytest
from conftest import make_map, run_cli

from sfmaudit.errors import InputError
from sfmaudit.features import STORES, SiftSettings, open_store
from sfmaudit.features_h5 import HlocFeatures, sift_form, to_colmap
from sfmaudit.sfmmap import choose_track_elements, load_map
from sfmaudit.source import open_source

h5py = pytest.importorskip("h5py")
ROOM = Path(__file__).resolve().parents[1] / "examples" / "room" / "images" / "view_000.jpg"
EPS = 1e-6


def _sift(photo: Path, normalization: str) -> tuple[np.ndarray, np.ndarray]:
    """pycolmap's float SIFT of a photo (what hloc's extractors/dog.py calls)."""
    bitmap = pycolmap.Bitmap.read(str(photo), False)
    grey = np.ascontiguousarray(bitmap.to_array().squeeze())
    options = SiftSettings().options(2048)
    options.sift.normalization = getattr(pycolmap.Normalization, normalization)
    with pytest.warns(DeprecationWarning):  # pycolmap.Sift: what hloc uses
        sift = pycolmap.Sift(options, pycolmap.Device.cpu)
    return sift.extract(grey)


def _hloc_rootsift(x: np.ndarray) -> np.ndarray:
    """hloc's sift_to_rootsift (extractors/dog.py), applied to what pycolmap returns."""
    x = x / (np.linalg.norm(x, ord=1, axis=-1, keepdims=True) + EPS)
    x = np.sqrt(x.clip(min=EPS))
    return x / (np.linalg.norm(x, axis=-1, keepdims=True) + EPS)


def test_hloc_sift_converts_to_exactly_colmaps_uint8():
    """The measurement behind to_colmap: hloc's stored SIFT of a photo against the uint8
    descriptors COLMAP's own extractor writes to database.db for the same keypoints."""
    keypoints, root = _sift(ROOM, "L1_ROOT")
    bitmap = pycolmap.Bitmap.read(str(ROOM), False)
    extractor = pycolmap.FeatureExtractor.create(SiftSettings().options(2048), pycolmap.Device.cpu)
    colmap_kp, colmap_desc = extractor.extract(bitmap)
    colmap = np.asarray(colmap_desc.data, np.uint8).reshape(-1, 128)
    assert len(colmap) == len(root) > 100
    assert np.allclose([(k.x, k.y) for k in colmap_kp], keypoints[:, :2])  # same keypoints
    assert np.array_equal(np.clip(np.round(512 * root), 0, 255), colmap)  # pycolmap's: RootSIFT
    stored = _hloc_rootsift(root).T.astype(np.float16).T  # hloc: rooted again, half floats
    assert sift_form(stored.astype(np.float32)) == "rootsift-twice"
    assert np.array_equal(to_colmap(stored, "rootsift-twice"), colmap)
    naive = np.clip(np.round(512 * stored.astype(np.float64)), 0, 255)  # read as RootSIFT
    assert np.abs(naive - colmap).mean() > 5  # ... which would be wrong by ~12 levels
    _, plain = _sift(ROOM, "L2")  # hloc's "sift" descriptor option: L2-normalised
    assert sift_form(plain) == "sift" and sift_form(root) == "rootsift"
    # pycolmap rounds to 1/512 before hloc stores L2 rows: their root is coarse near 0.
    assert np.abs(to_colmap(plain, "sift").astype(int) - colmap).max() <= 8


def _write_features(project: Path, path: Path, descriptors, *, shapes=True, attrs=None) -> None:
    """features.h5 as hloc writes it for the model's images: keypoints N x 2 (pixel centres at
    integers), descriptors D x N, scores, scales and oris (degrees), all float16."""
    rec = pycolmap.Reconstruction(str(project / "sparse" / "0"))
    rng = np.random.default_rng(0)
    with h5py.File(path, "w") as f:
        f.attrs.update(attrs or {})
        for image in rec.images.values():
            xy = np.array([p.xy for p in image.points2D]) - 0.5
            n = len(xy)
            group = f.create_group(image.name)
            group.create_dataset("keypoints", data=xy.astype(np.float16))
            group.create_dataset("descriptors", data=descriptors(n).T.astype(np.float16))
            group.create_dataset("scores", data=np.zeros(n, np.float16))
            if shapes:
                group.create_dataset("scales", data=rng.uniform(1, 4, n).astype(np.float16))
                group.create_dataset("oris", data=rng.uniform(-180, 180, n).astype(np.float16))


@pytest.fixture(scope="module")
def room_sift():
    """hloc-stored SIFT rows of a real photo (twice-rooted, float32) and their uint8."""
    _, root = _sift(ROOM, "L1_ROOT")
    stored = _hloc_rootsift(root)
    return stored, np.clip(np.round(512 * root), 0, 255).astype(np.uint8)


def test_an_hloc_features_h5_beside_a_colmap_model_is_read(tmp_path, room_sift):
    stored, colmap = room_sift
    project = make_map(tmp_path / "m", num_points=300)
    (project / "database.db").unlink()  # hloc's database.db keeps no descriptors anyway
    rows = lambda n: stored[np.arange(n) % len(stored)]  # noqa: E731
    _write_features(project, project / "features.h5", rows)
    with open_source(project / "sparse" / "0", progress=False) as source:
        assert source.features == (project / "features.h5").absolute()
        store = open_store(source.features)
        assert isinstance(store, HlocFeatures)
        sfm = load_map(source)
    assert sfm.attributes == ("z", "D", "C") and sfm.keypoints is not None
    # Each point's descriptor is COLMAP's uint8 of its chosen keypoint's row.
    chosen = choose_track_elements(sfm.track_offsets, 0)
    want = colmap[sfm.track_point2D_idxs[chosen] % len(stored)]
    assert np.abs(sfm.descriptors.astype(int) - want).max() <= 1  # float16 storage
    image_id = next(iter(sfm.images))
    found = sfm.keypoints.read(sfm, image_id)
    np.testing.assert_allclose(found.xy, sfm.images[image_id].points2D_xy, atol=0.2)
    info = json.loads(run_cli("info", project, "--json").out)
    features = info["features"]
    assert features["descriptors"] == "SIFT (rootsift-twice)" and features["read_as_sift"]
    assert features["descriptor_dtype"] == "float16" and features["keypoint_shapes"]
    assert info["resolved"]["features"] == str((project / "features.h5").absolute())


def test_a_database_given_by_hand_wins_over_a_features_h5(tmp_path, room_sift):
    stored, _ = room_sift
    project = make_map(tmp_path / "m", num_points=200)
    _write_features(project, project / "features.h5", lambda n: stored[np.arange(n) % 50])
    with open_source(project, database=project / "database.db", progress=False) as source:
        assert source.features is None


@pytest.mark.parametrize(
    ("name", "attrs", "dims", "signed", "kind"),
    [
        ("features.h5", {}, 256, True, "256-d"),  # SuperPoint's size
        ("features.h5", {}, 128, True, "learned (signed)"),  # DISK / ALIKED: signed, 128-d
        ("features.h5", {"extractor": "aliked-n16"}, 128, False, "aliked"),
        ("feats-disk.h5", {}, 128, False, "disk"),
    ],
)
def test_other_descriptors_are_reported_and_never_read_as_sift(
    tmp_path, name, attrs, dims, signed, kind
):
    project = make_map(tmp_path / "m", num_points=200)
    rng = np.random.default_rng(1)

    def rows(n):
        d = rng.normal(size=(n, dims)) if signed else rng.random((n, dims))
        return d / np.linalg.norm(d, axis=1, keepdims=True)

    _write_features(project, project / name, rows, attrs=attrs, shapes=False)
    store = open_store(project / name)
    assert isinstance(store, HlocFeatures)
    assert store.kind[0] == kind and store.kind[1] is not None
    assert store.descriptor_counts() == {} and not store.has_shapes()
    if name == "features.h5":
        (project / "database.db").unlink()
        info = json.loads(run_cli("info", project, "--json").out)
        assert not info["attributes"]["descriptors"] and not info["features"]["read_as_sift"]
        assert any("present but unread" in n for n in info["notes"])


def test_h5py_missing_is_one_line_naming_the_extra(tmp_path, monkeypatch, room_sift):
    stored, _ = room_sift
    path = tmp_path / "features.h5"
    with h5py.File(path, "w") as f:
        f.create_group("a.jpg").create_dataset("keypoints", data=np.zeros((1, 2)))
    monkeypatch.setitem(sys.modules, "h5py", None)  # import h5py now raises ImportError
    store = open_store(path)
    assert isinstance(store, HlocFeatures)  # found by its signature, without h5py
    with pytest.raises(InputError, match=r"needs h5py: pip install 'sfmaudit\[hloc\]'"):
        store.image_ids()


def test_a_corrupt_features_h5_is_one_line_and_exit_2(tmp_path):
    project = make_map(tmp_path / "m", num_points=100)
    (project / "database.db").unlink()
    (project / "features.h5").write_bytes(b"\x89HDF\r\n\x1a\n" + b"\0" * 200)
    result = run_cli("info", project)
    assert result.code == 2 and len(result.err.strip().splitlines()) == 1
    assert "features.h5: not a readable features.h5" in result.err


def test_the_hloc_store_is_registered():
    assert list(STORES)[:2] == ["colmap", "hloc"] and "opensfm" in STORES
