"""The patch RefineNet: its training data is what scanning feeds it, and it starts at the blend."""

from __future__ import annotations

import itertools
import shutil

import numpy as np
import pytest
import torch
from conftest import EXAMPLE, REPO, load, run_cli, run_summary, scan_plan

from sfmaudit.geometry import load_geometry_entry
from sfmaudit.patch_refine import PatchRefineEntry, PatchRefiner, load_patch_refine_entry
from sfmaudit.patches import blend
from sfmaudit.scores import Target, score
from sfmaudit.strip import StripSpec
from sfmaudit.train.patch_refine import (
    CHANNELS,
    OLD_CHANNELS,
    PatchRefineNet,
    _blend01,
    colourless,
    export_patch_refine,
    inputs,
    losing,
    widened,
)
from sfmaudit.train.patchdata import scene_views

needs_head = pytest.mark.skipif(
    load_geometry_entry(REPO / "models") is None, reason="no geometry head shipped"
)


def _pasted(h: int, w: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Random (weighted sum, weights) of pasted patches, half the pixels uncovered."""
    rng = np.random.default_rng(seed)
    weight = rng.uniform(0, 3, (h, w)).astype(np.float32) * (rng.random((h, w)) < 0.5)
    return (rng.random((h, w, 3)) * weight[..., None]).astype(np.float32), weight


def test_an_untrained_patch_refine_net_returns_the_blend_it_starts_from():
    x = np.random.default_rng(0).uniform(-0.9, 0.9, (2, CHANNELS, 64, 128)).astype(np.float32)
    x[:, 6:9] = (x[:, 6:9] + 0.9) / 1.8
    with torch.no_grad():
        out = PatchRefineNet(width=0.1)(torch.from_numpy(x)).numpy()
    want = np.stack([_blend01(v) for v in x]).transpose(0, 3, 1, 2) * 2 - 1
    assert np.abs(out - want).max() < 1e-5


def test_a_net_from_before_the_subset_input_resumes_as_the_same_function():
    torch.manual_seed(0)
    net = PatchRefineNet(width=0.1).eval()
    torch.nn.init.normal_(net.head.weight, std=0.1)  # a trained net: not the blend
    state = net.state_dict()
    old = state | {"stem.0.weight": state["stem.0.weight"][:, :OLD_CHANNELS].clone()}
    grown = PatchRefineNet(width=0.1).eval()
    grown.load_state_dict(widened(old))
    x = torch.rand(1, CHANNELS, 64, 64) * 2 - 1
    y = x.clone()
    y[:, OLD_CHANNELS:] = torch.rand(1, CHANNELS - OLD_CHANNELS, 64, 64)  # another subset image
    with torch.no_grad():
        torch.nn.init.zeros_(net.stem[0].weight[:, OLD_CHANNELS:])
        assert torch.allclose(grown(x), net(x), atol=1e-6)
        assert torch.allclose(grown(y), grown(x), atol=1e-6)  # it reads no subset image yet


def test_the_colourless_inputs_put_the_subset_image_in_the_base_and_drop_the_flag():
    x = torch.rand(2, CHANNELS, 8, 8)
    x[:, 7] = 1
    out = colourless(x)
    assert torch.equal(out[:, :3], x[:, 9:12]) and (out[:, 7] == 0).all()
    assert torch.equal(out[:, 3:7], x[:, 3:7]) and torch.equal(out[:, 8:], x[:, 8:])


def test_the_hinge_is_zero_only_where_no_attack_reading_less_scores_higher():
    target = torch.rand(2, 3, 32, 32) * 2 - 1
    noise = torch.rand(2, 3, 32, 32) * 2 - 1
    assert float(losing(target.clone(), [noise, noise], target)) == 0
    assert float(losing(noise, [noise, target], target)) > 0.5


@pytest.mark.skipif(load_patch_refine_entry(REPO / "models") is None, reason="not shipped")
def test_the_net_over_colour_patches_also_reads_the_colourless_cascade():
    sfm = load(EXAMPLE)
    specs = [None, StripSpec.parse(["keypoints"])]
    plan, _ = scan_plan(sfm, specs, models_dir=REPO / "models", max_cameras=1, reid=False)
    nets = [
        {a.name: a.subset for a in v.attacks if type(a).__name__ == "PatchRefineAttack"}
        for v in plan.variants
    ]
    assert {"cascade zDC+K", "cascade zD+K"} <= set(nets[0])
    # The calibrated head and a second guess (the photo head): two hypotheses.
    assert {"cascade zDC+G", "cascade zD+G"} <= set(nets[1])
    assert {"cascade zDC+G, photo head", "cascade zD+G, photo head"} <= set(nets[1])
    for found in nets:
        assert all(subset == ("cascade zD" if "zDC" in n else None) for n, subset in found.items())
    alone, _ = scan_plan(sfm, specs[1:], models_dir=REPO / "models", max_cameras=1, subsets=False)
    assert all(getattr(a, "subset", None) is None for a in alone.variants[0].attacks)


@pytest.fixture(scope="module")
def zero_net(tmp_path_factory) -> PatchRefiner:
    """An exported untrained net: any difference from the blend is the plumbing's."""
    run = tmp_path_factory.mktemp("run")
    net = PatchRefineNet(width=0.1)
    cfg = {"width": 0.1, "steps": 1}
    torch.save({"model": net.state_dict(), "step": 1, "config": cfg}, run / "best.pt")
    torch.save({"model": net.state_dict(), "step": 1, "config": cfg}, run / "last.pt")
    models = tmp_path_factory.mktemp("models")
    entry = export_patch_refine(run, models, 64)
    assert entry["parity_max_abs_diff"] < 1e-2  # fp16 weights
    found = load_patch_refine_entry(models)
    assert isinstance(found, PatchRefineEntry) and found.size == 64
    return PatchRefiner(found)


@pytest.mark.parametrize(("h", "w"), [(64, 96), (150, 201), (301, 97)])
def test_the_scan_side_net_keeps_the_full_size_blend_where_it_corrects_nothing(zero_net, h, w):
    base = np.random.default_rng(1).random((h, w, 3)).astype(np.float32)
    pasted = _pasted(h, w)
    got = zero_net(base, pasted, colour=True, true=False)
    assert got.shape == (h, w, 3)
    assert np.abs(got - blend(base, pasted)).max() < 0.02  # fp16 weights, the u8-free path


@needs_head
def test_patch_data_is_what_the_scan_attacks_with():
    # The arrays' blend scores as the scan's own `patches zD+G` did at that camera: training
    # sees exactly the inputs scanning gives the net (up to u8 rounding).
    views = scene_views(EXAMPLE, EXAMPLE / "images", 128, models_dir=REPO / "models")
    for view in itertools.islice(views, 2):
        arrays, ssim = view["arrays"], view["ssim"]
        target = Target.of(arrays["photo"].astype(np.float32) / 255)
        for colour, name in ((False, "patches zD+G"), (True, "patches zDC+G")):
            got = score(_blend01(inputs(arrays, colour, False)), target).ssim
            assert abs(got - ssim[name]) < 0.01, (name, got, ssim[name])
        assert arrays["cover_K"].max() > 0 and arrays["cover_G"].max() > 0


@needs_head
def test_patch_data_of_a_subsampled_map_pastes_only_the_kept_points_patches():
    one = lambda keep: next(  # noqa: E731
        scene_views(EXAMPLE, EXAMPLE / "images", 128, models_dir=REPO / "models", keep=keep)
    )
    full, sparse = one(1.0), one(0.3)
    assert full["name"] == sparse["name"]
    assert np.array_equal(full["arrays"]["photo"], sparse["arrays"]["photo"])
    # The release's true shapes: only the kept points' keypoints are pasted.
    cover = lambda v: v["arrays"]["cover_K"].astype(float).sum()  # noqa: E731
    assert cover(sparse) < 0.6 * cover(full)
    # Inferred shapes grow with the neighbours' spacing: other patches, not fewer pixels.
    assert not np.array_equal(sparse["arrays"]["cover_G"], full["arrays"]["cover_G"])
    assert sparse["ssim"]["cascade zD"] != full["ssim"]["cascade zD"]


@pytest.mark.skipif(load_patch_refine_entry(REPO / "models") is None, reason="not shipped")
def test_the_patch_refine_net_runs_in_the_release_and_the_paper_setting(tmp_path):
    summary = run_summary(
        "compare", EXAMPLE, "--strip", "keypoints", "--max-cameras", "1", "--size", "256",
        "--no-reid", "--models", REPO / "models", "-o", tmp_path / "r",
    )  # fmt: skip
    names = [{c["name"] for c in v["cameras"][0]["candidates"]} for v in summary["variants"]]
    # Unstripped, the camera's true shapes ship: no shapes are guessed there.
    assert {"cascade zDC+K", "cascade zD+K"} <= names[0] and not any("+G" in n for n in names[0])
    assert {"cascade zDC+G", "cascade zD+G"} <= names[1] and not any("+K" in n for n in names[1])
    # The colourless net's output under the colour cascade's chroma, in either setting.
    assert "cascade zD+K, colour of cascade zDC" in names[0]
    assert "cascade zD+G, colour of cascade zDC" in names[1]


def test_a_composite_keeps_the_structures_luminance_and_the_colours_chroma():
    import cv2

    from sfmaudit.composite import merge

    rng = np.random.default_rng(0)
    structure, colour = rng.random((2, 16, 16, 3), dtype=np.float32) * 0.5 + 0.25
    out = merge(structure, colour)
    ycc = lambda a: cv2.cvtColor(np.ascontiguousarray(a), cv2.COLOR_RGB2YCrCb)  # noqa: E731
    assert np.allclose(ycc(out)[..., 0], ycc(structure)[..., 0], atol=1e-3)
    assert np.allclose(ycc(out)[..., 1:], ycc(colour)[..., 1:], atol=1e-3)


shipped = pytest.mark.skipif(
    load_patch_refine_entry(REPO / "models") is None, reason="no patch RefineNet shipped"
)


def _refused(tmp_path, models, message: str) -> None:
    """A scan with `models` stops in one line naming `message`, exit 2, and writes nothing."""
    result = run_cli(
        "scan", str(EXAMPLE), "--models", str(models), "--max-cameras", "1", "--size", "128",
        "--no-reid", "-o", str(tmp_path / "r"),
    )  # fmt: skip
    output = result.out + result.err
    assert result.code == 2 and message in output and "Traceback" not in output
    assert not (tmp_path / "r").exists()


@shipped
def test_a_tampered_patch_refine_net_is_one_line_and_exit_2(tmp_path):
    models = tmp_path / "models"
    shutil.copytree(REPO / "models", models)
    with open(models / "patch_refine.onnx", "ab") as f:
        f.write(b"\0")
    _refused(tmp_path, models, "sha256")


@shipped
def test_a_patch_refine_entry_naming_another_net_is_one_line_and_exit_2(tmp_path):
    import json

    from sfmaudit.models import sha256_file

    models = tmp_path / "models"
    shutil.copytree(REPO / "models", models)
    manifest = json.loads((models / "manifest.json").read_text())
    decoder = {"file": "decoder.onnx", "sha256": sha256_file(models / "decoder.onnx")}
    manifest["patch_refine"] |= decoder
    (models / "manifest.json").write_text(json.dumps(manifest))
    _refused(tmp_path, models, "want input x 1x12xHxW")
