"""Re-identification: the shipped embedder, ranks, exact chance, covisible hits, fair controls."""

from __future__ import annotations

import itertools
import json
import math
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest
from conftest import EXAMPLE, REPO, load

from sfmaudit.cascade import load_manifest, sha256_file
from sfmaudit.embedding import (
    ReidNet,
    chance_top_k,
    covisible_hits,
    embed_map_photos,
    gallery_rows,
    load_reid_entry,
    preprocess,
    reid_rank,
    reid_rates,
)
from sfmaudit.errors import InputError
from sfmaudit.render import Crop
from sfmaudit.scores import read_bgr
from sfmaudit.sfmmap import MapImage, SfmMap

MODELS = REPO / "models"
SIZE = 256  # the side the controls are made at, like a scan's reconstructions
BLUR_SIGMA = 6.0  # px at 256


def _has_reid(folder: Path) -> bool:
    """Whether folder's manifest carries a "reid" entry."""
    path = folder / "manifest.json"
    return path.is_file() and "reid" in json.loads(path.read_text())


shipped = pytest.mark.skipif(not _has_reid(MODELS), reason="no reid model shipped")


@pytest.fixture(scope="module")
def net() -> ReidNet:
    """The shipped embedder, one thread."""
    if not _has_reid(MODELS):
        pytest.skip("no reid model shipped")
    return ReidNet(MODELS, threads=1)


@pytest.fixture(scope="module")
def room(net: ReidNet) -> dict:
    """examples/room: map, gallery of its photos, and each photo's centre crop at SIZE."""
    sfm = load(EXAMPLE)
    ids, gallery = embed_map_photos(net, sfm)
    crops = []
    for image_id in ids:
        image = sfm.images[image_id]
        camera = sfm.cameras[image.camera_id]
        rgb = cv2.cvtColor(read_bgr(sfm.photo_path(image)), cv2.COLOR_BGR2RGB)
        crop = Crop.center(camera.width, camera.height, SIZE).apply(rgb)
        crops.append(crop.astype(np.float32) / 255)
    return {"sfm": sfm, "ids": ids, "gallery": gallery, "crops": crops}


# ---------------------------------------------------------------- the shipped model


@shipped
def test_shipped_entry_matches_its_file_and_fits_the_size_budget():
    entry = load_reid_entry(MODELS)
    assert sha256_file(entry.path) == entry.sha256
    assert entry.path.stat().st_size <= 5 * 10**6
    assert (entry.size, entry.dim) == (224, 192)
    parity = entry.meta["parity"]
    assert parity["min_cosine"] >= 0.999 and parity["identical_ranks"]
    # The cascade's manifest reader must not see the reid entry as a model.
    assert {e.net for e in load_manifest(MODELS).entries} <= {"visib", "coarse", "refine"}


def test_embeddings_are_unit_length_and_independent_of_batching(net: ReidNet):
    rng = np.random.default_rng(0)
    images = [
        rng.random((h, w, 3), dtype=np.float32) for h, w in ((300, 400), (224, 224), (90, 60))
    ]
    batched = net.embed(images, batch=3)
    single = np.concatenate([net.embed([im]) for im in images])
    assert batched.shape == (3, 192) and batched.dtype == np.float32
    np.testing.assert_allclose(np.linalg.norm(batched, axis=1), 1, atol=1e-5)
    np.testing.assert_allclose(batched, single, atol=1e-5)
    assert net.embed([]).shape == (0, 192)


def test_uint8_input_embeds_like_its_float_version(net: ReidNet):
    u8 = np.random.default_rng(1).integers(0, 256, (240, 320, 3), dtype=np.uint8)
    a, b = net.embed([u8]), net.embed([u8.astype(np.float32) / 255])
    np.testing.assert_allclose(a, b, atol=1e-6)


# ---------------------------------------------------------------- preprocessing


def test_a_full_photo_is_preprocessed_exactly_as_its_centre_crop():
    photo = np.random.default_rng(2).random((483, 641, 3), dtype=np.float32)
    crop = Crop.center(641, 483, 224).apply(photo)
    assert np.array_equal(preprocess(photo, 224), crop.transpose(2, 0, 1))
    small = np.random.default_rng(3).random((100, 120, 3), dtype=np.float32)  # upscaled
    assert preprocess(small, 224).shape == (3, 224, 224)


@pytest.mark.parametrize("shape", [(64, 64), (64, 64, 4), (0, 64, 3)])
def test_preprocess_refuses_what_is_not_an_rgb_image(shape):
    with pytest.raises(ValueError, match="RGB image"):
        preprocess(np.zeros(shape, np.float32), 224)


# ---------------------------------------------------------------- manifest errors


def _manifest(folder: Path, reid: dict | None) -> Path:
    """A models folder whose manifest has an empty models list and `reid` (if any)."""
    folder.mkdir(parents=True, exist_ok=True)
    doc = {"format": 1, "models": []} | ({"reid": reid} if reid is not None else {})
    (folder / "manifest.json").write_text(json.dumps(doc))
    return folder


def _entry(file: str = "reid.onnx", sha: str = "0" * 64) -> dict:
    """A well-formed reid entry."""
    return {"file": file, "sha256": sha, "input": {"size": 224}, "output": {"dim": 192}}


def test_missing_manifest_entry_or_file_is_a_clear_input_error(tmp_path):
    with pytest.raises(InputError, match="no model manifest"):
        ReidNet(tmp_path / "empty")
    with pytest.raises(InputError, match='no "reid" entry.*export_reid'):
        ReidNet(_manifest(tmp_path / "no-entry", None))
    with pytest.raises(InputError, match="reid model file listed in the manifest is missing"):
        ReidNet(_manifest(tmp_path / "no-file", _entry()))


@pytest.mark.parametrize(
    ("change", "message"),
    [
        ({"file": "../reid.onnx"}, "plain file name"),
        ({"sha256": "abc"}, "64 hex digits"),
        ({"input": {"size": 0}}, "input.size must be a positive integer"),
        ({"output": {}}, "output.dim must be a positive integer"),
    ],
)
def test_malformed_entries_are_named(tmp_path, change, message):
    with pytest.raises(InputError, match=message):
        load_reid_entry(_manifest(tmp_path, _entry() | change))


def test_a_file_that_does_not_match_its_hash_is_refused(tmp_path):
    folder = _manifest(tmp_path, _entry())
    (folder / "reid.onnx").write_bytes(b"not the model")
    with pytest.raises(InputError, match="sha256 mismatch"):
        ReidNet(folder)


@shipped
def test_a_copied_model_with_its_hash_loads_from_another_folder(tmp_path):
    entry = load_reid_entry(MODELS)
    shutil.copy(entry.path, tmp_path / "copy.onnx")
    net = ReidNet(_manifest(tmp_path, _entry("copy.onnx", entry.sha256)))
    assert net.dim == 192


# ---------------------------------------------------------------- ranks and chance


def test_rank_is_that_of_the_best_hit_and_ties_count_against_it():
    gallery = np.eye(4, dtype=np.float32)
    query = np.array([0.1, 0.9, 0.5, 0.0], np.float32)
    assert reid_rank(query, gallery, 0) == 3  # rows 1 and 2 beat row 0
    assert reid_rank(query, gallery, 0, {2}) == 2  # row 2 counts: only row 1 is above it
    assert reid_rank(query, gallery, 1) == 1
    flat = np.full(4, 0.5, np.float32)  # equally similar to everything
    assert reid_rank(flat, gallery, 0) == 4


def test_chance_is_exact_against_enumeration():
    for n, hits, k in [(6, 1, 1), (6, 2, 2), (7, 3, 5), (5, 2, 5), (4, 1, 9)]:
        subsets = list(itertools.combinations(range(n), min(k, n)))
        exact = sum(any(i < hits for i in s) for s in subsets) / len(subsets)
        assert chance_top_k(n, hits, k) == pytest.approx(exact)
    assert chance_top_k(24, 1, 1) == pytest.approx(1 / 24)
    assert chance_top_k(24, 1, 5) == pytest.approx(5 / 24)
    with pytest.raises(ValueError):
        chance_top_k(4, 0, 1)


def test_rates_average_each_querys_own_chance():
    rates = reid_rates([1, 6, 3], 10, [1, 3, 2])
    assert rates["top1"] == pytest.approx(1 / 3) and rates["top5"] == pytest.approx(2 / 3)
    assert rates["chance_top1"] == pytest.approx((0.1 + 0.3 + 0.2) / 3)
    chance5 = [1 - math.comb(10 - h, 5) / math.comb(10, 5) for h in (1, 3, 2)]
    assert rates["chance_top5"] == pytest.approx(np.mean(chance5))
    assert rates["median_rank"] == 3 and rates["queries"] == 3 and rates["gallery"] == 10
    assert reid_rates([], 10, [])["top1"] is None
    with pytest.raises(ValueError):
        reid_rates([1], 10, [])


# ---------------------------------------------------------------- covisible hits


def _tracks_map(tracks: list[list[int]], image_ids: list[int]) -> SfmMap:
    """A minimal map whose point i is observed by the images tracks[i]."""
    offsets = np.cumsum([0] + [len(t) for t in tracks])
    n = len(tracks)
    return SfmMap(
        point3D_ids=np.arange(n, dtype=np.int64),
        xyz=np.zeros((n, 3)),
        rgb=None,
        track_offsets=offsets.astype(np.int64),
        track_image_ids=np.array([i for t in tracks for i in t], np.int64),
        track_point2D_idxs=np.zeros(int(offsets[-1]), np.int64),
        descriptors=None,
        cameras={},
        images={i: MapImage(i, f"{i}.jpg", 1, None) for i in image_ids},
    )


def test_covisible_hits_share_of_the_querys_points_each_counted_once():
    # Image 1 sees points 0-3; image 2 sees 0 and 1 (half); image 3 sees 0 twice (a quarter).
    sfm = _tracks_map([[1, 2, 3, 3], [1, 2], [1], [1], [4]], [1, 2, 3, 4, 5])
    assert covisible_hits(sfm, 1, 0.5) == {1, 2}
    assert covisible_hits(sfm, 1, 0.25) == {1, 2, 3}
    assert covisible_hits(sfm, 1, 1.0) == {1}
    assert covisible_hits(sfm, 3, 0.5) == {1, 2, 3}  # the share is of the query's points
    assert covisible_hits(sfm, 5, 0.5) == {5}  # no points: only itself
    assert gallery_rows([5, 3, 1], {1, 2, 3}) == {1, 2}


# ---------------------------------------------------------------- fairness controls


@pytest.fixture(scope="module")
def controls(net: ReidNet, room: dict) -> dict[str, np.ndarray]:
    """Embeddings of each room photo's controls: itself, blurred, mid-grey, flat mean colour."""
    crops = room["crops"]
    return {
        "photo": net.embed(crops),
        "blurred": net.embed([cv2.GaussianBlur(c, (0, 0), BLUR_SIGMA) for c in crops]),
        "grey": net.embed([np.full_like(c, 0.5) for c in crops]),
        "mean": net.embed([np.broadcast_to(c.mean((0, 1)), c.shape).copy() for c in crops]),
    }


def _rates(room: dict, embedded: np.ndarray, covisible: bool) -> dict:
    """Rates of one query per gallery photo, with strict or covisible hits."""
    ids, gallery = room["ids"], room["gallery"]
    hits = [
        gallery_rows(ids, covisible_hits(room["sfm"], i)) | {row} if covisible else {row}
        for row, i in enumerate(ids)
    ]
    ranks = [reid_rank(embedded[r], gallery, r, hits[r]) for r in range(len(ids))]
    return reid_rates(ranks, len(ids), [len(h) for h in hits]) | {"ranks": ranks}


@pytest.mark.parametrize("covisible", [False, True], ids=["strict", "covisible"])
def test_controls_photo_first_flat_at_chance_blurred_in_between(room, controls, covisible):
    assert len(room["ids"]) == 24
    photo, blurred, grey, mean = (_rates(room, e, covisible) for e in controls.values())
    assert photo["ranks"] == [1] * 24
    for flat in (grey, mean):
        assert flat["top1"] <= flat["chance_top1"] + 0.15
        assert abs(flat["top5"] - flat["chance_top5"]) <= 0.2
        assert flat["median_rank"] > blurred["median_rank"]
    assert blurred["chance_top1"] + 0.2 <= blurred["top1"] < 1
    assert blurred["top5"] > blurred["chance_top5"] + 0.2


def test_covisible_hits_on_room_are_few_and_include_the_photo(room):
    counts = [len(gallery_rows(room["ids"], covisible_hits(room["sfm"], i))) for i in room["ids"]]
    assert all(1 <= c <= 8 for c in counts) and 1.5 <= np.mean(counts) <= 6


# ---------------------------------------------------------------- export helpers (train extra)


def _conv_model(seed: int = 0):
    """A one-Conv ONNX model, 3 -> 8 channels, with a bias."""
    onnx = pytest.importorskip("onnx")
    from onnx import TensorProto, helper, numpy_helper

    rng = np.random.default_rng(seed)
    weight = numpy_helper.from_array(rng.normal(size=(8, 3, 3, 3)).astype(np.float32), "w")
    bias = numpy_helper.from_array(rng.normal(size=8).astype(np.float32), "b")
    node = helper.make_node("Conv", ["x", "w", "b"], ["y"], pads=[1, 1, 1, 1])
    graph = helper.make_graph(
        [node],
        "conv",
        [helper.make_tensor_value_info("x", TensorProto.FLOAT, [1, 3, 16, 16])],
        [helper.make_tensor_value_info("y", TensorProto.FLOAT, [1, 8, 16, 16])],
        [weight, bias],
    )
    return onnx, helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])


@pytest.mark.parametrize(("weights", "tol"), [("fp32", 0), ("fp16", 2e-3), ("int8", 5e-2)])
def test_compressed_weights_compute_in_fp32_close_to_the_original(tmp_path, weights, tol):
    import onnxruntime as ort

    export_reid = pytest.importorskip("sfmaudit.train.export_reid")
    onnx, model = _conv_model()
    x = np.random.default_rng(1).normal(size=(1, 3, 16, 16)).astype(np.float32)
    outputs = {}
    for name, m in (
        ("ref", model),
        (weights, export_reid.compress_weights(_conv_model()[1], weights)),
    ):
        onnx.save(m, str(tmp_path / f"{name}.onnx"))
        session = ort.InferenceSession(
            str(tmp_path / f"{name}.onnx"), providers=["CPUExecutionProvider"]
        )
        outputs[name] = session.run(None, {"x": x})[0]
    assert outputs[weights].dtype == np.float32
    scale = np.abs(outputs["ref"]).max()
    assert np.abs(outputs[weights] - outputs["ref"]).max() <= tol * scale


def test_writing_the_reid_entry_keeps_the_rest_of_the_manifest(tmp_path):
    export_reid = pytest.importorskip("sfmaudit.train.export_reid")
    shutil.copy(MODELS / "manifest.json", tmp_path / "manifest.json")
    before = json.loads((tmp_path / "manifest.json").read_text())
    export_reid.write_reid_manifest(tmp_path, _entry())
    after = json.loads((tmp_path / "manifest.json").read_text())
    assert after.pop("reid") == _entry()
    before.pop("reid", None)
    assert after == before
    assert load_reid_entry(tmp_path).dim == 192
