"""The ONNX cascade: manifest checks, variant choice, the visibility mask, session reuse.

Models here are tiny 1x1-conv nets exported by torch into tmp_path; their outputs are known in
closed form, so the tests can tell a mask that was applied from one that was not.
"""

from __future__ import annotations

import hashlib
import json
import subprocess
import sys
import types
import warnings
from pathlib import Path

import numpy as np
import pytest
from conftest import REPO, make_map, map_source

from sfmaudit.attack import make_attack
from sfmaudit.cascade import (
    SessionCache,
    load_cascade,
    load_manifest,
    num_channels,
    parse_attrs,
    sigmoid,
    split_descriptors,
    variant_key,
)
from sfmaudit.errors import InputError
from sfmaudit.render import render_image
from sfmaudit.sfmmap import load_map
from sfmaudit.strip import StripSpec, strip


def _export(module, inputs: dict, path: Path) -> None:
    """torch.onnx.export with dynamic H and W, silently."""
    import torch

    names = list(inputs)
    axes = {n: {2: "h", 3: "w"} for n in [*names, "out"]}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        torch.onnx.export(
            module.eval(),
            tuple(inputs.values()),
            str(path),
            input_names=names,
            output_names=["out"],
            dynamic_axes=axes,
            dynamo=False,
        )


def build_models(
    folder: Path,
    variants: tuple[str, ...] = ("zDC",),
    nets: tuple[str, ...] = ("visib", "coarse", "refine"),
    depth_cut: float = 5.0,
) -> Path:
    """Tiny models and their manifest in `folder`.

    visib: logit = 50 * (depth_cut - depth), so points nearer than depth_cut are visible.
    coarse: copies the RGB channels (grey -1 without colour), so empty pixels come out black.
    refine: halves the coarse output, so its use is visible in the image.
    """
    torch = pytest.importorskip("torch")
    folder.mkdir(parents=True, exist_ok=True)
    entries = []
    for variant in variants:
        channels = num_channels(tuple(variant))
        for net in nets:
            if net == "visib":
                conv = torch.nn.Conv2d(channels, 1, 1)
                with torch.no_grad():
                    conv.weight.zero_()
                    conv.weight[0, 0] = -50.0
                    conv.bias.fill_(50.0 * depth_cut)
                module, inputs = conv, {"features": torch.zeros(1, channels, 64, 64)}
            elif net == "coarse":
                conv = torch.nn.Conv2d(channels, 3, 1)
                with torch.no_grad():
                    conv.weight.zero_()
                    conv.bias.zero_()
                    if "C" in variant:
                        for c in range(3):
                            conv.weight[c, channels - 3 + c] = 1.0
                    else:
                        conv.bias.fill_(-1.0)
                module, inputs = conv, {"features": torch.zeros(1, channels, 64, 64)}
            else:

                class Refine(torch.nn.Module):
                    def forward(self, features, coarse):
                        return coarse * 0.5 + features[:, :1] * 0.0

                module = Refine()
                inputs = {
                    "features": torch.zeros(1, channels, 64, 64),
                    "coarse": torch.zeros(1, 3, 64, 64),
                }
            path = folder / f"{net}_{variant}.onnx"
            _export(module, inputs, path)
            entries.append(
                {
                    "net": net,
                    "variant": variant,
                    "file": path.name,
                    "sha256": hashlib.sha256(path.read_bytes()).hexdigest(),
                    "inputs": {"features": f"1x{channels}xHxW"},
                    "output": "out",
                    "size_multiple": 64,
                    "training": {"size": 64, "scenes": ["unit-test"], "steps": 0, "width": 1.0},
                    "validation": {"mae": 0.0, "ssim": 0.0},
                }
            )
    manifest = {
        "format": 1,
        "channel_layout": ["depth", "sift x128", "rgb x3"],
        "output_scaling": "tanh in [-1, 1]; image = (out + 1) / 2",
        "models": entries,
    }
    (folder / "manifest.json").write_text(json.dumps(manifest, indent=2))
    return folder


@pytest.fixture(scope="module")
def sfm(tmp_path_factory):
    """A colour + SIFT map with photos."""
    root = make_map(tmp_path_factory.mktemp("cascade") / "map", photos=True)
    return load_map(map_source(root, photos=True))


@pytest.fixture(scope="module")
def models(tmp_path_factory, sfm) -> Path:
    """Models for zDC and zC, with the visibility cut at the median depth of one view."""
    fm = render_image(sfm, min(sfm.images), 128)
    cut = float(np.median(fm.depth[fm.valid]))
    return build_models(tmp_path_factory.mktemp("models"), ("zDC", "zC"), depth_cut=cut)


def _attack(sfm, models, **kw):
    """make_attack with test defaults."""
    opts = {"attrs": None, "visibility": None, "threshold": 0.5, "refine": True, "size": 128}
    opts.update(kw)
    return make_attack(sfm, load_manifest(models), SessionCache(1), models_dir=models, **opts)


# ---------------------------------------------------------------- attributes and keys


def test_variant_keys_and_channels():
    assert variant_key(("z", "C", "D")) == "zDC"
    assert [num_channels(tuple(k)) for k in ("z", "zC", "zD", "zDC")] == [1, 4, 129, 132]


@pytest.mark.parametrize(
    ("text", "want"), [("z,D,C", ("z", "D", "C")), ("C,z", ("z", "C")), ("zD", ("z", "D"))]
)
def test_parse_attrs_orders_channels(text, want):
    assert parse_attrs(text, ("z", "D", "C")) == want


@pytest.mark.parametrize("text", ["D,C", "z,X", "", "z,C"])
def test_parse_attrs_rejects_what_the_map_lacks(text):
    with pytest.raises(ValueError):
        parse_attrs(text, ("z", "D"))


# ---------------------------------------------------------------- manifest


def test_no_manifest_means_no_models(tmp_path):
    assert load_manifest(tmp_path) is None


@pytest.mark.parametrize(
    ("content", "problem"),
    [
        ("{not json", "JSON"),
        ('{"format": 2, "models": []}', "format"),
        ('{"format": 1}', "models"),
        (
            '{"format": 1, "models": [{"net": "x", "variant": "z", "file": "a", "sha256": "'
            + "0" * 64
            + '"}]}',
            "unknown net",
        ),
        (
            '{"format": 1, "models": [{"net": "coarse", "variant": "Cz", "file": "a", "sha256": "'
            + "0" * 64
            + '"}]}',
            "bad variant",
        ),
        (
            '{"format": 1, "models": [{"net": "coarse", "variant": "z", "file": "../a", "sha256": "'
            + "0" * 64
            + '"}]}',
            "plain name",
        ),
        ('{"format": 1, "models": [{"net": "coarse", "variant": "z", "file": "a"}]}', "sha256"),
    ],
)
def test_bad_manifest_is_an_input_error(tmp_path, content, problem):
    (tmp_path / "manifest.json").write_text(content)
    with pytest.raises(InputError, match=problem):
        load_manifest(tmp_path)


def test_sha256_mismatch_is_an_input_error(tmp_path, models):
    folder = tmp_path / "m"
    folder.mkdir()
    for f in models.iterdir():
        (folder / f.name).write_bytes(f.read_bytes())
    data = bytearray((folder / "coarse_zDC.onnx").read_bytes())
    data[-1] ^= 1
    (folder / "coarse_zDC.onnx").write_bytes(bytes(data))
    manifest = load_manifest(folder)
    with pytest.raises(InputError, match="sha256 mismatch"):
        load_cascade(manifest, ("z", "D", "C"), SessionCache(1), visib=False, refine=False)


def test_missing_model_file_is_an_input_error(tmp_path, models):
    folder = tmp_path / "m"
    folder.mkdir()
    (folder / "manifest.json").write_text((models / "manifest.json").read_text())
    with pytest.raises(InputError, match="missing"):
        load_cascade(load_manifest(folder), ("z", "C"), SessionCache(1), visib=False, refine=False)


def test_model_with_wrong_channel_count_is_refused(tmp_path, models):
    raw = json.loads((models / "manifest.json").read_text())
    zc = next(m for m in raw["models"] if m["net"] == "coarse" and m["variant"] == "zC")
    zc["variant"] = "zD"  # a 4-channel graph claimed for a 129-channel variant
    (tmp_path / "coarse_zC.onnx").write_bytes((models / "coarse_zC.onnx").read_bytes())
    raw["models"] = [zc]
    (tmp_path / "manifest.json").write_text(json.dumps(raw))
    with pytest.raises(InputError, match="channels"):
        load_cascade(
            load_manifest(tmp_path), ("z", "D"), SessionCache(1), visib=False, refine=False
        )


@pytest.mark.parametrize(
    "claimed, problem", [("z", "want features, descriptors, pixels"), ("zDC", "channels")]
)
def test_a_graph_reading_descriptors_apart_must_suit_its_variant(tmp_path, claimed, problem):
    raw = json.loads((REPO / "models" / "manifest.json").read_text())
    entry = next(m for m in raw["models"] if m["net"] == "coarse" and m["variant"] == "zD")
    assert "descriptors" in entry["inputs"]  # the shipped lean graph: z, descriptors, pixels
    (tmp_path / entry["file"]).write_bytes((REPO / "models" / entry["file"]).read_bytes())
    raw["models"] = [entry | {"variant": claimed}]
    (tmp_path / "manifest.json").write_text(json.dumps(raw))
    with pytest.raises(InputError, match=problem):
        load_cascade(
            load_manifest(tmp_path), tuple(claimed), SessionCache(1), visib=False, refine=False
        )


# ---------------------------------------------------------------- variant choice


def test_variant_follows_the_map_attributes(sfm, models):
    assert _attack(sfm, models).variant == "zDC"
    no_sift = strip(sfm, StripSpec(sift=True))
    attack = _attack(no_sift, models)
    assert attack.family == "cascade" and attack.variant == "zC"
    assert {e.variant for e in attack.cascade.entries} == {"zC"}


def test_missing_variant_falls_back_to_interpolation(sfm, models):
    attack = _attack(strip(sfm, StripSpec(color=True)), models)  # zD: not installed
    assert attack.family == "interpolation"
    assert "no model for variant zD" in attack.fallback and "zC, zDC" in attack.fallback
    assert attack.visibility == "sparse"


def test_attrs_option_picks_a_subset_variant(sfm, models):
    attack = _attack(sfm, models, attrs=("z", "C"))
    assert attack.variant == "zC" and attack.family == "cascade"


def test_visibility_net_without_visibnet_is_an_input_error(sfm, tmp_path):
    folder = build_models(tmp_path / "m", ("zDC",), nets=("coarse",))
    with pytest.raises(InputError, match="visib"):
        _attack(sfm, folder, visibility="net")
    assert _attack(sfm, folder).visibility == "sparse"  # default: net only when installed


def test_size_must_suit_the_models(sfm, models):
    with pytest.raises(InputError, match="multiple of 64"):
        _attack(sfm, models, size=96)


def test_missing_refinenet_uses_the_coarse_output(sfm, tmp_path):
    folder = build_models(tmp_path / "m", ("zDC",), nets=("visib", "coarse"))
    attack = _attack(sfm, folder)
    assert attack.family == "cascade" and not attack.refine and attack.visibility == "net"


# ---------------------------------------------------------------- the cascade itself


def test_visibility_mask_is_applied_before_coarsenet(sfm, models):
    attack = _attack(sfm, models, refine=False)
    fm = render_image(sfm, min(sfm.images), 128)
    cut = json.loads((models / "manifest.json").read_text())["models"][0]
    assert cut["net"] == "visib"
    timings: dict = {}
    keep = attack.visible(fm, timings)
    near = fm.valid & (fm.depth < np.median(fm.depth[fm.valid]))
    far = fm.valid & ~near
    # The tiny VisibNet keeps exactly the nearer half; with ties at the cut both ways are fine.
    assert keep[near].mean() > 0.95 and keep[far].mean() < 0.05
    image = attack.run_on(fm, keep, timings)
    colour = fm.rgb.astype(np.float32) / 255
    np.testing.assert_allclose(image[keep], colour[keep], atol=1e-5)
    dropped = far & ~keep
    assert dropped.sum() > 10
    # Dropped points are empty for CoarseNet (black), not their colour as in the reference code.
    assert np.abs(image[dropped]).max() < 1e-6
    assert {"visib_s", "coarse_s"} <= set(timings)


def test_threshold_moves_the_cut(sfm, models):
    fm = render_image(sfm, min(sfm.images), 128)
    strict = _attack(sfm, models, threshold=0.999).visible(fm, {})
    lenient = _attack(sfm, models, threshold=0.001).visible(fm, {})
    assert strict.sum() <= lenient.sum()
    assert (strict & ~lenient).sum() == 0


@pytest.mark.parametrize("mode", ["sparse", "none"])
def test_other_visibility_modes(sfm, models, mode):
    attack = _attack(sfm, models, visibility=mode)
    fm = render_image(sfm, min(sfm.images), 128)
    keep = attack.visible(fm, {})
    if mode == "none":
        assert (keep == fm.valid).all()
    else:
        assert keep.sum() <= fm.valid.sum() and (keep & ~fm.valid).sum() == 0


def test_refinenet_runs_on_the_coarse_output(sfm, models):
    fm = render_image(sfm, min(sfm.images), 128)
    coarse_only = _attack(sfm, models, refine=False, visibility="none")
    refined = _attack(sfm, models, visibility="none")
    assert refined.refine and not coarse_only.refine
    a = coarse_only.run_on(fm, fm.valid, {})
    timings: dict = {}
    b = refined.run_on(fm, fm.valid, timings)
    # refine halves the tanh-space output: image_b = (0.5 * (2a - 1) + 1) / 2
    np.testing.assert_allclose(b, 0.5 * (2 * a - 1) * 0.5 + 0.5, atol=1e-5)
    assert "refine_s" in timings


def test_one_session_per_model_reused(sfm, models, monkeypatch):
    import onnxruntime as ort

    made = []
    real = ort.InferenceSession

    def counting(*args, **kwargs):
        made.append(args[0])
        return real(*args, **kwargs)

    monkeypatch.setattr(ort, "InferenceSession", counting)
    cache = SessionCache(threads=1)
    manifest = load_manifest(models)
    first = load_cascade(manifest, ("z", "D", "C"), cache, visib=True, refine=True)
    second = load_cascade(manifest, ("z", "D", "C"), cache, visib=True, refine=True)
    assert len(made) == 3 and first.coarse is second.coarse
    assert first.coarse.session.get_session_options().intra_op_num_threads == 1


def test_sigmoid_is_stable():
    out = sigmoid(np.array([-1e4, 0.0, 1e4], np.float32))
    np.testing.assert_allclose(out, [0.0, 0.5, 1.0], atol=1e-6)
    assert np.isfinite(out).all()


def test_scanning_never_imports_torch(tmp_path, models):
    root = make_map(tmp_path / "map", num_points=200, photos=True)
    code = (
        "import sys\n"
        "from sfmaudit.cli import main\n"
        f"args = ['scan', {str(root)!r}, '-o', {str(tmp_path / 'out')!r}, '--size', '64',"
        f" '--models', {str(models)!r}, '--threads', '1', '-q', '--fail-on', 'ssim>2']\n"
        "try:\n"
        "    main(args)\n"
        "except SystemExit as e:\n"
        "    assert e.code == 0, e.code\n"
        "assert 'torch' not in sys.modules, 'torch was imported'\n"
        "print('ok')\n"
    )
    done = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, cwd=REPO, timeout=120
    )
    assert done.returncode == 0, done.stderr
    assert done.stdout.strip().endswith("ok")
    summary = json.loads((tmp_path / "out" / "summary.json").read_text())
    assert summary["attack"] == "cascade"


def test_nets_see_maps_at_their_training_scale_and_scores_use_the_report_size(sfm, models):
    from sfmaudit.scan import load_view_photo, scan_view
    from sfmaudit.viewpoints import plan_views

    attack = _attack(sfm, models, size=256)
    # Trained on 64² crops of images scaled to ~1.54x that: attacked at 128, not 256.
    assert attack.render_size(256) == 128 and attack.render_size(512) == 128
    view = plan_views(sfm, 1, 0, 0, 256)[0][0]
    photo, note, _ = load_view_photo(view, 256)
    result = scan_view(sfm, view, attack, 256, photo, note)
    at_training_scale = render_image(sfm, view.image_id, 128)
    assert result.points == int(at_training_scale.valid.sum())
    assert result.scores is not None and photo.shape == (256, 256, 3)
    fallback = make_attack(
        sfm,
        None,
        SessionCache(1),
        attrs=None,
        visibility=None,
        threshold=0.5,
        refine=True,
        size=256,
        models_dir=models,
    )
    assert fallback.render_size(256) == 256


def test_a_weaker_cascade_never_lowers_the_reported_leak(sfm, models, monkeypatch):
    from sfmaudit.cascade import Cascade
    from sfmaudit.scan import load_view_photo, scan_view
    from sfmaudit.viewpoints import plan_views

    attack = _attack(sfm, models, refine=False)
    view = plan_views(sfm, 1, 0, 0, 128)[0][0]
    photo, note, _ = load_view_photo(view, 128)
    good = scan_view(sfm, view, attack, 128, photo, note)
    assert good.attack_used == "cascade"  # the tiny net paints the exact point colours
    noise = np.random.default_rng(0).random((128, 128, 3)).astype(np.float32)
    monkeypatch.setattr(Cascade, "reconstruct", lambda self, fm, timings=None: noise)
    pure = scan_view(sfm, view, attack, 128, photo, note, floor=False)
    audited = scan_view(sfm, view, attack, 128, photo, note)
    assert pure.attack_used == "cascade" and audited.attack_used == "interpolation"
    assert audited.scores.ssim > pure.scores.ssim


def test_a_whole_frame_of_any_size_goes_through_the_nets_and_comes_back_at_its_size(sfm, models):
    from sfmaudit.render import Crop, render

    image = sfm.images[min(sfm.images)]
    camera = sfm.cameras[image.camera_id]
    crop = Crop.full(camera.width, camera.height, 100)  # 134x100: no multiple of 64
    fm = render(sfm, camera, image.cam_from_world, crop)
    attack = _attack(sfm, models, visibility="net")
    keep = attack.visible(fm, {})
    out = attack.run_on(fm, keep, {})
    assert fm.depth.shape == (100, 134) and out.shape == (100, 134, 3)
    # The coarse test net copies colour: a pixel holding a kept point comes back as its colour.
    ys, xs = np.nonzero(keep & fm.valid)
    np.testing.assert_allclose(
        out[ys, xs], 0.5 * (fm.rgb[ys, xs] / 127.5 - 1) * 0.5 + 0.5, atol=0.02
    )


def test_a_graph_reading_descriptors_apart_gets_the_rows_the_dense_layout_holds(sfm, models):
    from sfmaudit.render import Crop, render

    image = sfm.images[min(sfm.images)]
    crop = Crop.full(sfm.cameras[image.camera_id].width, sfm.cameras[image.camera_id].height, 100)
    fm = render(sfm, sfm.cameras[image.camera_id], image.cam_from_world, crop)
    cascade = load_cascade(
        load_manifest(models), ("z", "D", "C"), SessionCache(1), visib=False, refine=False
    )
    attrs = ("z", "D", "C")
    dense = cascade._feeds(fm, attrs, types.SimpleNamespace(sparse=False))["features"]
    apart = cascade._feeds(fm, attrs, types.SimpleNamespace(sparse=True))
    assert dense.shape[2:] == (128, 192)  # padded to the nets' multiple: pixels index that frame
    want = split_descriptors(dense, attrs)
    assert len(apart["pixels"]) == int(fm.valid.sum()) > 0
    for name in ("features", "descriptors", "pixels"):
        np.testing.assert_array_equal(apart[name], want[name])
