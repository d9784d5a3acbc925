"""The trainer: Adam, bf16 autocast + channels-last on CPU (CUDA when present), checkpoints.

Every sample is drawn from `sample_rng(seed, step, index)` and the weights from `seed`, so a run
is reproducible and a resumed run replays the same batches it would have seen.
"""

from __future__ import annotations

import json
import math
import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import numpy as np
import torch

from ..errors import InputError
from ..files import atomic_path
from ..scores import score
from .losses import Perceptual, adversarial, masked_bce, ssim_loss
from .nets import FULL, VARIANTS, Discriminator, InversionNet, in_channels, variant_key
from .samples import (
    ATTRIBUTES,
    OCCLUDED,
    VALIDATION,
    Sample,
    SampleSpec,
    draw_sample,
    make_sample,
    sample_rng,
)
from .scene import TrainScene, list_scenes, load_scene
from .single import load_singles, single_sample

SINGLE = 3  # the random stream of single-photo draws (samples.py holds 0-2)

NETS = ("visib", "coarse", "refine")


@dataclass(frozen=True)
class FitConfig:
    """Everything that defines a run; stored in each checkpoint."""

    net: str = "coarse"
    attrs: tuple[str, ...] = FULL
    shared: bool = True  # one net for all variants (attribute dropout + presence flags), or
    # one per variant (`attrs`), as in the paper; the shared net won on the same budget
    size: int = 128
    width: float = 0.25
    batch: int = 4
    steps: int = 1000
    lr: float = 1e-4
    decay_start: int | None = None  # from this step, cosine decay of lr to 0 at `steps`
    seed: int = 0
    val_every: int = 200
    val_images: int = 6  # per validation scene
    ckpt_every: int = 200
    perceptual: float = 1.0
    ssim: float = 1.0  # weight of 1 - SSIM, the audit's own measure
    adversarial: float = 0.01
    drop_occluded: bool = True  # coarse/refine input without label-occluded points
    balance: bool = True  # visib: weigh visible and occluded labels equally
    bf16: bool = True
    fill: bool = True  # pull-push fills of depth and colour as input; CoarseNet refines them
    embed: int = 16  # channels of the pull-push filled descriptor code (with `fill`; 0: none)
    single: str | None = None  # folder of single photos mixed into training (SIFT inversion)
    single_fraction: float = 0.5  # share of the batch drawn from `single`
    train_scenes: tuple[str, ...] = ()
    val_scenes: tuple[str, ...] = ()
    coarse: str | None = None  # coarse checkpoint feeding RefineNet

    @property
    def spec(self) -> SampleSpec:
        """The sampling spec at this crop size."""
        return SampleSpec(size=self.size)


@dataclass
class State:
    """What a checkpoint holds besides the config."""

    step: int = 0
    history: list[dict] = field(default_factory=list)


def build_net(cfg: FitConfig) -> InversionNet:
    """The (untrained) net `cfg` describes."""
    return InversionNet(cfg.net, cfg.attrs, cfg.width, cfg.shared, cfg.fill, cfg.embed)


def learning_rate(cfg: FitConfig, step: int) -> float:
    """`cfg.lr`, cosine-decayed towards 0 over [decay_start, steps] when decay_start is set."""
    if cfg.decay_start is None or step < cfg.decay_start:
        return cfg.lr
    span = max(1, cfg.steps - cfg.decay_start)
    return cfg.lr * 0.5 * (1 + math.cos(math.pi * min(1.0, (step - cfg.decay_start) / span)))


def pick_device(name: str = "auto") -> torch.device:
    """CUDA when present (or asked for), else CPU."""
    if name == "auto":
        name = "cuda" if torch.cuda.is_available() else "cpu"
    return torch.device(name)


def split_scenes(cache: Path, train: tuple[str, ...], val: tuple[str, ...]):
    """Training and validation scene names; default: every 5th built scene is held out."""
    built = list_scenes(cache)
    if not built:
        raise InputError(cache, "no built scenes (run `sfmaudit train build`)")
    for name in (*train, *val):
        if name not in built:
            raise InputError(cache / name, "not a built scene")
    if not val:
        val = tuple(built[4::5]) if len(built) >= 5 else (built[-1],)
    if not train:
        train = tuple(s for s in built if s not in val) or tuple(built)
    return tuple(train), tuple(val)


def presence(seed: int, step: int, batch: int) -> np.ndarray:
    """Random attribute dropout for the shared net: (batch, 2) flags, each variant equally."""
    rngs = (sample_rng(seed, step, b, ATTRIBUTES) for b in range(batch))
    return np.array([r.integers(0, 2, 2) for r in rngs], np.float32).reshape(batch, 2)


def net_input(samples: list[Sample], cfg: FitConfig, flags: np.ndarray | None) -> torch.Tensor:
    """(B, C, S, S) raw channels: the variant's, or (shared) the full layout masked by flags."""
    maps = [s.features for s in samples]
    if cfg.net != "visib" and cfg.drop_occluded:
        maps = [fm.keep(s.labels != OCCLUDED) for fm, s in zip(maps, samples, strict=True)]
    attrs = FULL if cfg.shared else cfg.attrs
    x = np.stack([fm.channels(attrs) for fm in maps])
    if cfg.shared:
        x[:, 1:129] *= flags[:, :1, None, None]
        x[:, 129:] *= flags[:, 1:, None, None]
    return torch.from_numpy(x)


class Trainer:
    """One net's training run in `out/` (checkpoint `last.pt`, log `train.log`).

    RefineNet's frozen CoarseNet comes from `cfg.coarse`, or as the module `coarse`.
    """

    def __init__(self, cfg: FitConfig, cache: Path, out: Path, device: str = "auto", coarse=None):
        if cfg.net not in NETS:
            raise ValueError(f"net must be one of {NETS}")
        if cfg.size % 64:
            raise ValueError("size must be a multiple of 64 (six stride-2 layers)")
        self.cfg, self.cache, self.out = cfg, cache, out
        self.device = pick_device(device)
        torch.manual_seed(cfg.seed)
        self.model = self._to(build_net(cfg))
        self.opt = torch.optim.Adam(self.model.parameters(), cfg.lr)
        self.disc = self.disc_opt = self.coarse = None
        if cfg.net == "refine":
            cin = in_channels(FULL) if cfg.shared else in_channels(cfg.attrs)
            self.disc = self._to(Discriminator(cin, cfg.width))
            self.disc_opt = torch.optim.Adam(self.disc.parameters(), cfg.lr)
            self.coarse = self._to(coarse).eval() if coarse else self._load_coarse(cfg)
        self.perceptual = self._to(Perceptual()) if cfg.net != "visib" and cfg.perceptual else None
        self.state = State()
        self.train_scenes = [load_scene(cache / s) for s in cfg.train_scenes]
        self.singles = load_singles(Path(cfg.single), cache) if cfg.single else []
        self.val_samples = self._validation_samples([load_scene(cache / s) for s in cfg.val_scenes])

    def _to(self, module: torch.nn.Module) -> torch.nn.Module:
        """Module on the device, channels-last."""
        return module.to(self.device, memory_format=torch.channels_last)

    def _load_coarse(self, cfg: FitConfig) -> torch.nn.Module:
        """The frozen CoarseNet whose output RefineNet refines."""
        if not cfg.coarse:
            raise ValueError("refine needs --coarse CHECKPOINT")
        model, ccfg, _ = load_checkpoint(Path(cfg.coarse))
        if (
            ccfg.net != "coarse"
            or ccfg.shared != cfg.shared
            or (not cfg.shared and ccfg.attrs != cfg.attrs)
        ):
            raise ValueError(f"{cfg.coarse} is not a coarse net for this variant")
        return self._to(model).eval().requires_grad_(False)

    def _validation_samples(self, scenes: list[TrainScene]) -> list[Sample]:
        """Fixed views of the held-out scenes: centred, all points, seeded descriptors."""
        out = []
        for scene in scenes:
            ids = scene.photo_ids
            for k in np.linspace(0, len(ids) - 1, min(self.cfg.val_images, len(ids))).astype(int):
                rng = sample_rng(self.cfg.seed, 0, int(ids[k]), VALIDATION)
                out.append(make_sample(scene, ids[k], self.cfg.spec, rng, augment=False))
        return out

    def autocast(self):
        """bf16 autocast on the device (a no-op when disabled)."""
        return torch.autocast(self.device.type, dtype=torch.bfloat16, enabled=self.cfg.bf16)

    def tensors(self, samples: list[Sample], flags: np.ndarray | None):
        """Input, coarse output (refine), target and labels on the device."""
        dev, cl = self.device, torch.channels_last
        x = net_input(samples, self.cfg, flags).to(dev, memory_format=cl)
        target = torch.from_numpy(np.stack([s.target for s in samples])).to(dev, memory_format=cl)
        labels = torch.from_numpy(np.stack([s.labels for s in samples])[:, None]).to(dev)
        present = None if flags is None else torch.from_numpy(flags).to(dev)
        coarse = None
        if self.coarse is not None:
            with torch.no_grad(), self.autocast():
                coarse = self.coarse(x, present=present).float()
        return x, coarse, target, labels, present

    def loss(self, pred, target, labels, x=None) -> tuple[torch.Tensor, dict[str, float]]:
        """The net's training loss and its parts."""
        if self.cfg.net == "visib":
            bce = masked_bce(pred, labels, self.cfg.balance)
            return bce, {"bce": bce.item()}
        l1 = (pred.float() - target).abs().mean()
        dssim = ssim_loss(pred, target)
        total = l1 + self.cfg.ssim * dssim
        parts = {"l1": l1.item(), "dssim": dssim.item()}
        if self.cfg.perceptual:  # weight 0: skip the EfficientNet passes, not just scale them
            perc = self.perceptual(pred, target)
            total = total + self.cfg.perceptual * perc
            parts["perceptual"] = perc.item()
        if self.disc is not None:
            adv = adversarial(self.disc(x, pred), real=True)
            total = total + self.cfg.adversarial * adv
            parts["adv"] = adv.item()
        return total, parts

    def train_step(self, step: int) -> dict[str, float]:
        """One optimisation step on batch `step`."""
        cfg = self.cfg
        for opt in (self.opt, self.disc_opt):
            for group in opt.param_groups if opt else ():
                group["lr"] = learning_rate(cfg, step)
        flags = presence(cfg.seed, step, cfg.batch) if cfg.shared else None
        return self.optimise(*self.tensors(self.draw(step), flags))

    def draw(self, step: int) -> list[Sample]:
        """Batch `step`: SfM samples, each a single-photo one instead at `single_fraction`."""
        cfg = self.cfg
        samples = []
        for b in range(cfg.batch):
            rng = sample_rng(cfg.seed, step, b, SINGLE)
            if self.singles and rng.random() < cfg.single_fraction:
                k = int(rng.integers(len(self.singles)))
                samples.append(single_sample(self.singles[k], k, cfg.spec, rng))
            else:
                samples.append(draw_sample(self.train_scenes, cfg.spec, cfg.seed, step, b))
        return samples

    def optimise(self, x, coarse, target, labels, present) -> dict[str, float]:
        """Discriminator (refine) and net updates on one batch of device tensors."""
        self.model.train()
        if self.disc is not None:
            with torch.no_grad(), self.autocast():
                fake = self.model(x, coarse, present)
            with self.autocast():
                d_loss = adversarial(self.disc(x, target), True) + adversarial(
                    self.disc(x, fake), False
                )
            self.disc_opt.zero_grad(set_to_none=True)
            d_loss.backward()
            self.disc_opt.step()
        with self.autocast():
            pred = self.model(x, coarse, present)
            total, parts = self.loss(pred, target, labels, x)
        self.opt.zero_grad(set_to_none=True)
        total.backward()
        self.opt.step()
        if self.disc is not None:
            parts["disc"] = d_loss.item()
        return {"loss": total.item(), **parts}

    @torch.no_grad()
    def validate(self, variant: str | None = None) -> dict[str, float]:
        """Scores on the validation samples (shared nets: for one variant, default the full)."""
        cfg = self.cfg
        self.model.eval()
        attrs = VARIANTS[variant or variant_key(cfg.attrs)]
        flags = (
            np.array(
                [[float("D" in attrs), float("C" in attrs)]] * len(self.val_samples), np.float32
            )
            if cfg.shared
            else None
        )
        scores: list[dict[str, float]] = []
        for i in range(0, len(self.val_samples), 4):
            chunk = self.val_samples[i : i + 4]
            f = None if flags is None else flags[i : i + len(chunk)]
            x, coarse, target, labels, present = self.tensors(chunk, f)
            with self.autocast():
                pred = self.model(x, coarse, present).float()
            rows = zip(pred, target, labels, strict=True)
            scores += [self._score(p, t, lab) for p, t, lab in rows]
        return {k: float(np.nanmean([s[k] for s in scores])) for k in scores[0]} if scores else {}

    def _score(self, pred, target, labels) -> dict[str, float]:
        """MAE/SSIM of an image, or VisibNet's accuracy on labelled points."""
        if self.cfg.net == "visib":
            lab = labels[0]
            hit = (pred[0] > 0) == (lab == 1)
            rate = lambda m: hit[m].float().mean().item() if m.any() else float("nan")  # noqa: E731
            return {
                "accuracy": rate(lab >= 0),
                "visible_recall": rate(lab == 1),
                "occluded_recall": rate(lab == 0),
            }
        image = _image(pred), _image(target)
        s = score(*image)
        return {"mae": s.mae, "ssim": s.ssim}

    def save(self) -> Path:
        """Write `last.pt` atomically."""
        ckpt = {
            "config": asdict(self.cfg),
            "state": asdict(self.state),
            "model": self.model.state_dict(),
            "opt": self.opt.state_dict(),
        }
        if self.disc is not None:
            ckpt |= {"disc": self.disc.state_dict(), "disc_opt": self.disc_opt.state_dict()}
        path = self.out / "last.pt"
        with atomic_path(path) as tmp:
            torch.save(ckpt, tmp)
        return path

    def restore(self, path: Path) -> None:
        """Continue from a checkpoint of the same run."""
        ckpt = torch.load(path, map_location=self.device, weights_only=False)
        self.model.load_state_dict(_float32(ckpt["model"]))
        if "opt" in ckpt:  # a compact (shipped) checkpoint restarts Adam's moments
            self.opt.load_state_dict(ckpt["opt"])
        if self.disc is not None and "disc" in ckpt:
            self.disc.load_state_dict(_float32(ckpt["disc"]))
            if "disc_opt" in ckpt:
                self.disc_opt.load_state_dict(ckpt["disc_opt"])
        self.state = State(**ckpt["state"])

    def log(self, record: dict) -> None:
        """Append one JSON line to `train.log`."""
        with open(self.out / "train.log", "a") as f:
            f.write(json.dumps(record) + "\n")

    def fit(self, progress: bool = True) -> State:
        """Train to `cfg.steps`, validating and checkpointing on schedule."""
        from rich.progress import (
            BarColumn,
            MofNCompleteColumn,
            Progress,
            TextColumn,
            TimeRemainingColumn,
        )

        cfg = self.cfg
        if not any(s.photo_ids for s in self.train_scenes):
            raise ValueError("no training scene has registered images with photos")
        self.out.mkdir(parents=True, exist_ok=True)
        if self.state.step == 0:
            self.log({"event": "start", "config": asdict(cfg), "device": str(self.device)})
        columns = (
            TextColumn(f"{cfg.net} {variant_key(cfg.attrs)}"),
            BarColumn(),
            MofNCompleteColumn(),
            TextColumn("{task.fields[info]}"),
            TimeRemainingColumn(),
        )
        with Progress(*columns, disable=not progress) as bar:
            task = bar.add_task("fit", total=cfg.steps, completed=self.state.step, info="")
            while self.state.step < cfg.steps:
                start = time.perf_counter()
                record = self.train_step(self.state.step)
                self.state.step += 1
                record |= {"step": self.state.step, "s": time.perf_counter() - start}
                self.log(record)
                bar.update(task, advance=1, info=f"loss {record['loss']:.4f}")
                last = self.state.step == cfg.steps
                if self.val_samples and (last or self.state.step % cfg.val_every == 0):
                    val = {"step": self.state.step, **self.validate()}
                    if cfg.shared:  # each exported variant gets its own scores
                        val["variants"] = {v: self.validate(v) for v in VARIANTS}
                    self.state.history.append(val)
                    self.log({"event": "validation", **val})
                    scores = (f"{k} {v:.4f}" for k, v in val.items() if isinstance(v, float))
                    bar.console.print(f"step {val['step']}: " + ", ".join(scores))
                if last or self.state.step % cfg.ckpt_every == 0:
                    self.save()
        return self.state


def _image(t: torch.Tensor) -> np.ndarray:
    """(3, H, W) tensor in [-1, 1] -> (H, W, 3) float32 in [0, 1]."""
    return ((t.permute(1, 2, 0).cpu().numpy() + 1) / 2).astype(np.float32)


def _float32(weights: dict) -> dict:
    """A state dict with floating tensors back in fp32 (compact checkpoints store fp16)."""
    return {k: v.float() if v.is_floating_point() else v for k, v in weights.items()}


def compact_checkpoint(src: Path, dst: Path) -> None:
    """Weights (fp16), config and step of `src`, without optimiser state: what ships in git."""
    ckpt = torch.load(src, map_location="cpu", weights_only=False)
    half = {k: v.half() if v.is_floating_point() else v for k, v in ckpt["model"].items()}
    out = {"config": ckpt["config"], "state": ckpt["state"], "model": half}
    if "disc" in ckpt:
        out["disc"] = {k: v.half() if v.is_floating_point() else v for k, v in ckpt["disc"].items()}
    dst.parent.mkdir(parents=True, exist_ok=True)
    torch.save(out, dst)


def load_checkpoint(path: Path) -> tuple[InversionNet, FitConfig, dict]:
    """The trained net (eval mode, CPU), its config and the saved state."""
    if not path.is_file():
        raise InputError(path, "no such checkpoint")
    ckpt = torch.load(path, map_location="cpu", weights_only=False)
    cfg = config_from_dict(ckpt["config"])
    model = build_net(cfg)
    model.load_state_dict(_float32(ckpt["model"]))
    return model.eval(), cfg, ckpt["state"]


def config_from_dict(d: dict) -> FitConfig:
    """FitConfig from its stored dict (tuples come back as lists)."""
    tuples = {k: tuple(v) for k, v in d.items() if isinstance(v, list)}
    legacy = {"fill": False, "embed": 0, "ssim": 0.0}  # checkpoints from before these options
    return replace(FitConfig(), **(legacy | d | tuples))
