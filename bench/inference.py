"""How fast the shipped cascade runs on this CPU, and how close that is to its conv throughput.

For every net of every variant in models/manifest.json, one onnxruntime thread, at the nets'
input size of a `scan --size 512` of a 4:3 frame (192x256) and at 384x512:

* the shipped (lean) graph against the trained net's full graph (the same checkpoint exported
  through `export.Exported` / `FromDepth`, fp16 weights, into a temp folder): ms per run, the
  ratio, and their largest output difference (images; VisibNet: probabilities);
* its achieved GMAC/s over its Conv nodes, against the machine's conv throughput: the best of
  a few plain 3x3 convs (64 -> 64 channels) at the same size, timed by onnxruntime in the same
  run; the ratio is the fraction of that throughput the graph reaches.

Alternating repeats, the median of --repeats; the machine is shared and noisy, so read ratios,
not absolute times. Writes bench/results/inference.md. Needs torch (the full graphs).

    python bench/inference.py [--repeats 5] [--checkpoints models/checkpoints] [--out DIR]
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import numpy as np  # noqa: E402
import onnx  # noqa: E402
import onnxruntime as ort  # noqa: E402
from onnx import helper, numpy_helper  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from sfmaudit.models import load_manifest  # noqa: E402
from sfmaudit.train.nets import VARIANTS  # noqa: E402

SIZES = ((192, 256), (384, 512))


def session(path: Path) -> ort.InferenceSession:
    """One-thread CPU session, as a `--jobs N` worker runs it."""
    options = ort.SessionOptions()
    options.intra_op_num_threads = 1
    options.inter_op_num_threads = 1
    options.enable_cpu_mem_arena = False
    options.log_severity_level = 3
    return ort.InferenceSession(str(path), options, providers=["CPUExecutionProvider"])


def feeds(sess: ort.InferenceSession, attrs: tuple[str, ...], h: int, w: int) -> dict:
    """A feature-map-like input (export.example_input) in the form the graph reads and, for
    RefineNet, a coarse image."""
    from sfmaudit.train.export import example_input, graph_feeds

    coarse = np.random.default_rng(4).uniform(-0.9, 0.9, (1, 3, h, w)).astype(np.float32)
    names = [i.name for i in sess.get_inputs()]
    return graph_feeds(names, example_input(attrs, h, w, seed=3), attrs, coarse)


def conv_macs(path: Path, feed: dict) -> float:
    """Multiply-accumulates of the graph's Conv and MatMul (lean.SparseConv) nodes on `feed`.

    Shapes come from a run with every operand exposed as an output (exact where a shape
    depends on the data, as a parity class's rows in SparseConv do), optimisations off so the
    nodes stay as written.
    """
    model = onnx.load(str(path))
    nodes = [n for n in model.graph.node if n.op_type in ("Conv", "MatMul")]
    names = list(dict.fromkeys(x for n in nodes for x in (n.input[0], n.input[1], n.output[0])))
    known = {o.name for o in model.graph.output} | {i.name for i in model.graph.input}
    known |= {i.name for i in model.graph.initializer}
    exposed = [x for x in names if x not in known]
    model.graph.output.extend(helper.make_empty_tensor_value_info(x) for x in exposed)
    options = ort.SessionOptions()
    options.graph_optimization_level = ort.GraphOptimizationLevel.ORT_DISABLE_ALL
    options.intra_op_num_threads = 1
    sess = ort.InferenceSession(model.SerializeToString(), options, ["CPUExecutionProvider"])
    shapes = dict(zip(exposed, (x.shape for x in sess.run(exposed, feed)), strict=True))
    shapes |= {k: v.shape for k, v in feed.items()}
    shapes |= {i.name: tuple(i.dims) for i in model.graph.initializer}
    total = 0.0
    for node in nodes:
        a, b, out = (shapes[x] for x in (node.input[0], node.input[1], node.output[0]))
        if node.op_type == "MatMul":
            total += a[0] * a[1] * b[1]
        else:
            cout, cin, kh, kw = b
            total += cout * cin * kh * kw * out[2] * out[3]
    return total


def run_ms(sess: ort.InferenceSession, feed: dict) -> float:
    """Milliseconds of one run."""
    start = time.perf_counter()
    sess.run(None, feed)
    return (time.perf_counter() - start) * 1e3


def plain_conv(cin: int, cout: int, h: int, w: int, folder: Path) -> tuple:
    """A plain cin -> cout 3x3 conv at h x w: session, feed, MACs."""
    rng = np.random.default_rng(0)
    weight = numpy_helper.from_array(rng.normal(size=(cout, cin, 3, 3)).astype(np.float32), "w")
    node = helper.make_node("Conv", ["x", "w"], ["y"], pads=[1, 1, 1, 1])
    graph = helper.make_graph(
        [node],
        "conv",
        [helper.make_tensor_value_info("x", onnx.TensorProto.FLOAT, [1, cin, h, w])],
        [helper.make_tensor_value_info("y", onnx.TensorProto.FLOAT, [1, cout, h, w])],
        [weight],
    )
    path = folder / f"conv_{cin}_{cout}_{h}x{w}.onnx"
    onnx.save(helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)]), str(path))
    feed = {"x": rng.normal(size=(1, cin, h, w)).astype(np.float32)}
    return session(path), feed, cin * cout * 9 * h * w


PLAIN = ((64, 64, 1), (128, 128, 2), (256, 128, 4))  # cin, cout, downscale: the nets' shapes


def conv_peak(h: int, w: int, folder: Path, repeats: int) -> float:
    """This CPU's conv throughput (GMAC/s): the fastest run of the best of PLAIN's convs."""
    convs = [plain_conv(cin, cout, h // d, w // d, folder) for cin, cout, d in PLAIN]
    best = 0.0
    for _ in range(repeats + 1):  # the first round warms up
        for sess, feed, macs in convs:
            best = max(best, macs / run_ms(sess, feed) / 1e6)
    return best


def full_graphs(checkpoints: Path, folder: Path) -> dict[tuple[str, str], Path]:
    """The trained nets' full graphs (no lean rewrite), fp16 weights, by (net, variant)."""
    from sfmaudit.train.export import Exported, FromDepth, export_onnx, store_fp16
    from sfmaudit.train.fit import load_checkpoint

    out = {}
    for net in ("visib", "coarse", "refine"):
        ckpt = checkpoints / f"{net}.pt"
        if not ckpt.is_file():
            continue
        model, _, _ = load_checkpoint(ckpt)
        model = model.float()
        for variant, attrs in VARIANTS.items():
            if net == "visib" and variant != "z":
                continue  # one from-depth file serves every variant
            module = FromDepth(model) if net == "visib" else Exported(model, attrs)
            path = folder / f"{net}_{variant}.onnx"
            export_onnx(module, path, net)
            store_fp16(path)
            out[(net, variant)] = path
    return out


def measure(args: argparse.Namespace) -> list[dict]:
    """One row per (net, variant, size)."""
    manifest = load_manifest(args.models)
    rows = []
    with tempfile.TemporaryDirectory(prefix="bench-inference-") as tmp:
        full = full_graphs(args.checkpoints, Path(tmp))
        for h, w in SIZES:
            peak = conv_peak(h, w, Path(tmp), args.repeats)
            for (net, variant), full_path in full.items():
                entry = manifest.find(net, variant)
                lean, ref = session(entry.path), session(full_path)
                feed = feeds(lean, VARIANTS[variant], h, w)
                full_feed = feeds(ref, VARIANTS[variant], h, w)  # the same input, dense
                got, want = lean.run(None, feed)[0], ref.run(None, full_feed)[0]
                if net == "visib":
                    got, want = 1 / (1 + np.exp(-got)), 1 / (1 + np.exp(-want))
                times = {"lean": [], "full": []}
                for _ in range(args.repeats):
                    times["lean"].append(run_ms(lean, feed))
                    times["full"].append(run_ms(ref, full_feed))
                med = {k: float(np.median(v)) for k, v in times.items()}
                macs = conv_macs(entry.path, feed)
                rows.append(
                    {
                        "net": net,
                        "variant": "any" if net == "visib" else variant,
                        "size": f"{h}x{w}",
                        "full_ms": med["full"],
                        "lean_ms": med["lean"],
                        "speedup": med["full"] / med["lean"],
                        "max_diff": float(np.abs(got - want).max()),
                        "gmacs": macs / med["lean"] / 1e6,
                        "peak_gmacs": peak,
                        "full_gmacs": conv_macs(full_path, full_feed) / 1e9,
                        "full_rate": conv_macs(full_path, full_feed) / med["full"] / 1e6,
                        "lean_gmac": macs / 1e9,
                    }
                )
                print(rows[-1], flush=True)
    return rows


def markdown(rows: list[dict], repeats: int) -> str:
    """bench/results/inference.md."""
    out = [
        "# Inference: the shipped (lean) cascade against the trained nets' full graphs",
        "",
        "`python bench/inference.py`: one onnxruntime thread, median of "
        f"{repeats} alternating runs, feature-map-like inputs (`export.example_input`: 20 % "
        "of the pixels hold a point). 192x256 is what the nets see in `scan --size 512` of a "
        "4:3 frame. The lean graph (`sfmaudit/train/lean.py`) computes the same function with "
        "fewer multiply-adds: only the present inputs, descriptors as the points' rows, "
        "sub-pixel decoder convs. *conv peak* is this CPU's conv throughput: the fastest run "
        "of plain 3×3 convs of the nets' shapes (64→64 at the size, 128→128 at half, "
        "256→128 at a quarter); *of peak* is the graph's own Conv and MatMul MACs per second "
        "over it; *effective* is the full graph's MACs per second of the lean run over it "
        "(above 1: faster than any graph that did the full graph's work). Shared, noisy "
        "2-core machine: read the ratios.",
        "",
        "| net | variant | size | full ms | lean ms | speed-up | max diff | GMAC full → lean "
        "| conv peak GMAC/s | of peak: full → lean | effective |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        out.append(
            f"| {r['net']} | {r['variant']} | {r['size']} | {r['full_ms']:.0f} | "
            f"{r['lean_ms']:.0f} | {r['speedup']:.2f}× | {r['max_diff']:.1e} | "
            f"{r['full_gmacs']:.2f} → {r['lean_gmac']:.2f} | {r['peak_gmacs']:.1f} | "
            f"{r['full_rate'] / r['peak_gmacs']:.2f} → {r['gmacs'] / r['peak_gmacs']:.2f} | "
            f"{r['full_gmacs'] * 1e3 / r['lean_ms'] / r['peak_gmacs']:.2f} |"
        )
    small = [r for r in rows if r["size"] == "192x256"]
    full = sum(r["full_ms"] * (3 if r["net"] == "visib" else 1) for r in small)
    lean = sum(r["lean_ms"] * (3 if r["net"] == "visib" else 1) for r in small)
    out += [
        "",
        f"All 12 nets of a four-variant scan at 192x256 (VisibNet counted per variant, as "
        f"without its per-view memo): {full:.0f} ms full, {lean:.0f} ms lean, "
        f"×{full / lean:.2f}.",
    ]
    return "\n".join(out) + "\n"


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--models", type=Path, default=REPO / "models")
    p.add_argument("--checkpoints", type=Path, default=REPO / "models" / "checkpoints")
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--out", type=Path, default=REPO / "bench" / "results")
    args = p.parse_args()
    rows = measure(args)
    text = markdown(rows, args.repeats)
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "inference.md").write_text(text)
    print(text)


if __name__ == "__main__":
    main()
