"""Nets, trainer, export: shapes, a few steps that lower the loss, resume, ONNX parity, manifest."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import onnxruntime as ort
import pytest
import torch
import torch.nn.functional as F
from click.testing import CliRunner
from conftest import EXAMPLE

from sfmaudit.cascade import split_descriptors
from sfmaudit.cli import main
from sfmaudit.scores import score
from sfmaudit.train.export import PARITY_TOL, Exported, FromDepth, example_input, sha256
from sfmaudit.train.fit import (
    FitConfig,
    Trainer,
    config_from_dict,
    learning_rate,
    load_checkpoint,
    presence,
)
from sfmaudit.train.lean import Block, BlockConv, Lean, SparseConv, Subpixel
from sfmaudit.train.losses import ssim_loss
from sfmaudit.train.nets import (
    VARIANTS,
    Discriminator,
    InversionNet,
    conv,
    expand_variant,
    in_channels,
    normalise_depth,
    pull_push,
)
from sfmaudit.train.samples import draw_batch

pytestmark = pytest.mark.slow  # trains and exports tiny nets: about 85 s

FULL_ATTRS = ("z", "D", "C")
TINY = {"size": 64, "width": 1 / 16, "batch": 4, "val_every": 4, "ckpt_every": 4, "val_images": 2}


@pytest.fixture(autouse=True, scope="module")
def one_thread():
    """Tiny nets gain nothing from threads; on a busy CPU, OpenMP waits make them 40x slower."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


@pytest.fixture(scope="module")
def cache(tmp_path_factory):
    """The bundled example built into a training cache (existing model: no SfM)."""
    if not (EXAMPLE / "sparse").is_dir():
        pytest.skip("example map absent")
    root = tmp_path_factory.mktemp("cache")
    result = CliRunner().invoke(main, ["train", "build", str(EXAMPLE.parent), str(root)])
    assert result.exit_code == 0, result.output
    return root


def _cfg(**kw) -> FitConfig:
    """A tiny CPU config on the example scene (validated on itself: there is one scene)."""
    return FitConfig(**(TINY | {"train_scenes": ("room",), "val_scenes": ("room",)} | kw))


def test_scanning_never_imports_torch():
    code = "import sys, sfmaudit.cli; sys.exit('torch' in sys.modules)"
    assert subprocess.run([sys.executable, "-c", code]).returncode == 0


@pytest.mark.parametrize("variant", list(VARIANTS))
@pytest.mark.parametrize("net", ["visib", "coarse", "refine"])
def test_nets_take_the_variant_layout(net, variant):
    attrs = VARIANTS[variant]
    model = InversionNet(net, attrs, width=1 / 16).eval()
    x = torch.from_numpy(example_input(attrs, 64, 128))
    assert x.shape[1] == {"z": 1, "zC": 4, "zD": 129, "zDC": 132}[variant] == in_channels(attrs)
    coarse = torch.zeros(1, 3, 64, 128) if net == "refine" else None
    out = model(x, coarse)
    assert out.shape == (1, 1 if net == "visib" else 3, 64, 128)
    if net != "visib":
        assert out.abs().max() <= 1


def test_depth_is_normalised_by_its_mean_inside_the_net():
    x = torch.from_numpy(example_input(("z",), 64, 64))
    y = normalise_depth(x)
    valid = x[:, 0] > 0
    assert torch.allclose(y[:, 0][valid].mean(), torch.tensor(1.0))
    assert (y[:, 0][~valid] == 0).all()
    model = InversionNet("coarse", ("z",), width=1 / 16).eval()
    # SfM scale is arbitrary: scaling every depth changes nothing.
    torch.testing.assert_close(model(x), model(x * 37.5))


def test_pull_push_keeps_known_pixels_and_fills_every_other():
    rng = np.random.default_rng(0)
    weight = torch.from_numpy((rng.random((1, 1, 64, 128)) < 0.03).astype(np.float32))
    values = torch.from_numpy(rng.random((1, 3, 64, 128)).astype(np.float32))
    fill = pull_push(values, weight, 6)
    known = weight.bool().expand_as(values)
    torch.testing.assert_close(fill[known], values[known])
    assert fill.min() >= values.min() and fill.max() <= values.max()  # convex blends only
    # A constant field is filled with that constant everywhere, however sparse.
    flat = pull_push(torch.full_like(values, 0.25), weight, 6)
    torch.testing.assert_close(flat, torch.full_like(values, 0.25))


@pytest.mark.parametrize("variant", list(VARIANTS))
def test_coarse_net_with_fills_starts_from_the_colour_fill(variant):
    attrs = VARIANTS[variant]
    model = InversionNet("coarse", attrs, width=1 / 16, fill=True).eval()
    x = torch.from_numpy(example_input(attrs, 64, 64))
    out = model(x)
    valid = x[0, 0] > 0
    if "C" in attrs:  # colours at the points come through (up to the tanh clamp)
        assert (out[0][:, valid] - x[0, -3:][:, valid]).abs().max() < 0.02
    else:  # no colour: flat grey
        assert out.abs().max() == 0


@pytest.mark.parametrize("shared", [False, True])
@pytest.mark.parametrize("variant", list(VARIANTS))
def test_visib_net_with_fills_starts_as_visib_sparse(cache, variant, shared):
    from sfmaudit.train.scene import load_scene
    from sfmaudit.visibility import visib_sparse

    attrs = VARIANTS[variant]
    model = InversionNet("visib", attrs, 1 / 16, shared, fill=True, embed=4).eval()
    samples = draw_batch([load_scene(cache / "room")], FitConfig(size=64).spec, 0, 0, 3)
    for s in samples:
        x = torch.from_numpy(s.features.channels(attrs)[None])
        present = None
        if shared:
            x, present = expand_variant(x, attrs)
        visible = model(x, present=present)[0, 0].detach().numpy() > 0
        sparse = visib_sparse(s.features)
        valid = s.features.valid
        assert (visible[valid] == sparse[valid]).all() and (~sparse[valid]).any()


def test_refine_net_with_fills_starts_from_the_coarse_image():
    x = torch.from_numpy(example_input(FULL_ATTRS, 64, 64))
    coarse = torch.tanh(torch.randn(1, 3, 64, 64))
    model = InversionNet("refine", FULL_ATTRS, width=1 / 16, fill=True, embed=4).eval()
    torch.testing.assert_close(model(x, coarse), coarse.clamp(-0.99, 0.99), atol=1e-5, rtol=0)


def test_learning_rate_is_constant_then_cosine_decays_to_zero():
    cfg = FitConfig(lr=2e-3, steps=300, decay_start=100)
    rates = [learning_rate(cfg, s) for s in (0, 99, 100, 200, 300)]
    assert rates[:3] == [2e-3] * 3 and rates[3] == pytest.approx(1e-3) and rates[4] == 0
    assert learning_rate(FitConfig(lr=1e-3), 10**6) == 1e-3


def test_ssim_loss_is_one_minus_the_audits_ssim():
    rng = np.random.default_rng(3)
    a = rng.random((48, 40, 3)).astype(np.float32)
    b = np.clip(a + rng.normal(0, 0.2, a.shape), 0, 1).astype(np.float32)
    as_net = lambda im: torch.from_numpy(im).permute(2, 0, 1)[None] * 2 - 1  # noqa: E731
    loss = ssim_loss(as_net(a), as_net(b)).item()
    assert loss == pytest.approx(1 - score(a, b).ssim, abs=1e-5)
    assert ssim_loss(as_net(a), as_net(a)).item() == pytest.approx(0, abs=1e-6)


def test_checkpoints_from_before_fills_load_without_them():
    cfg = config_from_dict({"net": "coarse", "attrs": ["z", "C"], "shared": False})
    assert (cfg.fill, cfg.embed, cfg.ssim) == (False, 0, 0.0)
    assert FitConfig().fill and FitConfig().embed  # new runs get them


def test_shared_net_expands_a_variant_with_presence_flags():
    x = torch.from_numpy(example_input(("z", "C"), 64, 64))
    full, flags = expand_variant(x, ("z", "C"))
    assert full.shape[1] == 132 and (full[:, 1:129] == 0).all()
    torch.testing.assert_close(full[:, 129:], x[:, 1:])
    assert flags.tolist() == [[0.0, 1.0]]
    assert presence(0, 3, 4).shape == (4, 2)
    disc = Discriminator(132, width=1 / 16).eval()
    assert disc(full, torch.zeros(1, 3, 64, 64)).shape == (1,)


def _fixed_loss(trainer: Trainer) -> float:
    """The loss on batch 0 with batch-statistics BN (running statistics lag a few steps)."""
    samples = draw_batch(trainer.train_scenes, trainer.cfg.spec, trainer.cfg.seed, 0, 4)
    flags = presence(trainer.cfg.seed, 0, 4) if trainer.cfg.shared else None
    x, coarse, target, labels, present = trainer.tensors(samples, flags)
    trainer.model.train()
    with torch.no_grad(), trainer.autocast():
        pred = trainer.model(x, coarse, present)
        return trainer.loss(pred, target, labels, x)[0].item()


@pytest.mark.parametrize("net", ["visib", "coarse"])
def test_a_few_steps_lower_the_loss(cache, tmp_path, net):
    trainer = Trainer(_cfg(net=net, steps=12, lr=2e-3), cache, tmp_path)
    before = _fixed_loss(trainer)
    state = trainer.fit(progress=False)
    assert _fixed_loss(trainer) < before
    assert state.step == 12 and [h["step"] for h in state.history] == [4, 8, 12]
    log = [json.loads(line) for line in (tmp_path / "train.log").read_text().splitlines()]
    assert log[0]["event"] == "start" and sum("loss" in r for r in log) == 12
    key = "accuracy" if net == "visib" else "ssim"
    assert all(key in h for h in state.history)


def test_training_is_seeded_and_resumes_exactly(cache, tmp_path):
    straight = Trainer(_cfg(steps=4), cache, tmp_path / "a")
    straight.fit(progress=False)
    first = Trainer(_cfg(steps=2), cache, tmp_path / "b")
    first.fit(progress=False)
    resumed = Trainer(_cfg(steps=4), cache, tmp_path / "b")
    resumed.restore(tmp_path / "b" / "last.pt")
    assert resumed.state.step == 2
    resumed.fit(progress=False)
    for (name, a), b in zip(
        straight.model.state_dict().items(), resumed.model.state_dict().values(), strict=True
    ):
        torch.testing.assert_close(a, b, msg=name)


def _check_manifest(models, entries):
    """Schema of models/manifest.json (docs/ARCHITECTURE.md) and the files it names."""
    doc = json.loads((models / "manifest.json").read_text())
    assert doc["format"] == 1
    assert doc["channel_layout"] == ["depth", "sift x128", "rgb x3"]
    assert set(doc["input_scaling"]) == {"depth", "sift", "rgb"}
    assert doc["output_scaling"].startswith("tanh")
    keys = {(e["net"], e["variant"]) for e in doc["models"]}
    assert keys == set(entries) and len(keys) == len(doc["models"])
    for e in doc["models"]:
        assert {
            "net",
            "variant",
            "file",
            "sha256",
            "inputs",
            "output",
            "size_multiple",
            "training",
            "validation",
        } <= set(e)
        assert e["file"] == f"{e['net']}_{e['variant']}.onnx"
        assert e["sha256"] == sha256(models / e["file"])
        # A lean graph takes descriptors as the points' rows, beside the other channels.
        apart = "descriptors" in e["inputs"]
        assert apart == ("D" in e["variant"] and e.get("graph") == "lean")
        c = in_channels(tuple(a for a in VARIANTS[e["variant"]] if not (apart and a == "D")))
        assert e["inputs"]["features"] == f"1x{c}xHxW" and e["output"] == "out"
        assert ("coarse" in e["inputs"]) == (e["net"] == "refine")
        assert e["size_multiple"] == 64
        assert {"size", "scenes", "steps", "width"} <= set(e["training"])
        assert e["training"]["scenes"] == ["room"] and e["training"]["steps"] == 2
        want = {"accuracy"} if e["net"] == "visib" else {"mae", "ssim"}
        assert want <= set(e["validation"])
        assert e["parity_max_abs_diff"] <= PARITY_TOL
    return doc


def _onnx_matches_torch(models, entry, model, h, w):
    """Run one exported file at h×w against its torch net."""
    attrs = VARIANTS[entry["variant"]]
    x = example_input(attrs, h, w, seed=h + w)
    feeds = {"features": x}
    args = [torch.from_numpy(x)]
    if entry["net"] == "refine":
        feeds["coarse"] = np.tanh(np.random.default_rng(0).normal(size=(1, 3, h, w))).astype(
            np.float32
        )
        args.append(torch.from_numpy(feeds["coarse"]))
    got = ort.InferenceSession(str(models / entry["file"])).run(["out"], feeds)[0]
    with torch.no_grad():
        ref = Exported(model, attrs).eval()(*args).numpy()
    assert np.abs(got - ref).max() <= PARITY_TOL


def test_export_cascade_with_parity_and_manifest(cache, tmp_path):
    runs, models = tmp_path / "runs", tmp_path / "models"
    common = [
        "--size",
        "64",
        "--width",
        "0.0625",
        "--steps",
        "2",
        "--val-every",
        "2",
        "--val-images",
        "1",
        "--train-scenes",
        "room",
        "--val-scenes",
        "room",
        "--quiet",
    ]
    for net, extra in (
        ("visib", []),
        ("coarse", []),
        ("refine", ["--coarse", str(runs / "coarse" / "last.pt")]),
    ):
        result = CliRunner().invoke(
            main,
            [
                "train",
                "fit",
                str(cache),
                str(runs / net),
                "--net",
                net,
                "--attrs",
                "z,D,C",
                *common,
                *extra,
            ],
        )
        assert result.exit_code == 0, result.output
        assert "not held out" in result.output
    ckpts = [str(runs / n / "last.pt") for n in ("visib", "coarse", "refine")]
    result = CliRunner().invoke(main, ["train", "export", *ckpts, "--out", str(models)])
    assert result.exit_code == 0, result.output
    assert result.output.count("parity") == 3
    _check_manifest(models, {("visib", "zDC"), ("coarse", "zDC"), ("refine", "zDC")})

    doc = json.loads((models / "manifest.json").read_text())
    for entry in doc["models"]:
        model = load_checkpoint(runs / entry["net"] / "last.pt")[0]
        for h, w in ((64, 64), (192, 128)):  # dynamic H and W in multiples of 64
            _onnx_matches_torch(models, entry, model, h, w)
    assert (runs / "coarse" / "train.log").is_file()


def test_shared_net_exports_once_per_variant(cache, tmp_path):
    trainer = Trainer(_cfg(net="coarse", shared=True, steps=2, val_every=2), cache, tmp_path)
    trainer.fit(progress=False)
    models = tmp_path / "models"
    result = CliRunner().invoke(
        main, ["train", "export", str(tmp_path / "last.pt"), "--out", str(models)]
    )
    assert result.exit_code == 0, result.output
    doc = _check_manifest(models, {("coarse", v) for v in VARIANTS})
    assert all(e["training"]["shared"] for e in doc["models"])
    # Each variant carries its own validation scores, not the full variant's.
    assert len({e["validation"]["mae"] for e in doc["models"]}) == 4


def _randomised(model: InversionNet, seed: int) -> InversionNet:
    """`model` with every parameter and BN statistic drawn at random (no zero head)."""
    gen = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for p in model.parameters():
            p.copy_(torch.randn(p.shape, generator=gen) * 0.3)
        for name, b in model.named_buffers():
            if name.endswith("running_var"):
                b.copy_(torch.rand(b.shape, generator=gen) + 0.5)
            elif name.endswith("running_mean"):
                b.copy_(torch.randn(b.shape, generator=gen) * 0.1)
    return model.eval()


@pytest.mark.parametrize("variant", list(VARIANTS))
@pytest.mark.parametrize("net", ["visib", "coarse", "refine"])
def test_lean_export_computes_the_trained_nets_function(net, variant):
    attrs = VARIANTS[variant]
    model = _randomised(InversionNet(net, FULL_ATTRS, 1 / 16, shared=True, fill=True, embed=4), 1)
    x = torch.from_numpy(example_input(attrs, 64, 128, seed=2))
    coarse = torch.tanh(torch.randn(1, 3, 64, 128)) if net == "refine" else None
    with torch.no_grad():
        if net == "visib":  # from depth: any channel count in, channel 0 read
            want, lean = FromDepth(model)(x, coarse), Lean(model, ("z",), read=("z",))
            feeds = {"features": x}
        else:
            want, lean = Exported(model, attrs)(x, coarse), Lean(model, attrs)
            feeds = {k: torch.from_numpy(v) for k, v in split_descriptors(x.numpy(), attrs).items()}
        got = lean(*[coarse if n == "coarse" else feeds[n] for n in lean.input_names])
    assert want.abs().max() > 1e-2  # a net that outputs something
    assert torch.allclose(got, want, atol=1e-5, rtol=1e-5)


def test_lean_skips_absent_inputs_and_refuses_a_bad_layout():
    model = InversionNet("coarse", FULL_ATTRS, 1 / 16, shared=True, fill=True, embed=4)
    first = model.unet.encoder[0][0]
    assert first.in_channels == 1 + 128 + 3 + 2 + 4 + 4
    # z alone: depth and the fills; D, C, the code and the (zero) flags dropped. With all
    # three, the descriptors' empty value (-1) and the flags fold into one plane of ones,
    # and the descriptors themselves go through SparseConv.
    assert Lean(model, ("z",)).first.weight.shape[1] == 1 + 4
    assert Lean(model, FULL_ATTRS).first.weight.shape[1] == 1 + 3 + 4 + 4 + 1
    assert Lean(model, FULL_ATTRS).input_names == ["features", "descriptors", "pixels"]
    with pytest.raises(ValueError, match="blocks hold 5 channels"):
        BlockConv(first, [Block(1), Block(4)])
    with pytest.raises(ValueError, match="shared net with fills"):
        Lean(InversionNet("coarse", FULL_ATTRS, 1 / 16), FULL_ATTRS)


def test_blocked_convs_get_zero_planes_up_to_onnxruntimes_channel_block():
    conv = torch.nn.Conv2d(25, 32, 3, padding=1)
    lean = BlockConv(conv, [Block(20), Block(5)])
    assert lean.weight.shape[1] == 32 and not lean.weight[:, 25:].any()
    x = [torch.randn(1, 20, 8, 8), torch.randn(1, 5, 8, 8)]
    assert torch.allclose(lean(x), conv(torch.cat(x, 1)), atol=1e-6)


@pytest.mark.parametrize("stride, kernel", [(1, 3), (2, 4)])
def test_a_sparse_conv_of_a_few_points_equals_the_dense_conv_borders_included(stride, kernel):
    gen = torch.Generator().manual_seed(3)
    weight = torch.randn(6, 5, kernel, kernel, generator=gen)
    h, w = 8, 12
    pixels = torch.tensor([0, 5, w - 1, w, 3 * w + 7, h * w - w, h * w - 1])  # corners, edges
    values = torch.randn(len(pixels), 5, generator=gen)
    dense = torch.zeros(5, h * w)
    dense[:, pixels] = values.t()
    want = F.conv2d(dense.reshape(1, 5, h, w), weight, None, stride, 1)
    got = SparseConv(weight, stride, 1)(values, pixels, h, w)
    assert torch.allclose(got, want, atol=1e-5)
    none = SparseConv(weight, stride, 1)(values[:0], pixels[:0], h, w)
    assert none.shape == want.shape and not none.any()


@pytest.mark.parametrize("leaky", [False, True])
def test_a_subpixel_decoder_layer_equals_the_upsampled_conv(leaky):
    layer = _randomised(torch.nn.Sequential(*conv(6, 4, leaky)), 5)
    x = torch.randn(1, 6, 5, 7)
    want = layer(F.interpolate(x, scale_factor=2.0, mode="nearest"))
    assert torch.allclose(Subpixel(layer)(x), want, atol=1e-5)


def test_fit_refuses_to_overwrite_a_run_and_a_bad_variant(cache, tmp_path):
    (tmp_path / "last.pt").write_bytes(b"")
    result = CliRunner().invoke(main, ["train", "fit", str(cache), str(tmp_path)])
    assert result.exit_code == 2 and "--resume" in result.output
    result = CliRunner().invoke(
        main, ["train", "fit", str(cache), str(tmp_path / "x"), "--attrs", "D,C"]
    )
    assert result.exit_code == 2 and "every variant needs z" in result.output


def test_resume_keeps_the_runs_rate_unless_a_new_one_is_given(cache, tmp_path):
    args = ["train", "fit", str(cache), str(tmp_path), "--size", "64", "--width", "0.0625"]
    args += ["--val-images", "1", "--train-scenes", "room", "--val-scenes", "room", "--quiet"]
    rates = []
    for extra in (
        ["--steps", "1", "--lr", "3e-4"],
        ["--steps", "2", "--resume"],
        ["--steps", "3", "--resume", "--lr", "5e-5"],
    ):
        result = CliRunner().invoke(main, [*args, *extra])
        assert result.exit_code == 0, result.output
        ckpt = torch.load(tmp_path / "last.pt", map_location="cpu", weights_only=False)
        rates.append((ckpt["state"]["step"], ckpt["config"]["lr"]))
    assert rates == [(1, 3e-4), (2, 3e-4), (3, 5e-5)]


def test_a_compact_checkpoint_resumes_training_where_it_stopped(cache, tmp_path):
    """fp16 weights without Adam state: same step, nearly the same weights, training goes on."""
    from sfmaudit.train.fit import compact_checkpoint

    Trainer(_cfg(steps=2), cache, tmp_path / "a").fit(progress=False)
    full = tmp_path / "a" / "last.pt"
    small = tmp_path / "b" / "last.pt"
    compact_checkpoint(full, small)
    assert small.stat().st_size < 0.5 * full.stat().st_size
    a, cfg_a, state_a = load_checkpoint(full)
    b, cfg_b, state_b = load_checkpoint(small)
    assert cfg_a == cfg_b and state_a == state_b
    for (name, x), y in zip(a.state_dict().items(), b.state_dict().values(), strict=True):
        assert y.dtype == x.dtype, name
        torch.testing.assert_close(y, x, atol=2e-3, rtol=1e-3, msg=name)
    resumed = Trainer(_cfg(steps=3), cache, tmp_path / "b")
    resumed.restore(small)
    assert resumed.state.step == 2
    assert resumed.fit(progress=False).step == 3


def test_single_photos_replace_about_their_share_of_each_batch(cache, tmp_path):
    import cv2
    from skimage import data

    photos = tmp_path / "photos"
    photos.mkdir()
    cv2.imwrite(str(photos / "coffee.jpg"), data.coffee()[..., ::-1])
    cfg = _cfg(single=str(photos), single_fraction=0.5, batch=8)
    trainer = Trainer(cfg, cache, tmp_path / "run")
    drawn = [s.scene for step in range(4) for s in trainer.draw(step)]
    assert 8 <= drawn.count("single") <= 24 and drawn.count("room") >= 8
    again = [s.scene for step in range(4) for s in trainer.draw(step)]
    assert again == drawn  # seeded
    assert trainer.train_step(0)["loss"] > 0
