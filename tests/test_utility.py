"""Localisation utility: held-out queries against map variants, on the bundled example map."""

from __future__ import annotations

import json

import numpy as np
import pytest
from conftest import EXAMPLE

from sfmaudit import database as db
from sfmaudit import utility as u
from sfmaudit.errors import InputError
from sfmaudit.sfmmap import SfmMap, load_map
from sfmaudit.source import open_source
from sfmaudit.strip import StripSpec, strip

QUERIES = 5  # a seeded handful keeps this file to seconds; bench/utility.py checks all 24


@pytest.fixture(scope="module")
def room():
    """The example map, its database descriptors, inferred SIFT options and a few queries."""
    with open_source(EXAMPLE, progress=False) as source:
        sfm = load_map(source)
        settings = u.sift_settings_from_database(source.database)
        descriptors = u.database_descriptors(sfm)
    return sfm, descriptors, settings, u.queries_from_map(sfm, QUERIES, seed=0)


def _metric_scale(sfm: SfmMap) -> float:
    """Metres per map unit from the true camera centres in poses_gt.json."""
    truth = json.loads((EXAMPLE / "poses_gt.json").read_text())["images"]
    return u.metric_scale(sfm, {e["name"]: np.asarray(e["cam_from_world"]) for e in truth})


def _evaluate(sfm, queries, descriptors, settings, scale=None):
    return u.evaluate_utility(sfm, queries, descriptors, scale=scale, seed=0, sift=settings)


def test_query_sift_matches_the_database_bit_for_bit(room):
    sfm, _, settings, queries = room
    assert (settings.first_octave, settings.max_num_orientations) == (0, 1)  # make_example's
    query = queries[0]
    feats = u.extract_query_features(query.photo, settings)
    stored = db.read_descriptors(sfm.source.database)
    row = db.read_images(sfm.source.database)[query.name].image_id
    # The map used a higher peak threshold: its keypoints are a subset of the query's.
    keys = {tuple(k) for k in np.round(feats.keypoints, 3)}
    kps = db.read_keypoints(sfm.source.database, {row})[row]
    assert all(tuple(k) in keys for k in np.round(kps[:, :2].astype(np.float64), 3))
    index = {tuple(k): i for i, k in enumerate(np.round(feats.keypoints, 3))}
    rows = [index[tuple(k)] for k in np.round(kps[:, :2].astype(np.float64), 3)]
    assert np.array_equal(feats.descriptors[rows], stored[row])
    assert u.extract_query_features(query.photo, settings) is feats  # cached for every variant
    few = u.extract_query_features(query.photo, settings, max_keypoints=200)
    assert len(few.keypoints) == 200
    assert {tuple(k) for k in np.round(few.keypoints, 3)} <= keys


def test_every_query_localises_on_the_unstripped_map(room):
    sfm, descriptors, settings, queries = room
    result = _evaluate(sfm, queries, descriptors, settings)
    assert result.reason is None and result.tried == result.localised == QUERIES
    for r in result.results:
        assert r.rotation_deg < 1.0 and r.translation < 0.01 * result.extent, r
    assert result.recall == (1.0, 1.0, 1.0)
    assert (result.points, result.descriptors) == (sfm.num_points, True)
    assert result.observations == int(sfm.track_lengths.sum())
    doc = result.to_dict()
    json.dumps(doc, allow_nan=False)
    assert doc["queries_localised"] == QUERIES and len(doc["per_query"]) == QUERIES
    assert doc["seconds_per_query"] > 0 and doc["extract_seconds_per_query"] > 0


def test_a_variant_without_sift_reports_recall_zero_and_why(room):
    sfm, descriptors, settings, queries = room
    result = _evaluate(strip(sfm, StripSpec(sift=True)), queries, descriptors, settings)
    assert result.recall == (0.0, 0.0, 0.0) and result.localised == 0
    assert result.tried == QUERIES and not result.descriptors
    assert "no SIFT" in result.reason
    doc = result.to_dict()
    json.dumps(doc, allow_nan=False)
    assert doc["median_rotation_deg"] is None and doc["reason"] == result.reason
    no_source = _evaluate(sfm, queries, None, settings)
    assert no_source.recall == (0.0, 0.0, 0.0) and "descriptor source" in no_source.reason


def test_keeping_fewer_points_never_raises_recall(room):
    sfm, descriptors, settings, queries = room
    full = _evaluate(sfm, queries, descriptors, settings)
    few = _evaluate(strip(sfm, StripSpec(keep=0.2)), queries, descriptors, settings)
    assert few.points == round(0.2 * sfm.num_points)
    assert all(a <= b for a, b in zip(few.recall, full.recall, strict=True))
    assert np.mean([r.matches for r in few.results]) < np.mean([r.matches for r in full.results])


class Recording:
    """A descriptor source that remembers every element it was asked for."""

    def __init__(self, inner):
        self.inner, self.asked = inner, []

    def lookup(self, image_ids, point2D_idxs):
        self.asked.append(np.asarray(image_ids).copy())
        return self.inner.lookup(image_ids, point2D_idxs)


def test_the_query_never_reaches_the_matcher(room):
    sfm, descriptors, settings, queries = room
    element_point = np.repeat(np.arange(sfm.num_points), sfm.track_lengths)
    for query in queries[:2]:
        source = Recording(descriptors)
        result = _evaluate(sfm, [query], source, settings)
        (asked,) = source.asked
        assert len(asked) and not (asked == query.image_id).any()
        assert result.localised == 1
        # One descriptor per point still seen twice without the query, and no other point.
        own = sfm.track_image_ids == query.image_id
        seen_by_query = np.bincount(element_point[own], minlength=sfm.num_points)
        assert len(asked) == result.results[0].points
        assert len(asked) == int((sfm.track_lengths - seen_by_query >= 2).sum())
        points, _, _ = u.held_out_points(sfm, query.image_id, np.random.default_rng(0))
        pairs = np.flatnonzero((sfm.track_lengths == 2) & (seen_by_query == 1))
        assert len(pairs) and not np.isin(pairs, points).any()
        # A source that never held the query's descriptors is enough.
        blind = u.ArrayDescriptors.from_elements(
            sfm.track_image_ids[~own],
            sfm.track_point2D_idxs[~own],
            descriptors.lookup(sfm.track_image_ids[~own], sfm.track_point2D_idxs[~own]),
        )
        assert _evaluate(sfm, [query], blind, settings).localised == 1
        with pytest.raises(ValueError):
            blind.lookup(sfm.track_image_ids[own][:1], sfm.track_point2D_idxs[own][:1])


def test_recall_thresholds_are_metric_with_a_scale_and_relative_without(room):
    sfm, descriptors, settings, queries = room
    scale = _metric_scale(sfm)
    metric = _evaluate(sfm, queries[:2], descriptors, settings, scale=scale)
    relative = _evaluate(sfm, queries[:2], descriptors, settings)
    assert [t.label for t in metric.thresholds] == ["0.25 m, 2°", "0.5 m, 5°", "5 m, 10°"]
    assert [t.label for t in relative.thresholds] == [
        "1% of extent, 2°",
        "2.5% of extent, 5°",
        "10% of extent, 10°",
    ]
    # Same seed, same poses: RANSAC is seeded too.
    assert [r.rotation_deg for r in metric.results] == [r.rotation_deg for r in relative.results]
    assert metric.thresholds[0].translation == pytest.approx(0.25 / scale)
    assert relative.thresholds[0].translation == pytest.approx(0.01 * relative.extent)
    doc, rel = metric.to_dict(), relative.to_dict()
    assert doc["recall"][1]["translation_m"] == pytest.approx(0.5)
    assert rel["recall"][1]["translation_m"] is None
    assert rel["recall"][1]["translation_rel"] == pytest.approx(0.025)
    assert doc["median_translation_m"] == pytest.approx(doc["median_translation"] * scale, 1e-4)
    # The room is about 3 m across: the camera arc's extent in metres says the scale is right.
    assert 1.5 < metric.extent * scale < 3.5
    with pytest.raises(ValueError):
        _evaluate(sfm, queries[:1], descriptors, settings, scale=0.0)


def test_matcher_keeps_mutual_unambiguous_pairs(monkeypatch):
    rng = np.random.default_rng(0)
    points = rng.integers(0, 120, (300, 128)).astype(np.uint8)
    points[1] = points[0]  # two identical points: the ratio test must reject both
    query = np.clip(points[[0, 5, 7, 9]].astype(int) + rng.integers(-3, 4, (4, 128)), 0, 255)
    matches = u.match_descriptors(query.astype(np.uint8), points)
    assert matches.tolist() == [[1, 5], [2, 7], [3, 9]]
    monkeypatch.setattr(u, "_MATCH_BLOCK_FLOATS", 4 * 7)  # blocks of 7 points
    assert np.array_equal(u.match_descriptors(query.astype(np.uint8), points), matches)
    assert u.match_descriptors(query[:0].astype(np.uint8), points).shape == (0, 2)


def test_pose_errors_rotation_and_centre():
    angle = np.radians(3.0)
    rot = np.array(
        [[np.cos(angle), -np.sin(angle), 0], [np.sin(angle), np.cos(angle), 0], [0, 0, 1]]
    )
    truth = np.hstack([np.eye(3), [[0.0], [0.0], [1.0]]])
    estimate = np.hstack([rot, -rot @ np.array([[0.3], [0.4], [-1.0]])])
    deg, dist = u.pose_errors(estimate, truth)
    assert deg == pytest.approx(3.0) and dist == pytest.approx(0.5)


def test_database_descriptor_reads_match_the_whole_table_reads(room, tmp_path):
    sfm, descriptors, _, _ = room
    path = sfm.source.database
    tables = db.read_descriptors(path)
    ids = np.array([3, 1, 3, 2])
    idxs = np.array([5, 0, 7, 11])
    got = db.read_keypoint_descriptors(path, ids, idxs)
    assert np.array_equal(got, np.stack([tables[i][k] for i, k in zip(ids, idxs, strict=True)]))
    with pytest.raises(InputError, match="keypoint 100000"):
        db.read_keypoint_descriptors(path, np.array([1]), np.array([100000]))
    with pytest.raises(InputError, match="no SIFT descriptors for image_id 9999"):
        db.read_keypoint_descriptors(path, np.array([9999]), np.array([0]))
    counts = db.keypoint_counts(path)
    assert counts[1] == len(tables[1])
    # Model image ids map to database rows by name, whatever their numbering.
    first = slice(sfm.track_offsets[0], sfm.track_offsets[1])
    element = descriptors.lookup(sfm.track_image_ids[first], sfm.track_point2D_idxs[first])
    name = sfm.images[int(sfm.track_image_ids[first][0])].name
    row = db.read_images(path)[name].image_id
    assert np.array_equal(element[0], tables[row][sfm.track_point2D_idxs[first][0]])


def test_queries_are_a_seeded_sample_of_the_photos(room):
    sfm = room[0]
    every = u.queries_from_map(sfm)
    assert len(every) == len(sfm.images)
    a, b = u.queries_from_map(sfm, 6, seed=1), u.queries_from_map(sfm, 6, seed=1)
    assert [q.image_id for q in a] == [q.image_id for q in b]
    assert [q.image_id for q in a] == sorted(q.image_id for q in a)
    assert [q.image_id for q in u.queries_from_map(sfm, 6, seed=2)] != [q.image_id for q in a]


def test_an_unreadable_photo_is_an_input_error(tmp_path):
    bad = tmp_path / "broken.jpg"
    bad.write_bytes(b"not a jpeg")
    with pytest.raises(InputError, match="cannot read the photo"):
        u.extract_query_features(bad)
    with pytest.raises(InputError):
        u.extract_query_features(tmp_path / "missing.jpg")
