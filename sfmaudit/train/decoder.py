"""The descriptor decoder: a SIFT descriptor -> the colour patch it describes, in its frame.

Dense per-keypoint supervision (`keypoints.py`: millions of descriptor / patch pairs from single
photos and scene views) at large batch: an MLP learns in CPU-minutes what a U-Net would need
hours to pick up from sparse feature maps. Exported as its own small ONNX graph; the scan pastes
its patches through each keypoint's affine shape (`sfmaudit.keypoints.paste_patches`).
"""

from __future__ import annotations

import json
import math
import time
import warnings
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch
from torch import nn

from ..keypoints import PATCH, SUPPORT

DESCRIPTOR_SCALE = 1 / 128  # uint8 RootSIFT (mean ~33) to O(1)


class DescriptorDecoder(nn.Module):
    """MLP: (N, 128) uint8-valued descriptors -> (N, PATCH, PATCH, 3) RGB in [0, 1]."""

    def __init__(self, hidden: int = 768, layers: int = 3, patch: int = PATCH):
        super().__init__()
        dims = [128] + [hidden] * layers
        blocks: list[nn.Module] = []
        for a, b in zip(dims[:-1], dims[1:], strict=True):
            blocks += [nn.Linear(a, b), nn.ReLU()]
        self.body = nn.Sequential(*blocks, nn.Linear(hidden, patch * patch * 3))
        self.patch = patch

    def forward(self, descriptors: torch.Tensor) -> torch.Tensor:
        y = self.body(descriptors * DESCRIPTOR_SCALE)
        return torch.sigmoid(y).reshape(-1, self.patch, self.patch, 3)


@dataclass(frozen=True)
class DecoderConfig:
    """One decoder training run."""

    steps: int = 4000
    batch: int = 4096
    lr: float = 2e-3
    hidden: int = 768
    layers: int = 3
    seed: int = 0
    threads: int = 1


def load_pairs(paths: list[Path]) -> tuple[np.ndarray, np.ndarray]:
    """(descriptors (N, 128) u8, patches (N, P, P, 3) u8) of the patch-sampled keypoints."""
    descs, patches = [], []
    for path in paths:
        with np.load(path) as z:
            counts, starts = z["counts"], np.cumsum(z["counts"]) - z["counts"]
            rows = np.repeat(starts, z["patch_counts"]) + z["patch_index"]
            descs.append(z["descriptors"][rows])
            patches.append(z["patches"])
            assert len(rows) == len(patches[-1]) and counts.sum() == len(z["descriptors"])
    return np.concatenate(descs), np.concatenate(patches)


def evaluate(model: DescriptorDecoder, descs: np.ndarray, patches: np.ndarray) -> dict:
    """L1 and per-keypoint correlation (grey, centre 2/3 of the support) on held-out pairs."""
    model.eval()
    with torch.no_grad():
        pred = torch.cat(
            [
                model(torch.from_numpy(descs[i : i + 8192]).float())
                for i in range(0, len(descs), 8192)
            ]
        ).numpy()
    true = patches.astype(np.float32) / 255
    m = PATCH // 6
    g_pred = pred[:, m:-m, m:-m].mean(-1).reshape(len(pred), -1)
    g_true = true[:, m:-m, m:-m].mean(-1).reshape(len(true), -1)
    a, b = g_pred - g_pred.mean(1, keepdims=True), g_true - g_true.mean(1, keepdims=True)
    corr = (a * b).sum(1) / np.sqrt((a**2).sum(1) * (b**2).sum(1) + 1e-12)
    mean_patch = true.mean(0, keepdims=True)
    model.train()
    return {
        "l1": float(np.abs(pred - true).mean()),
        "l1_mean_patch": float(np.abs(mean_patch - true).mean()),
        "corr": float(np.nanmean(corr)),
        "pairs": len(descs),
    }


def fit_decoder(
    train: list[Path], val: list[Path], out: Path, config: DecoderConfig, log=print
) -> dict:
    """Train on `train` sets, validate on `val`, save `out/decoder.pt` + `out/log.json`."""
    torch.manual_seed(config.seed)
    torch.set_num_threads(config.threads)
    descs, patches = load_pairs(train)
    val_d, val_p = load_pairs(val)
    rng = np.random.default_rng(config.seed)
    pick = rng.permutation(len(val_d))[:50_000]
    val_d, val_p = val_d[pick], val_p[pick]
    log(f"{len(descs):,} training pairs, {len(val_d):,} validation pairs")
    model = DescriptorDecoder(config.hidden, config.layers)
    opt = torch.optim.Adam(model.parameters(), lr=config.lr)
    sched = torch.optim.lr_scheduler.LambdaLR(
        opt, lambda s: 0.5 * (1 + math.cos(math.pi * min(s / config.steps, 1.0)))
    )
    out.mkdir(parents=True, exist_ok=True)
    history, start = [], time.time()
    for step in range(1, config.steps + 1):
        rows = rng.integers(0, len(descs), config.batch)
        d = torch.from_numpy(descs[rows]).float()
        t = torch.from_numpy(patches[rows]).float() / 255
        with torch.autocast("cpu", dtype=torch.bfloat16):
            pred = model(d)
        loss = (pred.float() - t).abs().mean()
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        sched.step()
        if step % 500 == 0 or step == config.steps:
            metrics = {"step": step, "loss": loss.item(), "s": round(time.time() - start, 1)}
            metrics.update(evaluate(model, val_d, val_p))
            history.append(metrics)
            log(json.dumps(metrics))
            torch.save({"config": asdict(config), "state": model.state_dict()}, out / "decoder.pt")
    result = {
        "config": asdict(config),
        "support": SUPPORT,
        "patch": PATCH,
        "sets": {"train": [p.name for p in train], "val": [p.name for p in val]},
        "history": history,
    }
    (out / "log.json").write_text(json.dumps(result, indent=1))
    return result


def load_decoder(path: Path) -> DescriptorDecoder:
    """A trained decoder from `decoder.pt`."""
    ckpt = torch.load(path, map_location="cpu", weights_only=True)
    model = DescriptorDecoder(ckpt["config"]["hidden"], ckpt["config"]["layers"])
    model.load_state_dict(ckpt["state"])
    return model.eval()


def export_decoder(model: DescriptorDecoder, path: Path) -> float:
    """ONNX (opset 17, dynamic N) with fp16 weights, fp32 compute; returns the parity max diff."""
    import onnx

    from .export_reid import compress_weights

    tmp = path.with_suffix(".fp32.tmp")
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # the TorchScript exporter's deprecation notice
            torch.onnx.export(
                model.eval(),
                (torch.zeros(4, 128),),
                str(tmp),
                input_names=["descriptors"],
                output_names=["patches"],
                dynamic_axes={"descriptors": {0: "n"}, "patches": {0: "n"}},
                opset_version=17,
                dynamo=False,
            )
        onnx.save(compress_weights(onnx.load(str(tmp)), "fp16"), str(path))
    finally:
        tmp.unlink(missing_ok=True)
    return parity(model, path)


def parity(model: DescriptorDecoder, path: Path) -> float:
    """Max |torch - onnxruntime| on random descriptors."""
    import onnxruntime as ort

    probe = np.random.default_rng(0).integers(0, 120, (256, 128)).astype(np.float32)
    with torch.no_grad():
        ref = model(torch.from_numpy(probe)).numpy()
    got = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"]).run(
        None, {"descriptors": probe}
    )[0]
    return float(np.abs(ref - got).max())


def install_decoder(run_dir: Path, models_dir: Path) -> dict:
    """Export `run_dir/decoder.pt` to `models_dir/decoder.onnx` and record it in the manifest."""
    from .export_reid import sha256, write_manifest_key

    model = load_decoder(run_dir / "decoder.pt")
    path = models_dir / "decoder.onnx"
    diff = export_decoder(model, path)
    log = json.loads((run_dir / "log.json").read_text())
    entry = {
        "file": path.name,
        "sha256": sha256(path),
        "bytes": path.stat().st_size,
        "opset": 17,
        "support": SUPPORT,
        "patch": PATCH,
        "input": {"name": "descriptors", "shape": "Nx128", "range": "uint8 SIFT values as float"},
        "output": {"name": "patches", "shape": f"Nx{PATCH}x{PATCH}x3", "range": "RGB in [0, 1]"},
        "frame": "COLMAP affine keypoint shape; patch spans support x support scales",
        "weights": "fp16 with a Cast; fp32 compute",
        "training": log["config"] | {"sets": log.get("sets")},
        "validation": log["history"][-1] if log["history"] else None,
        "parity_max_abs_diff": diff,
    }
    write_manifest_key(models_dir, "decoder", entry)
    return entry
