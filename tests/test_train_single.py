"""Single photos as flat point maps: COLMAP SIFT, colours at the keypoints, seeded, cached."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
from skimage import data

from sfmaudit.errors import InputError
from sfmaudit.train.samples import UNDECIDED, VISIBLE, SampleSpec, sample_rng
from sfmaudit.train.single import load_singles, single_sample


@pytest.fixture(scope="module")
def photos(tmp_path_factory):
    """Two scikit-image sample photos written as JPEGs."""
    folder = tmp_path_factory.mktemp("single")
    for name in ("astronaut", "coffee"):
        cv2.imwrite(str(folder / f"{name}.jpg"), getattr(data, name)()[..., ::-1])
    return folder


def test_keypoints_become_points_with_colour_and_colmap_descriptors(photos, tmp_path):
    singles = load_singles(photos, tmp_path, max_features=500)
    assert [p.path.name for p in singles] == ["astronaut.jpg", "coffee.jpg"]
    for p in singles:
        # The cap counts locations; COLMAP may give a location two orientations.
        assert 100 < len(p.uv) <= 2 * 500 and p.descriptors.dtype == np.uint8
        assert p.descriptors.shape == (len(p.uv), 128) and p.rgb.shape == (len(p.uv), 3)
        # COLMAP's L1-root SIFT stored as uint8: every descriptor has unit L2 norm x 512.
        norms = np.linalg.norm(p.descriptors.astype(float), axis=1)
        assert np.median(norms) == pytest.approx(512, rel=0.05)
        image = cv2.imread(str(p.path))[..., ::-1]
        col, row = p.uv[:, 0].astype(int), p.uv[:, 1].astype(int)
        np.testing.assert_array_equal(p.rgb, image[row, col])
    assert len(list((tmp_path / "_single").glob("*.npz"))) == 1
    again = load_singles(photos, tmp_path, max_features=500)  # from the cache
    np.testing.assert_array_equal(again[1].descriptors, singles[1].descriptors)


def test_single_sample_is_a_seeded_flat_map_of_the_crop(photos, tmp_path):
    photo = load_singles(photos, tmp_path, max_features=500)[0]
    spec = SampleSpec(size=64, keep_min=1.0)
    a = single_sample(photo, 0, spec, sample_rng(0, 5, 1, 3))
    b = single_sample(photo, 0, spec, sample_rng(0, 5, 1, 3))
    np.testing.assert_array_equal(a.features.channels(), b.features.channels())
    np.testing.assert_array_equal(a.target, b.target)
    fm = a.features
    assert fm.valid.any() and a.target.shape == (3, 64, 64)
    assert set(np.unique(fm.depth[fm.valid])) == {1.0}  # no geometry: one plane
    assert set(np.unique(a.labels)) <= {VISIBLE, UNDECIDED}
    assert ((a.labels == VISIBLE) == fm.valid).all()
    # Each point's colour is the photo's at its keypoint, under the same crop as the target.
    target = (a.target.transpose(1, 2, 0) + 1) / 2 * 255
    diff = np.abs(fm.rgb[fm.valid].astype(float) - target[fm.valid]).mean()
    assert diff < 25  # resampling blurs, but the colours agree


def test_a_folder_without_photos_is_refused(tmp_path):
    with pytest.raises(InputError, match="no photos"):
        load_singles(tmp_path, tmp_path)
