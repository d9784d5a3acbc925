"""Seconds per training step of each net at the default CPU configuration.

    python bench/train_step.py [--size 128] [--width 0.25] [--batch 4] [--steps 5] [--fp32]
        [--attrs all|zDC|zD|zC|z] [--threads N]
        [--cache CACHE_DIR --scene NAME]   # also time sample drawing from a built scene

The step is the trainer's own (`Trainer.optimise`: forward, losses, backward, Adam; RefineNet
also runs its frozen CoarseNet and the discriminator update) on synthetic feature maps of
realistic sparsity, so no data is needed; `--cache` adds the per-batch sampling time.
"""

from __future__ import annotations

import argparse
import statistics
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch

from sfmaudit.train.fit import FitConfig, Trainer, build_net, presence
from sfmaudit.train.nets import FULL, in_channels
from sfmaudit.train.samples import draw_batch
from sfmaudit.train.scene import load_scene


def synthetic_batch(trainer: Trainer, seed: int = 0):
    """Device tensors shaped like a real batch: ~10 % of pixels hold a point."""
    cfg = trainer.cfg
    rng = np.random.default_rng(seed)
    b, s = cfg.batch, cfg.size
    attrs = FULL if cfg.shared else cfg.attrs
    x = np.full((b, in_channels(attrs), s, s), -1, np.float32)
    valid = rng.random((b, s, s)) < 0.1
    x[:, 0] = np.where(valid, rng.uniform(1, 10, (b, s, s)), 0)
    dev, cl = trainer.device, torch.channels_last
    x = torch.from_numpy(x).to(dev, memory_format=cl)
    target = torch.from_numpy(rng.uniform(-1, 1, (b, 3, s, s)).astype(np.float32))
    labels = torch.from_numpy(np.where(valid, rng.integers(-1, 2, (b, s, s)), -1)[:, None])
    present = torch.from_numpy(presence(0, 0, b)).to(dev) if cfg.shared else None
    coarse = None
    if trainer.coarse is not None:
        with torch.no_grad(), trainer.autocast():
            coarse = trainer.coarse(x, present=present).float()
    return x, coarse, target.to(dev, memory_format=cl), labels.to(dev), present


def time_net(cfg: FitConfig, steps: int, device: str) -> tuple[float, float]:
    """Median and min seconds of `steps` timed steps after one warm-up."""
    coarse = None
    if cfg.net == "refine":
        coarse = build_net(replace(cfg, net="coarse"))
    trainer = Trainer(cfg, Path("."), Path("."), device, coarse=coarse)
    times = []
    for i in range(steps + 1):
        start = time.perf_counter()
        batch = synthetic_batch(trainer, i)  # refine: includes the frozen CoarseNet pass
        trainer.optimise(*batch)
        times.append(time.perf_counter() - start)
    return statistics.median(times[1:]), min(times[1:])


def main() -> None:
    """Print a table of seconds per step."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    defaults = FitConfig()
    ap.add_argument("--size", type=int, default=defaults.size)
    ap.add_argument("--width", type=float, default=defaults.width)
    ap.add_argument("--batch", type=int, default=defaults.batch)
    ap.add_argument("--steps", type=int, default=5)
    ap.add_argument("--attrs", default="all", help="all (the shared net) or a variant: zDC, ...")
    ap.add_argument("--fp32", action="store_true", help="Also time fp32 (no autocast).")
    ap.add_argument("--device", default="auto")
    ap.add_argument("--threads", type=int)
    ap.add_argument("--cache", type=Path)
    ap.add_argument("--scene")
    args = ap.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    shared = args.attrs == "all"
    attrs = FULL if shared else tuple(a for a in FULL if a in args.attrs)
    base = replace(
        defaults,
        size=args.size,
        width=args.width,
        batch=args.batch,
        attrs=attrs,
        shared=shared,
    )
    print(
        f"size {args.size}, width {args.width}, batch {args.batch}, variant {args.attrs}"
        f"{' (shared net)' if shared else ''}, {torch.get_num_threads()} threads"
    )
    print(f"{'net':8} {'precision':10} {'s/step (median)':>16} {'min':>8}")
    for net in ("visib", "coarse", "refine"):
        for bf16 in (True, False) if args.fp32 else (True,):
            cfg = replace(base, net=net, bf16=bf16)
            med, low = time_net(cfg, args.steps, args.device)
            print(f"{net:8} {'bf16' if bf16 else 'fp32':10} {med:16.3f} {low:8.3f}")
    if args.cache:
        scene = load_scene(args.cache / args.scene)
        times = []
        for step in range(args.steps):
            start = time.perf_counter()
            draw_batch([scene], base.spec, 0, step, args.batch)
            times.append(time.perf_counter() - start)
        print(f"sampling {args.batch} from {args.scene}: {statistics.median(times):.3f} s/batch")


if __name__ == "__main__":
    main()
