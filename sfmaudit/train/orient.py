"""Keypoint geometry from context: each keypoint's orientation and scale from its neighbourhood.

The paper's setting ships one descriptor per point and no keypoint shape, so the release
attack's decoded patches cannot be pasted: their rotation and size are unknown. Both are
recoverable from context. A SIFT descriptor is computed in its keypoint's own frame, so how the
neighbours' descriptors sit around it (their offsets in the image) fixes the frame's rotation.

`OrientNet` scores each of `BINS` candidate rotations by how the neighbours' offsets, turned
into that candidate frame, fit the descriptors (rotation-equivariant by construction: the
same weights serve every candidate), plus a descriptor-only prior (photos are mostly upright).
Scale is regressed as log(scale / neighbourhood radius): the radius makes it scale-free.
Training samples neighbourhoods from random subsets of each photo's keypoints, because a map's
observed keypoints are sparser than a photo's full SIFT set.
"""

from __future__ import annotations

import json
import math
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch
from scipy.spatial import cKDTree
from torch import nn

from ..keypoints import angular_error_deg

BINS = 36
NEIGHBOURS = 16
HARMONICS = 8


def root_sift(descriptors: torch.Tensor) -> torch.Tensor:
    """uint8-valued SIFT (N..., 128) -> RootSIFT, unit length."""
    d = descriptors.float().clamp_min(0)
    return torch.sqrt(d / d.sum(-1, keepdim=True).clamp_min(1.0))


class OrientNet(nn.Module):
    """(descriptor, neighbours' descriptors and offsets) -> rotation logits (BINS) and log-scale.

    Each neighbour sends a message: H channels, each a Fourier series (HARMONICS terms) in the
    angle of its offset seen from a candidate frame, its coefficients an MLP of both
    descriptors and the distance. Summed over neighbours and read at every candidate rotation,
    then an MLP per rotation scores it: the same weights serve every candidate, so turning the
    image by a bin turns the scores by a bin, and the sums cost nothing per candidate.
    """

    def __init__(
        self, embed: int = 64, hidden: int = 128, harmonics: int = HARMONICS, spacing: bool = False
    ):
        super().__init__()
        self.harmonics, self.hidden = harmonics, hidden
        self.embed = nn.Sequential(nn.Linear(128, 256), nn.GELU(), nn.Linear(256, embed))
        self.message = nn.Sequential(
            nn.Linear(2 * embed + 2, 256),
            nn.GELU(),
            nn.Linear(256, 256),
            nn.GELU(),
            nn.Linear(256, hidden * 2 * harmonics),
        )
        self.head = nn.Sequential(
            nn.Linear(hidden + embed, hidden),
            nn.GELU(),
            nn.Linear(hidden, hidden),
            nn.GELU(),
            nn.Linear(hidden, 1),
        )
        self.prior = nn.Sequential(nn.Linear(embed, hidden), nn.GELU(), nn.Linear(hidden, BINS))
        self.scale = nn.Sequential(
            nn.Linear(hidden + embed, hidden), nn.GELU(), nn.Linear(hidden, 1)
        )
        # The offsets are scale-free, so the scale above is relative to the spacing; a map's
        # spacing says less about it than a photo's full set does. With `spacing` the head
        # also reads log2(spacing / image side) and corrects its scale from it (last layer
        # zero-initialised: a head trained without it computes the same function at first).
        self.spacing = None
        if spacing:
            self.spacing = nn.Sequential(
                nn.Linear(hidden + embed + 1, hidden), nn.GELU(), nn.Linear(hidden, 1)
            )
            nn.init.zeros_(self.spacing[-1].weight)
            nn.init.zeros_(self.spacing[-1].bias)
        theta = torch.arange(BINS) * (2 * math.pi / BINS)
        m = torch.arange(1, harmonics + 1)
        basis = torch.cat([torch.cos(m[:, None] * theta), torch.sin(m[:, None] * theta)])
        self.register_buffer("basis", basis.float(), persistent=False)  # (2M, BINS)

    def forward(
        self,
        centre: torch.Tensor,
        neighbours: torch.Tensor,
        offsets: torch.Tensor,
        spacing: torch.Tensor | None = None,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """centre (B, 128), neighbours (B, K, 128), offsets (B, K, 2) over the radius;
        spacing (B,): log2(radius / image side), read only by a head built with it."""
        b, k = neighbours.shape[:2]
        e_c = self.embed(root_sift(centre))  # (B, E)
        e_n = self.embed(root_sift(neighbours))  # (B, K, E)
        radius = offsets.norm(dim=-1).clamp_min(1e-6)
        rank = torch.linspace(0, 1, k, device=offsets.device).expand_as(radius)
        invariant = torch.cat(
            [e_c[:, None].expand_as(e_n), e_n, radius.log()[..., None], rank[..., None]], -1
        )
        cos, sin = harmonics_of(offsets / radius[..., None], self.harmonics)  # (B, K, M)
        # Each neighbour's coefficients a (on cos) and c (on sin) are the last layer of the
        # message MLP, linear in its hidden code: sum over neighbours before that layer, so it
        # runs once per point, not once per neighbour (the same sums, 5x fewer multiply-adds).
        code = self.message[:-1](invariant).float()  # (B, K, J)
        last = self.message[-1]
        w = last.weight.view(self.hidden, 2, self.harmonics, -1)  # (H, 2, M, J)
        bias = last.bias.view(self.hidden, 2, self.harmonics)
        g_cos = torch.einsum("bkj,bkm->bjm", code, cos)
        g_sin = torch.einsum("bkj,bkm->bjm", code, sin)
        s_cos, s_sin = cos.sum(1)[:, None], sin.sum(1)[:, None]  # (B, 1, M)
        a_cos = torch.einsum("hmj,bjm->bhm", w[:, 0], g_cos) + bias[:, 0] * s_cos
        a_sin = torch.einsum("hmj,bjm->bhm", w[:, 0], g_sin) + bias[:, 0] * s_sin
        c_cos = torch.einsum("hmj,bjm->bhm", w[:, 1], g_cos) + bias[:, 1] * s_cos
        c_sin = torch.einsum("hmj,bjm->bhm", w[:, 1], g_sin) + bias[:, 1] * s_sin
        # sum_j a cos(m(phi - t)) + c sin(m(phi - t)), expanded in cos(mt) and sin(mt).
        on_cos = a_cos + c_sin
        on_sin = a_sin - c_cos
        votes = torch.cat([on_cos, on_sin], -1) @ self.basis / k  # (B, H, BINS)
        votes = votes.transpose(1, 2)  # (B, BINS, H)
        per_bin = torch.cat([votes, e_c[:, None].expand(b, BINS, e_c.shape[-1])], -1)
        logits = self.head(per_bin)[..., 0] + self.prior(e_c)
        summary = torch.cat([votes.mean(1), e_c], -1)
        log_scale = self.scale(summary)[..., 0]
        if self.spacing is not None:
            log_scale = log_scale + self.spacing(torch.cat([summary, spacing[:, None]], -1))[..., 0]
        return logits.float(), log_scale.float()


def harmonics_of(unit: torch.Tensor, count: int) -> tuple[torch.Tensor, torch.Tensor]:
    """cos(m phi), sin(m phi) for m = 1..count of unit vectors (..., 2), by the angle-addition
    recursion: exact, and ONNX has no atan2. Image y points down and COLMAP's angle turns x
    towards y, so phi is measured as COLMAP measures a keypoint's orientation."""
    c1, s1 = unit[..., 0].float(), unit[..., 1].float()
    cos, sin = [c1], [s1]
    for _ in range(count - 1):
        c, s = cos[-1], sin[-1]
        cos.append(c * c1 - s * s1)
        sin.append(s * c1 + c * s1)
    return torch.stack(cos, -1), torch.stack(sin, -1)


def decode_angle(logits: torch.Tensor) -> torch.Tensor:
    """Angle in (-pi, pi] of the circular mean over the 3 bins around the argmax."""
    probs = torch.softmax(logits.float(), -1)
    top = probs.argmax(-1, keepdim=True)
    near = (top + torch.arange(-1, 2, device=logits.device)) % BINS
    w = probs.gather(-1, near)
    angles = near.float() * (2 * math.pi / BINS)
    return torch.atan2((w * torch.sin(angles)).sum(-1), (w * torch.cos(angles)).sum(-1))


def soft_target(angle: torch.Tensor) -> torch.Tensor:
    """(B, BINS) target splitting each angle between its two nearest bin centres."""
    pos = (angle % (2 * math.pi)) / (2 * math.pi / BINS)
    lo = pos.floor().long() % BINS
    frac = pos - pos.floor()
    target = torch.zeros(len(angle), BINS, device=angle.device)
    target.scatter_(1, lo[:, None], (1 - frac)[:, None])
    target.scatter_add_(1, ((lo + 1) % BINS)[:, None], frac[:, None])
    return target


# ---------------------------------------------------------------- data


@dataclass
class Photos:
    """Keypoints (x, y, scale, angle) and descriptors of many photos, with per-photo offsets."""

    keypoints: np.ndarray  # (M, 4) float32
    descriptors: np.ndarray  # (M, 128) uint8
    ends: np.ndarray  # (P,) cumulative counts
    sides: np.ndarray  # (P,) each photo's long side (pixels)

    @classmethod
    def load(cls, paths: list[Path], min_count: int = NEIGHBOURS + 8) -> Photos:
        """Every photo with enough keypoints from keypoint sets (`train keypoints`, `train
        map-keypoints`)."""
        kps, descs, counts, sides = [], [], [], []
        for path in paths:
            with np.load(path) as z:
                ends = np.cumsum(z["counts"])
                k, d = z["keypoints"], z["descriptors"]
                side = photo_sides(z, k, ends)
            for i, (a, b) in enumerate(zip(ends - np.diff(ends, prepend=0), ends, strict=True)):
                if b - a >= min_count:
                    kps.append(k[a:b])
                    descs.append(d[a:b])
                    counts.append(b - a)
                    sides.append(side[i])
        return cls(np.concatenate(kps), np.concatenate(descs), np.cumsum(counts), np.array(sides))

    def __len__(self) -> int:
        return len(self.ends)

    def photo(self, i: int) -> tuple[np.ndarray, np.ndarray]:
        """Keypoints and descriptors of photo i (its side: `sides[i]`)."""
        a = 0 if i == 0 else int(self.ends[i - 1])
        b = int(self.ends[i])
        return self.keypoints[a:b], self.descriptors[a:b]


def photo_sides(z, keypoints: np.ndarray, ends: np.ndarray) -> np.ndarray:
    """Each photo's long side: as a map set records it, from a photo set's sizes, or (a set
    without either) the extent of its keypoints."""
    if "sides" in z:
        return z["sides"].astype(np.float64)
    if "sizes" in z:
        return z["sizes"].max(1).astype(np.float64)
    starts = ends - np.diff(ends, prepend=0)
    return np.array([keypoints[a:b, :2].max() + 1 for a, b in zip(starts, ends, strict=True)])


def neighbourhoods(xy: np.ndarray, k: int = NEIGHBOURS) -> tuple[np.ndarray, np.ndarray]:
    """Indices (N, k) of each point's k nearest others, and offsets (N, k, 2) over the radius.

    The radius is each point's median neighbour distance, so offsets are scale-free.
    """
    k = min(k, len(xy) - 1)
    _, idx = cKDTree(xy).query(xy, k + 1)
    idx = idx[:, 1:]
    off = xy[idx] - xy[:, None]
    radius = np.median(np.linalg.norm(off, axis=-1), axis=1).clip(1e-3)
    return idx, (off / radius[:, None, None]).astype(np.float32), radius.astype(np.float32)


def sample_batch(photos: Photos, rng: np.random.Generator, batch: int, per_photo: int = 32):
    """A batch of neighbourhoods from random photos, each thinned to a random density:
    centre, neighbours, offsets, angle, log(scale / radius), log2(radius / side)."""
    cs, ns, os_, angles, scales, spacings = [], [], [], [], [], []
    while sum(len(c) for c in cs) < batch:
        i = int(rng.integers(len(photos)))
        kp, desc = photos.photo(i)
        keep = max(NEIGHBOURS + 4, int(len(kp) * rng.uniform(0.1, 1.0)))
        sub = np.sort(rng.permutation(len(kp))[:keep])
        kp, desc = kp[sub], desc[sub]
        idx, off, radius = neighbourhoods(kp[:, :2].astype(np.float64))
        pick = rng.permutation(len(kp))[:per_photo]
        cs.append(desc[pick])
        ns.append(desc[idx[pick]])
        os_.append(off[pick])
        angles.append(kp[pick, 3])
        scales.append(np.log(kp[pick, 2] / radius[pick]))
        spacings.append(np.log2(radius[pick] / photos.sides[i]))
    cat = lambda xs: torch.from_numpy(np.concatenate(xs)[:batch])  # noqa: E731
    floats = [cat(x).float() for x in (angles, scales, spacings)]
    return cat(cs), cat(ns), cat(os_), *floats


def fixed_batches(photos: Photos, seed: int, batches: int, batch: int) -> list[tuple]:
    """The same validation batches every time (seeded)."""
    rng = np.random.default_rng(seed)
    return [sample_batch(photos, rng, batch) for _ in range(batches)]


# ---------------------------------------------------------------- training


@dataclass(frozen=True)
class OrientConfig:
    """One training run of the orientation head."""

    steps: int = 6000
    batch: int = 256
    lr: float = 1e-3
    embed: int = 64
    hidden: int = 128
    seed: int = 0
    threads: int = 1
    spacing: bool = False  # the head also reads log2(spacing / side) for its scale
    scale_weight: float = 0.5
    eval_every: int = 250
    map_fraction: float = 0.5  # share of batches from map keypoint sets, where any are given
    schedule_from: int = 0  # the cosine schedule runs from this step (a fine-tune's start)


# What an orientation degree is worth against an octave of scale when picking the best
# checkpoint on maps: on the bundled room the true orientation (9 degrees off before) bought
# .04 SSIM and the true scale (0.4 octaves off) .065 (train/README.md, the geometry head).
DEG_PER_OCTAVE = 36.0


def evaluate(net: OrientNet, batches: list[tuple]) -> dict[str, float]:
    """Median angular error, share within 22.5 degrees, and scale error (log2 units)."""
    errs, serr = [], []
    net.eval()
    with torch.no_grad():
        for c, n, o, a, s, sp in batches:
            logits, log_scale = net(c, n, o, sp)
            errs.append(angular_error_deg(decode_angle(logits).numpy(), a.numpy()))
            serr.append(np.abs(log_scale.float().numpy() - s.numpy()) / math.log(2))
    net.train()
    e, se = np.concatenate(errs), np.concatenate(serr)
    return {
        "median_deg": float(np.median(e)),
        "within_22_5": float((e <= 22.5).mean()),
        "within_10": float((e <= 10).mean()),
        "scale_median_octaves": float(np.median(se)),
    }


def fit_orient(
    train: list[Path],
    val: list[Path],
    run_dir: Path,
    cfg: OrientConfig,
    maps: list[Path] = (),
    val_maps: list[Path] = (),
) -> dict:
    """Train (resuming from run_dir/last.pt), checkpointing and logging as it goes; with
    `maps` (`train map-keypoints` sets) a share of batches comes from maps' observed keypoints
    and the best checkpoint is the one whose geometry errs least on `val_maps`."""
    torch.manual_seed(cfg.seed)
    torch.set_num_threads(cfg.threads)
    run_dir.mkdir(parents=True, exist_ok=True)
    train_photos, val_photos = Photos.load(train), Photos.load(val)
    map_photos = Photos.load(list(maps)) if maps else None
    val_batches = fixed_batches(val_photos, 12345, 16, 256)
    map_batches = fixed_batches(Photos.load(list(val_maps)), 12345, 16, 256) if val_maps else None
    net = OrientNet(cfg.embed, cfg.hidden, spacing=cfg.spacing)
    opt = torch.optim.AdamW(net.parameters(), lr=cfg.lr, weight_decay=1e-4)
    step, best = 0, None
    last = run_dir / "last.pt"
    if last.is_file():
        state = torch.load(last, weights_only=False)
        widened = load_weights(net, state["model"])
        if "optim" in state and not widened:
            opt.load_state_dict(state["optim"])
        step, best = state["step"], state.get("best")
    log = (run_dir / "log.jsonl").open("a")
    start = time.time()

    def checkpoint() -> None:
        """Evaluate, log, keep the best and the last state."""
        nonlocal best
        metrics = evaluate(net, val_batches)
        if map_batches is not None:
            on_maps = evaluate(net, map_batches)
            metrics |= {f"map_{k}": v for k, v in on_maps.items()}
            metrics["cost"] = (
                on_maps["median_deg"] + DEG_PER_OCTAVE * on_maps["scale_median_octaves"]
            )
        record = {"step": step, "s": round(time.time() - start, 1)}
        log.write(json.dumps(record | metrics) + "\n")
        log.flush()
        key = "cost" if "cost" in metrics else "median_deg"
        if best is None or key not in best or metrics[key] < best[key]:
            best = metrics | {"step": step}
            best_state = {"model": net.state_dict(), "step": step, "config": asdict(cfg)}
            torch.save(best_state, run_dir / "best.pt")
        state = {"model": net.state_dict(), "optim": opt.state_dict(), "step": step}
        state |= {"best": best, "config": asdict(cfg)}
        state |= {"maps": [p.stem for p in maps], "val_maps": [p.stem for p in val_maps]}
        torch.save(state, run_dir / "tmp.pt")
        (run_dir / "tmp.pt").replace(last)

    if map_batches is not None and (best is None or "cost" not in best):
        checkpoint()  # the starting point, measured on maps: a fine-tune has to beat it
    rng = np.random.default_rng([cfg.seed, step])
    span = max(cfg.steps - cfg.schedule_from, 1)
    while step < cfg.steps:
        lr = cfg.lr * 0.5 * (1 + math.cos(math.pi * min((step - cfg.schedule_from) / span, 1.0)))
        for g in opt.param_groups:
            g["lr"] = max(lr, cfg.lr * 0.02)
        source = map_photos if map_photos and rng.random() < cfg.map_fraction else train_photos
        c, n, o, a, s, sp = sample_batch(source, rng, cfg.batch)
        # fp32: bf16 autocast is ~10x slower than fp32 on CPUs without AMX (this EPYC).
        logits, log_scale = net(c, n, o, sp)
        loss_a = -(soft_target(a) * torch.log_softmax(logits.float(), -1)).sum(-1).mean()
        loss_s = (log_scale.float() - s).abs().mean()
        loss = loss_a + cfg.scale_weight * loss_s
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        step += 1
        if step % cfg.eval_every == 0 or step == cfg.steps:
            checkpoint()
    return best or {}


def load_weights(net: OrientNet, weights: dict) -> bool:
    """Load a checkpoint's weights into `net`; True where `net` reads the spacing and the
    checkpoint did not (its spacing term stays at zero: the same function)."""
    got = net.load_state_dict({k: v.float() for k, v in weights.items()}, strict=False)
    if got.unexpected_keys or any(not k.startswith("spacing.") for k in got.missing_keys):
        raise RuntimeError(f"checkpoint does not fit the head: {got}")
    return bool(got.missing_keys)


# ---------------------------------------------------------------- export


def load_orient(path: Path) -> tuple[OrientNet, dict]:
    """The net of a checkpoint (best.pt, last.pt or a compact one) and its training record."""
    state = torch.load(path, weights_only=False, map_location="cpu")
    cfg = state.get("config") or asdict(OrientConfig())
    spacing = any(k.startswith("spacing.") for k in state["model"])  # older best.pt: no config
    net = OrientNet(cfg["embed"], cfg["hidden"], spacing=spacing)
    load_weights(net, state["model"])
    return net.eval(), {"step": state["step"], "config": cfg, "best": state.get("best")}


def compact_orient(run_dir: Path, out: Path) -> None:
    """The best weights (fp16), step and config without optimiser state: small enough to
    commit, and `fit_orient` resumes from it when copied to RUN_DIR/last.pt."""
    net, record = load_orient(run_dir / "best.pt")
    last = torch.load(run_dir / "last.pt", weights_only=False, map_location="cpu")
    state = {
        "model": {k: v.half() for k, v in net.state_dict().items()},
        "step": record["step"],
        "config": last.get("config"),
        "best": last.get("best"),
    }
    out.parent.mkdir(parents=True, exist_ok=True)
    torch.save(state, out)


def export_geometry(
    checkpoint: Path,
    models_dir: Path,
    sets: dict | None = None,
    alternative: Path | None = None,
    file: str = "geometry.onnx",
) -> dict:
    """`checkpoint`'s net as models_dir/`file`, recorded as the manifest's "geometry" (its
    validation from the run's last.pt beside it, which keeps the best record); with
    `alternative`, that checkpoint too (geometry_photos.onnx), as the entry's second head."""
    import onnxruntime as ort

    from .export_reid import sha256, write_manifest_key

    net, record = load_orient(checkpoint)
    last = checkpoint.with_name("last.pt")
    if last.is_file():  # best.pt holds weights and step only
        state = torch.load(last, weights_only=False, map_location="cpu")
        record["best"] = record["best"] or state.get("best")
        record["config"] = state.get("config") or record["config"]
        if state.get("maps"):  # a fine-tune on maps' observed keypoints
            sets = (sets or {}) | {"maps": state["maps"], "map_validation": state["val_maps"]}
    path = models_dir / file
    rng = np.random.default_rng(0)
    n, k = 37, NEIGHBOURS
    centre = torch.from_numpy(rng.integers(0, 120, (n, 128)).astype(np.float32))
    neighbours = torch.from_numpy(rng.integers(0, 120, (n, k, 128)).astype(np.float32))
    offsets = torch.from_numpy(rng.normal(0, 1, (n, k, 2)).astype(np.float32))
    inputs = {"centre": centre, "neighbours": neighbours, "offsets": offsets}
    if net.spacing is not None:
        inputs["spacing"] = torch.from_numpy(rng.uniform(-8, -3, n).astype(np.float32))
    with torch.no_grad():
        want = [t.numpy() for t in net(*inputs.values())]
        torch.onnx.export(
            net,
            tuple(inputs.values()),
            str(path),
            input_names=list(inputs),
            output_names=["logits", "log_scale"],
            dynamic_axes={name: {0: "N"} for name in inputs},
            opset_version=17,
            dynamo=False,
        )
    session = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    got = session.run(None, {name: t.numpy() for name, t in inputs.items()})
    diff = max(float(np.abs(a - b).max()) for a, b in zip(want, got, strict=True))
    entry = {
        "file": path.name,
        "sha256": sha256(path),
        "bytes": path.stat().st_size,
        "opset": 17,
        "bins": BINS,
        "neighbours": NEIGHBOURS,
        "inputs": {
            "centre": "Nx128 uint8 SIFT values as float",
            "neighbours": f"Nx{NEIGHBOURS}x128: the {NEIGHBOURS} nearest keypoints' descriptors",
            "offsets": f"Nx{NEIGHBOURS}x2: their offsets (pixels) over the median of their norms",
        }
        | (
            {"spacing": "N: log2(that median / the image's long side)"}
            if "spacing" in inputs
            else {}
        ),
        "outputs": {
            "logits": f"Nx{BINS}: orientation bin b at b*{360 // BINS} degrees (COLMAP angle)",
            "log_scale": "N: log(scale / the median neighbour distance)",
        },
        # "steps": the cumulative steps behind these weights (a resumed run adds to them).
        "training": {**record["config"], "schedule_steps": record["config"]["steps"]}
        | {"steps": record["step"], "sets": sets},
        "validation": record["best"],
        "parity_max_abs_diff": diff,
    }
    if file != "geometry.onnx":  # a nested entry: its caller records it
        return entry
    if alternative is not None:
        second = export_geometry(alternative, models_dir, PHOTO_SETS, file="geometry_photos.onnx")
        entry["alternative"] = second | {"used": "at its own scale, beside the calibrated head"}
    write_manifest_key(models_dir, "geometry", entry)
    return entry


# What the photo-only head was trained on (`train keypoints` sets of ../shared/data/single).
PHOTO_SETS = {
    "train": "bsds500, imagenet_sample, sun_hays80, urban100 (single photos' SIFT)",
    "validation": "kodak24 (held out)",
}
