"""`train patch-refine` / `export-patch-refine`: the RefineNet that reads pasted patches.

`patches zD+G` blends decoded patches over the cascade's image by a fixed rule; the cascade
never sees the patches. This net does: given the cascade image, the pasted patches' mean and
coverage, flags (colour shipped; shapes true or inferred) and the colourless cascade's image,
it predicts the photo as a residual over that blend, its last conv zeroed so that training
starts exactly at the blend (it begins no weaker than the attack it extends). Trained on
`train patchdata` arrays with 1 - SSIM (what the audit gates on) plus L1, and optionally a
hinge where a crop scores below what the attacks reading fewer attributes reach.
"""

from __future__ import annotations

import json
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from ..patch_refine import CHANNELS, net_input
from .losses import ssim_loss
from .nets import SIZE_MULTIPLE

OLD_CHANNELS = 9  # the first nets read no subset image: their stem is widened with zeros
NO_SUBSET = 0.15  # share of colour samples without the colourless cascade (`--no-subsets`)
WIDTHS = (16, 32, 48, 64, 96, 128, 128)  # full resolution down to 1/64
BASES = {False: "base_zD", True: "base_zDC"}
PASTES = {False: "G", True: "K"}


def block(cin: int, cout: int, stride: int = 1) -> nn.Sequential:
    """3×3 conv (stride 1 or 2), BN, leaky ReLU."""
    return nn.Sequential(
        nn.Conv2d(cin, cout, 3, stride, 1, bias=False), nn.BatchNorm2d(cout), nn.LeakyReLU(0.2)
    )


class PatchRefineNet(nn.Module):
    """A compact U-Net residual over `patches.blend(base, pasted)`, in logit space: few
    channels at full resolution (the patches' detail passes through the blend), most at 1/16."""

    def __init__(self, width: float = 1.0):
        super().__init__()
        chans = [max(8, int(round(c * width))) for c in WIDTHS]
        self.stem = block(CHANNELS, chans[0])
        self.down = nn.ModuleList(block(a, b, 2) for a, b in zip(chans, chans[1:], strict=False))
        self.up = nn.ModuleList(block(b + a, a) for a, b in zip(chans[:-1], chans[1:], strict=True))
        self.head = nn.Conv2d(chans[0], 3, 3, 1, 1)
        nn.init.zeros_(self.head.weight)  # training starts exactly at the blend
        nn.init.zeros_(self.head.bias)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """(B, 12, H, W) -> (B, 3, H, W) image in [-1, 1]; H, W multiples of 64."""
        base, mean, cover = x[:, :3], x[:, 3:6], x[:, 6:7]
        start = (cover * mean + (1 - cover) * base).clamp(-0.99, 0.99)
        feats = [self.stem(x)]
        for layer in self.down:
            feats.append(layer(feats[-1]))
        y = feats.pop()
        for layer in reversed(self.up):
            skip = feats.pop()
            y = layer(torch.cat([F.interpolate(y, size=skip.shape[-2:], mode="nearest"), skip], 1))
        return torch.tanh(self.head(y) + 0.5 * torch.log((1 + start) / (1 - start)))


def inputs(view: dict, colour: bool, true_shapes: bool, subset: bool = True) -> np.ndarray:
    """(12, H, W) float32 net input of one camera's arrays (as scanning lays it out);
    `subset=False`: as a scan without the colourless cascade gives it (its own base)."""
    tag = PASTES[true_shapes]
    base = view[BASES[colour]].astype(np.float32) / 255
    mean = view[f"mean_{tag}"].astype(np.float32) / 255
    cover = view[f"cover_{tag}"].astype(np.float32) / 255
    less = view[BASES[False]].astype(np.float32) / 255 if subset else base
    return net_input(base, mean, cover, colour, true_shapes, less)


def colourless(x: torch.Tensor) -> torch.Tensor:
    """The inputs the same patches give the net without colour: the subset image as base."""
    out = x.clone()
    out[:, :3] = x[:, 9:12]
    out[:, 7] = 0
    return out


def load_views(root: Path, scenes: list[str]) -> list[dict]:
    """Every camera's arrays of `scenes` under `root` (the `train patchdata` output)."""
    views = []
    for name in scenes:
        index = json.loads((root / name / "index.json").read_text())
        for v in index["views"]:
            with np.load(root / name / v["file"]) as z:
                views.append({k: z[k] for k in z.files} | {"scene": name, "name": v["name"]})
    return views


def sample_batch(views: list[dict], rng: np.random.Generator, batch: int, crop: int):
    """Random cameras, settings, crops and flips: (input, target) tensors."""
    xs, ys = [], []
    for _ in range(batch):
        v = views[rng.integers(len(views))]
        colour = bool(rng.integers(2))
        x = inputs(v, colour, bool(rng.random() < 0.3), not colour or rng.random() >= NO_SUBSET)
        y = v["photo"].astype(np.float32).transpose(2, 0, 1) / 127.5 - 1
        h, w = y.shape[1:]
        top, left = rng.integers(h - crop + 1), rng.integers(w - crop + 1)
        window = (slice(None), slice(top, top + crop), slice(left, left + crop))
        x, y = x[window], y[window]
        if rng.integers(2):
            x, y = x[:, :, ::-1], y[:, :, ::-1]
        xs.append(np.ascontiguousarray(x))
        ys.append(np.ascontiguousarray(y))
    return torch.from_numpy(np.stack(xs)), torch.from_numpy(np.stack(ys))


def padded(x: torch.Tensor) -> tuple[torch.Tensor, int, int]:
    """`x` replicate-padded to multiples of the U-Net's 64, and its original size."""
    h, w = x.shape[-2:]
    ph, pw = -h % SIZE_MULTIPLE, -w % SIZE_MULTIPLE
    return F.pad(x, (0, pw, 0, ph), mode="replicate"), h, w


def run_full(net: PatchRefineNet, x: np.ndarray) -> np.ndarray:
    """The net on one whole camera: (H, W, 3) image in [0, 1]."""
    with torch.no_grad():
        t, h, w = padded(torch.from_numpy(x)[None])
        out = net(t)[0, :, :h, :w]
    return ((out.numpy().transpose(1, 2, 0) + 1) / 2).clip(0, 1)


def evaluate(net: PatchRefineNet, views: list[dict]) -> dict[str, float]:
    """Mean SSIM (the scan's measure) of the blend and of the net, per setting, of the cascade
    images alone, and the share of cameras where the net scores below the cascade it reads."""
    from ..scores import Target, score

    net.eval()
    sums: dict[str, list[float]] = {}
    for v in views:
        target = Target.of(v["photo"].astype(np.float32) / 255)
        for colour in (False, True):
            key = "zDC" if colour else "zD"
            base = v[BASES[colour]].astype(np.float32) / 255
            cascade = score(base, target).ssim
            sums.setdefault(f"cascade {key}", []).append(cascade)
            for true_shapes in (False, True):
                x = inputs(v, colour, true_shapes)
                name = f"{key}+{PASTES[true_shapes]}"
                mine = score(run_full(net, x), target).ssim
                sums.setdefault(f"patches {name}", []).append(score(_blend01(x), target).ssim)
                sums.setdefault(f"net {name}", []).append(mine)
                sums.setdefault(f"loses {name}", []).append(float(mine < cascade))
                if colour:  # against every attack reading fewer attributes
                    less = max(sums[f"net zD+{PASTES[true_shapes]}"][-1], sums["cascade zD"][-1])
                    less = max(less, sums[f"patches zD+{PASTES[true_shapes]}"][-1])
                    sums.setdefault(f"loses to less {name}", []).append(float(mine < less))
    net.train()
    return {k: float(np.mean(s)) for k, s in sums.items()}


def _blend01(x: np.ndarray) -> np.ndarray:
    """The fixed-rule blend of one input, (H, W, 3) in [0, 1] (what `patches.blend` gives)."""
    cover = x[6][None]
    out = cover * x[3:6] + (1 - cover) * x[:3]
    return ((out.transpose(1, 2, 0) + 1) / 2).clip(0, 1)


@dataclass
class PatchRefineConfig:
    """Training settings."""

    steps: int = 3000
    batch: int = 8
    crop: int = 192
    lr: float = 1e-3
    width: float = 1.0
    l1: float = 0.5
    hinge: float = 0.0  # weight of `losing`: the crop's SSIM below its cascade image's
    seed: int = 0
    threads: int = 2
    eval_every: int = 250


def fit_patch_refine(
    root: Path, train: list[str], val: list[str], run_dir: Path, cfg: PatchRefineConfig
) -> dict:
    """Train (resuming from run_dir/last.pt), keeping the best validation SSIM's weights."""
    torch.set_num_threads(cfg.threads)
    torch.manual_seed(cfg.seed)
    run_dir.mkdir(parents=True, exist_ok=True)
    views, held = load_views(root, train), load_views(root, val)
    net = PatchRefineNet(cfg.width)
    opt = torch.optim.Adam(net.parameters(), cfg.lr)
    last, step, best = run_dir / "last.pt", 0, None
    if last.is_file():
        state = torch.load(last, weights_only=False, map_location="cpu")
        grown = state["model"]["stem.0.weight"].shape[1] != CHANNELS
        net.load_state_dict(widened(state["model"]))
        if "optim" in state and not grown:  # a widened stem starts Adam and the best afresh
            opt.load_state_dict(state["optim"])
        step, best = state["step"], None if grown else state.get("best")
        if state.get("data") != root.name:  # its record was measured on other patch data
            best = None
    sched = lambda s: 0.5 * (1 + np.cos(np.pi * min(s / cfg.steps, 1.0)))  # noqa: E731
    start = time.time()

    def checkpoint(loss: float | None) -> None:
        """Evaluate, log, keep the best and the last state."""
        nonlocal best
        metrics = evaluate(net, held)
        gain = _gain(metrics)
        record = {"step": step, "loss": loss, "s": round(time.time() - start, 1)}
        log.write(json.dumps(record | {"gain": gain} | metrics) + "\n")
        log.flush()
        if best is None or gain > best["gain"]:
            best = metrics | {"gain": gain, "step": step}
            keep = {"model": net.state_dict(), "step": step, "config": asdict(cfg)}
            torch.save(keep, run_dir / "best.pt")
        state = {"model": net.state_dict(), "optim": opt.state_dict(), "step": step}
        state |= {"best": best, "config": asdict(cfg), "train": train, "val": val}
        state["data"] = root.name
        torch.save(state, run_dir / "tmp.pt")
        (run_dir / "tmp.pt").replace(last)

    with open(run_dir / "log.jsonl", "a") as log:
        if step and best is None:  # resumed on new data (or widened): measure the start
            checkpoint(None)
        while step < cfg.steps:
            rng = np.random.default_rng([cfg.seed, step])
            x, y = sample_batch(views, rng, cfg.batch, cfg.crop)
            for g in opt.param_groups:
                g["lr"] = cfg.lr * sched(step)
            pred = net(x)
            loss = ssim_loss(pred, y) + cfg.l1 * (pred - y).abs().mean()
            if cfg.hinge:  # never lose to less: a penalty per crop where it does
                loss = loss + cfg.hinge * losing(pred, references(net, x), y)
            opt.zero_grad()
            loss.backward()
            opt.step()
            step += 1
            if step % cfg.eval_every == 0 or step == cfg.steps:
                checkpoint(float(loss.detach()))
    return best or {}


def references(net: PatchRefineNet, x: torch.Tensor) -> list[torch.Tensor]:
    """What each crop must not lose to: the cascade image it reads and, where it reads colour,
    the colourless cascade's and the net's own output without colour (all reading less)."""
    refs = [x[:, :3], x[:, 9:12]]
    has_colour = x[:, 7, 0, 0] > 0.5
    if has_colour.any():
        with torch.no_grad():
            net.eval()
            less = net(colourless(x))
            net.train()
        refs.append(torch.where(has_colour[:, None, None, None], less, x[:, :3]))
    return refs


def losing(pred: torch.Tensor, refs: list[torch.Tensor], target: torch.Tensor) -> torch.Tensor:
    """Mean over the batch of how far each crop's SSIM falls below the best of `refs`'."""
    one = lambda a, i: ssim_loss(a[i : i + 1], target[i : i + 1])  # noqa: E731
    gaps = [
        one(pred, i) - torch.stack([one(r, i) for r in refs]).min().detach()
        for i in range(len(pred))
    ]
    return torch.stack(gaps).clamp_min(0).mean()


def widened(model: dict) -> dict:
    """The float state dict; a stem that reads OLD_CHANNELS inputs gets zero weights for the
    new ones (the same function, so training resumes where the narrower net stopped)."""
    out = {k: v.float() for k, v in model.items()}
    w = out["stem.0.weight"]
    if w.shape[1] == OLD_CHANNELS:
        pad = torch.zeros(w.shape[0], CHANNELS - OLD_CHANNELS, *w.shape[2:])
        out["stem.0.weight"] = torch.cat([w, pad], 1)
    return out


def _gain(metrics: dict[str, float]) -> float:
    """Mean SSIM gain of the net over the blend it starts from, over the four settings."""
    names = [k[4:] for k in metrics if k.startswith("net ")]
    return float(np.mean([metrics[f"net {n}"] - metrics[f"patches {n}"] for n in names]))


# ---------------------------------------------------------------- export


def load_patch_refine(path: Path) -> tuple[PatchRefineNet, dict]:
    """The net of a checkpoint (best.pt, last.pt or a compact one) and its step."""
    state = torch.load(path, weights_only=False, map_location="cpu")
    beside = path.with_name("last.pt")  # the first run's best.pt kept no config
    if "config" not in state and beside.is_file() and beside != path:
        state["config"] = torch.load(beside, weights_only=False, map_location="cpu")["config"]
    cfg = state.get("config") or asdict(PatchRefineConfig())
    net = PatchRefineNet(cfg["width"])
    net.load_state_dict(widened(state["model"]))
    return net.eval(), {"step": state["step"], "config": cfg}


def compact_patch_refine(run_dir: Path, out: Path) -> None:
    """The best weights (fp16), step, config and record without optimiser state: small enough
    to commit, and `fit_patch_refine` resumes from it when copied to RUN_DIR/last.pt."""
    net, record = load_patch_refine(run_dir / "best.pt")
    last = torch.load(run_dir / "last.pt", weights_only=False, map_location="cpu")
    state = {"model": {k: v.half() for k, v in net.state_dict().items()}, "step": record["step"]}
    state |= {k: last.get(k) for k in ("config", "best", "train", "val", "data")}
    out.parent.mkdir(parents=True, exist_ok=True)
    torch.save(state, out)


def export_patch_refine(run_dir: Path, models_dir: Path, size: int) -> dict:
    """run_dir/best.pt as models_dir/patch_refine.onnx (fp16 weights), recorded as the
    manifest's "patch_refine" with its training record and validation."""
    import onnxruntime as ort

    from .export import store_fp16
    from .export_reid import sha256, write_manifest_key

    net, record = load_patch_refine(run_dir / "best.pt")
    last = torch.load(run_dir / "last.pt", weights_only=False, map_location="cpu")
    path = models_dir / "patch_refine.onnx"
    rng = np.random.default_rng(1)
    x = rng.uniform(-1, 1, (1, CHANNELS, 128, 192)).astype(np.float32)
    x[:, 6:9] = (x[:, 6:9] + 1) / 2  # coverage and flags in [0, 1]
    with torch.no_grad():
        want = net(torch.from_numpy(x)).numpy()
        torch.onnx.export(
            net,
            (torch.from_numpy(x),),
            str(path),
            input_names=["x"],
            output_names=["out"],
            dynamic_axes={"x": {2: "H", 3: "W"}, "out": {2: "H", 3: "W"}},
            opset_version=17,
            dynamo=False,
        )
    store_fp16(path)
    session = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    diff = float(np.abs(session.run(None, {"x": x})[0] - want).max())
    entry = {
        "file": path.name,
        "sha256": sha256(path),
        "bytes": path.stat().st_size,
        "opset": 17,
        "size": size,
        "size_multiple": SIZE_MULTIPLE,
        "inputs": {
            "x": "1x12xHxW: base RGB, patch mean RGB (both [-1, 1]), coverage w / (w + PRIOR), "
            "colour shipped, shapes true (0 / 1 planes), the colourless cascade's RGB ([-1, 1]; "
            "the base where none ran)"
        },
        "output": "out: 1x3xHxW image in [-1, 1]",
        # "steps": the cumulative steps behind these weights (a resumed run adds to them).
        "training": {**record["config"], "schedule_steps": record["config"]["steps"]}
        | {
            "steps": record["step"],
            "scenes": last.get("train"),
            "validation_scenes": last.get("val"),
        },
        "validation": last.get("best"),
        "parity_max_abs_diff": diff,
        "weights": "fp16",
    }
    write_manifest_key(models_dir, "patch_refine", entry)
    return entry
