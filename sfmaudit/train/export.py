"""ONNX export of trained nets into models/, with manifest.json and an onnxruntime parity check.

The graph takes `FeatureMap.channels(attrs)[None]` (plus "coarse" for RefineNet); depth
normalisation and, for a shared net, the layout expansion and presence flags are inside it. A
shared net with fills is exported through `lean.Lean` (the same function, without the work of
its absent inputs; with D, the descriptors come apart as `cascade.split_descriptors` lays them
out); parity is always checked against the trained net's own forward.
"""

from __future__ import annotations

import json
import warnings
from pathlib import Path

import numpy as np
import torch
from torch import nn

from ..cascade import split_descriptors
from ..files import atomic_write
from ..models import sha256_file as sha256
from .fit import FitConfig, load_checkpoint
from .lean import Lean
from .nets import (
    FULL,
    SIZE_MULTIPLE,
    VARIANTS,
    InversionNet,
    expand_variant,
    in_channels,
    variant_key,
)

OPSET = 17
PARITY_TOL = 1e-3
MANIFEST_HEAD = {
    "format": 1,
    "channel_layout": ["depth", "sift x128", "rgb x3"],
    "input_scaling": {
        "depth": "camera z, 0 = empty (normalised inside the graph)",
        "sift": "u8 / 127.5 - 1, empty -1",
        "rgb": "u8 / 127.5 - 1, empty -1",
    },
    "output_scaling": "tanh in [-1, 1]; image = (out + 1) / 2",
}


class Exported(nn.Module):
    """A trained net fixed to one variant: (features[, coarse]) -> out, all in fp32."""

    def __init__(self, model: InversionNet, attrs: tuple[str, ...]):
        super().__init__()
        self.model, self.attrs = model, attrs

    def forward(self, features: torch.Tensor, coarse: torch.Tensor | None = None):
        if not self.model.shared:
            return self.model(features, coarse)
        full, flags = expand_variant(features, self.attrs)
        return self.model(full, coarse, flags)


class FromDepth(nn.Module):
    """A shared VisibNet fixed to depth alone, for every variant: any channel count in, only
    channel 0 (depth) read. Visibility is geometry; on the exact labels the descriptor and
    colour inputs made the shared net drop more visible points (sfmaudit/train/README.md)."""

    def __init__(self, model: InversionNet):
        super().__init__()
        self.model, self.attrs = model, ("z",)

    def forward(self, features: torch.Tensor, coarse: torch.Tensor | None = None):
        full, flags = expand_variant(features[:, :1], ("z",))
        return self.model(full, coarse, flags)


def example_input(attrs: tuple[str, ...], h: int, w: int, seed: int = 0) -> np.ndarray:
    """A feature-map-like (1, C, h, w) input: ~20 % of pixels hold a point."""
    rng = np.random.default_rng(seed)
    valid = rng.random((h, w)) < 0.2
    x = np.full((1, in_channels(attrs), h, w), -1, np.float32)
    x[0, 0] = np.where(valid, rng.uniform(0.5, 20, (h, w)), 0)
    x[0, 1:, valid] = rng.uniform(-1, 1, (int(valid.sum()), x.shape[1] - 1))
    return x


def _any_channels(module: nn.Module) -> bool:
    """Whether `module` reads depth from an input of any channel count (FromDepth's contract)."""
    return isinstance(module, FromDepth) or (isinstance(module, Lean) and module.any_channels)


def lean_or_exported(model: InversionNet, attrs: tuple[str, ...], from_depth: bool = False):
    """The module to export: `Lean` where it applies, else the trained net's own forward."""
    if model.shared and model.fill:
        return Lean(model, ("z",), read=("z",)) if from_depth else Lean(model, attrs)
    return FromDepth(model) if from_depth else Exported(model, attrs)


def graph_feeds(names: list[str], x: np.ndarray, attrs, coarse: np.ndarray | None = None):
    """Inputs by name for a graph reading `names`, from the dense input `x` of `attrs`."""
    feeds = split_descriptors(x, attrs) if "descriptors" in names else {"features": x}
    return feeds | ({"coarse": coarse} if "coarse" in names else {})


def export_onnx(module: nn.Module, path: Path, net: str) -> str:
    """Write `module` to `path` with dynamic H and W (multiples of 64; from depth: and C; the
    number of points N of a descriptor input); returns the manifest's "graph": "lean"
    (lean.py) or "full"."""
    attrs = FULL if _any_channels(module) else module.attrs
    x = example_input(attrs, SIZE_MULTIPLE, SIZE_MULTIPLE)
    names = getattr(module, "input_names", ["features", *["coarse"] * (net == "refine")])
    coarse = np.zeros((1, 3, SIZE_MULTIPLE, SIZE_MULTIPLE), np.float32)
    feeds = graph_feeds(names, x, attrs, coarse)
    args = tuple(torch.from_numpy(feeds[n]) for n in names)
    axes = {n: {0: "N"} if n in ("descriptors", "pixels") else {2: "H", 3: "W"} for n in names}
    axes["out"] = {2: "H", 3: "W"}
    if _any_channels(module):
        axes["features"][1] = "C"
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the TorchScript exporter's deprecation notice
        torch.onnx.export(
            module.eval(),
            args,
            str(path),
            dynamo=False,
            opset_version=OPSET,
            # Lean's decoder derives its phase kernels from the stored 3x3 weights in the
            # graph (onnxruntime folds them at load), so files keep the trained nets' size.
            do_constant_folding=not isinstance(module, Lean),
            input_names=names,
            output_names=["out"],
            dynamic_axes=axes,
        )
    return "lean" if isinstance(module, Lean) else "full"


def parity(module: Exported, path: Path, net: str, h: int = 128, w: int = 192, attrs=None) -> float:
    """Max abs difference of onnxruntime vs torch (fp32) on one input of size h×w.

    Images for CoarseNet and RefineNet; VisibNet's visible probability (its logits reach
    tens, where fp16 weights move them by 1e-3 and the probability by far less).
    """
    import onnxruntime as ort

    attrs = attrs or module.attrs
    x = example_input(attrs, h, w, seed=1)
    args = [torch.from_numpy(x)]
    coarse = None
    if net == "refine":
        coarse = np.tanh(np.random.default_rng(2).normal(size=(1, 3, h, w))).astype(np.float32)
        args.append(torch.from_numpy(coarse))
    with torch.no_grad():
        ref = module.eval()(*args).numpy()
    session = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    names = [i.name for i in session.get_inputs()]
    got = session.run(["out"], graph_feeds(names, x, attrs, coarse))[0]
    if got.shape != ref.shape:
        raise RuntimeError(f"{path.name}: onnxruntime gave {got.shape}, torch {ref.shape}")
    if net == "visib":  # what the scan thresholds is the probability, not the logit's scale
        got, ref = 1 / (1 + np.exp(-got)), 1 / (1 + np.exp(-ref))
    return float(np.abs(got - ref).max())


def manifest_entry(cfg: FitConfig, state: dict, variant: str, path: Path, diff: float) -> dict:
    """One `models` entry of manifest.json."""
    import onnx

    attrs = VARIANTS[variant]
    names = [i.name for i in onnx.load(str(path), load_external_data=False).graph.input]
    if "descriptors" in names:  # lean.Lean: the points' descriptors apart
        attrs = tuple(a for a in attrs if a != "D")
    inputs = {"features": f"1x{in_channels(attrs)}xHxW"}
    if "descriptors" in names:
        inputs["descriptors"] = "Nx128: the SIFT of the N pixels with depth > 0, scaled as sift"
        inputs["pixels"] = "N int64: their row-major index in features' HxW"
    if cfg.net == "refine":
        inputs["coarse"] = "1x3xHxW"
    last = (state["history"] or [{}])[-1]
    scores = last.get("variants", {}).get(variant, last)
    validation = {k: v for k, v in scores.items() if isinstance(v, float)}
    return {
        "net": cfg.net,
        "variant": variant,
        "file": path.name,
        "sha256": sha256(path),
        "inputs": inputs,
        "output": "out",
        "size_multiple": SIZE_MULTIPLE,
        "opset": OPSET,
        "training": {
            "size": cfg.size,
            "scenes": list(cfg.train_scenes),
            "validation_scenes": list(cfg.val_scenes),
            "steps": state["step"],
            "width": cfg.width,
            "batch": cfg.batch,
            "shared": cfg.shared,
            "fill": cfg.fill,
            "embed": cfg.embed,
            "seed": cfg.seed,
        },
        "validation": validation,
        "parity_max_abs_diff": diff,
    }


def write_manifest(models_dir: Path, entries: list[dict]) -> Path:
    """Merge `entries` into models_dir/manifest.json, replacing any same (net, variant)."""
    path = models_dir / "manifest.json"
    current = json.loads(path.read_text()) if path.is_file() else {}
    old = current.get("models", [])
    keys = {(e["net"], e["variant"]) for e in entries}
    models = [e for e in old if (e["net"], e["variant"]) not in keys] + entries
    models.sort(key=lambda e: (("visib", "coarse", "refine").index(e["net"]), e["variant"]))
    # Other top-level entries (the re-identification net's "reid") are kept as they are.
    doc = current | MANIFEST_HEAD | {"models": models}
    return atomic_write(path, json.dumps(doc, indent=2) + "\n")


def store_fp16(path: Path) -> None:
    """Rewrite the ONNX file at `path` with fp16 weights and fp32 compute (half the bytes)."""
    import onnx

    from .export_reid import compress_weights

    onnx.save(compress_weights(onnx.load(str(path)), "fp16"), str(path))


def export_from_depth(
    model: InversionNet, cfg: FitConfig, state: dict, models_dir: Path, variants, weights: str
) -> list[dict]:
    """One `visib_depth.onnx` (depth read, any channel count) listed for every variant."""
    module = FromDepth(model)
    path = models_dir / "visib_depth.onnx"
    graph = export_onnx(lean_or_exported(model, ("z",), from_depth=True), path, cfg.net)
    if weights == "fp16":
        store_fp16(path)
    diff = max(parity(module, path, cfg.net, attrs=VARIANTS[v]) for v in variants)
    if not diff <= PARITY_TOL:
        raise RuntimeError(f"{path.name}: onnxruntime differs from torch by {diff:.2e}")
    entries = []
    for variant in variants:
        entry = manifest_entry(cfg, state, "z", path, diff) | {"weights": weights, "graph": graph}
        z_scores = entry["validation"]
        entry |= {
            "variant": variant,
            "inputs": {"features": f"1x{in_channels(VARIANTS[variant])}xHxW (depth read)"},
            "visibility_from": "depth",
            "validation": z_scores,
        }
        entries.append(entry)
    write_manifest(models_dir, entries)
    return entries


def export_checkpoint(
    ckpt: Path,
    models_dir: Path,
    variants: tuple[str, ...] | None = None,
    weights: str = "fp16",
    visib_from_depth: bool = True,
) -> list[dict]:
    """Export a checkpoint (a shared net: once per variant), check parity, update the manifest.

    `weights="fp16"` stores weights as fp16 (compacted checkpoints hold fp16 already), so the
    four variant files of a shared net fit in `models/` beside the other nets. A shared
    VisibNet is exported from depth alone (`FromDepth`, one file) unless `visib_from_depth`
    is False.
    """
    model, cfg, state = load_checkpoint(ckpt)
    if variants is None:
        variants = tuple(VARIANTS) if cfg.shared else (variant_key(cfg.attrs),)
    unknown = [v for v in variants if v not in VARIANTS]
    if unknown:
        raise ValueError(f"unknown variants {unknown}: use {', '.join(VARIANTS)}")
    if not cfg.shared and variants != (variant_key(cfg.attrs),):
        raise ValueError(f"{ckpt} was trained for variant {variant_key(cfg.attrs)} only")
    models_dir.mkdir(parents=True, exist_ok=True)
    if cfg.net == "visib" and cfg.shared and visib_from_depth:
        return export_from_depth(model, cfg, state, models_dir, variants, weights)
    entries = []
    for variant in variants:
        module = Exported(model, VARIANTS[variant])
        path = models_dir / f"{cfg.net}_{variant}.onnx"
        graph = export_onnx(lean_or_exported(model, VARIANTS[variant]), path, cfg.net)
        if weights == "fp16":
            store_fp16(path)
        diff = parity(module, path, cfg.net)
        if not diff <= PARITY_TOL:
            raise RuntimeError(f"{path.name}: onnxruntime differs from torch by {diff:.2e}")
        entry = manifest_entry(cfg, state, variant, path, diff)
        entries.append(entry | {"weights": weights, "graph": graph})
    write_manifest(models_dir, entries)
    return entries
