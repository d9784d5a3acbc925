"""Localisation utility of stripped map variants: held-out queries, recall, errors, timings.

Every registered image with a photo is a query, held out of the map (sfmaudit/utility.py).
Scenes: the bundled example (metric thresholds: its true poses give the scale; its queries'
features come from its database, as `compare` takes them) and the built training scenes in the
cache (scene-relative thresholds; no database: SIFT extracted from the photos). Variants:
unstripped, no color, no sift, keep 50 %, keep 20 %. A second table times the matcher: brute
force on float32 through BLAS (what sfmaudit uses) against OpenCV's brute force and FLANN, and
faiss if installed.

    flock /tmp/heavy.lock python bench/utility.py [--cache /root/sfm-cache] [--scenes A B]
                                                  [--queries N] [--seed 0] [--out MD] [--merge]

Writes the table to --out (bench/results/utility.md) and, beside it, utility.json keyed by
scene and StripSpec label, to join with other per-variant numbers (leakage). `--merge` keeps
the scenes (and the matcher table) of the existing JSON that this run does not redo.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from dataclasses import asdict, replace
from pathlib import Path

# One BLAS thread, as the CLI runs: the matcher's timings are single-core numbers.
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import cv2  # noqa: E402
import numpy as np  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from sfmaudit import utility as u  # noqa: E402
from sfmaudit.sfmmap import choose_track_elements, load_map  # noqa: E402
from sfmaudit.source import open_source  # noqa: E402
from sfmaudit.strip import StripSpec, strip  # noqa: E402
from sfmaudit.train.scene import list_scenes, load_scene  # noqa: E402

EXAMPLE = REPO / "examples" / "room"
VARIANTS = ({}, {"color": True}, {"sift": True}, {"keep": 0.5}, {"keep": 0.2})  # StripSpec args
MATCH_SIZES = (1, 4, 16)  # point sets: the scene's own, then padded with distractors to 16x


def room_scene(seed: int) -> tuple:
    """The example map, its database descriptors, options and query features (its database's),
    metres per map unit."""
    with open_source(EXAMPLE, progress=False) as source:
        sfm = load_map(source, seed=seed)
        settings = u.sift_settings_from_database(source.database)
        descriptors = u.database_descriptors(sfm)
    truth = json.loads((EXAMPLE / "poses_gt.json").read_text())["images"]
    scale = u.metric_scale(sfm, {e["name"]: np.asarray(e["cam_from_world"]) for e in truth})
    return sfm, descriptors, settings, scale, u.QueryFeatureSource.of_map(sfm, settings)


def cache_scene(path: Path, seed: int) -> tuple:
    """A built training scene, one descriptor per point as load_map draws it, its build options
    (no database: its queries are extracted)."""
    scene = load_scene(path)
    chosen = choose_track_elements(scene.sfm.track_offsets, seed)
    sfm = replace(scene.sfm, descriptors=scene.track_descriptors[chosen])
    descriptors = u.ArrayDescriptors.from_elements(
        sfm.track_image_ids, sfm.track_point2D_idxs, scene.track_descriptors
    )
    options = json.loads((path / "scene.json").read_text())["options"]
    settings = u.SiftSettings(
        max_num_features=options["max_features"],
        max_image_size=options["max_image_size"],
        max_num_orientations=1,  # what `train build` always sets
    )
    return sfm, descriptors, settings, None, None


def run_scene(name: str, loaded: tuple, queries: int | None, seed: int) -> dict:
    """Every variant of one scene, as JSON-ready dicts keyed by variant label."""
    sfm, descriptors, settings, scale, features = loaded
    chosen = u.queries_from_map(sfm, queries, seed)
    out = {"scale": scale, "settings": asdict(settings), "variants": {}}
    for kwargs in VARIANTS:
        spec = StripSpec(**kwargs, seed=seed)
        variant = strip(sfm, spec)
        start = time.perf_counter()
        result = u.evaluate_utility(
            variant, chosen, descriptors, scale=scale, seed=seed, sift=settings, features=features
        )
        doc = result.to_dict()
        doc["wall_s"] = round(time.perf_counter() - start, 2)
        out["variants"][spec.label] = doc
        out["thresholds"] = [t["label"] for t in doc["recall"]]
        out["extent"] = doc["scene_extent"]
        print(
            f"{name:18s} {spec.label:12s} localised {doc['queries_localised']}/"
            f"{doc['queries_tried']} recall {[t['recall'] for t in doc['recall']]} "
            f"{doc['seconds_per_query']} s/query, features {doc['features']}",
            flush=True,
        )
    if settings.first_octave < 0:
        # The map's options upsample every photo 2x first; time what skipping that costs.
        fast = replace(settings, first_octave=0)
        result = u.evaluate_utility(sfm, chosen, descriptors, scale=scale, seed=seed, sift=fast)
        out["first_octave_0"] = result.to_dict()
    return out


# ---------------------------------------------------------------- matcher timings


def _finish(q: np.ndarray, p: np.ndarray, d1, d2, i1) -> set[tuple[int, int]]:
    """Ratio test on a forward top-2 search, then sfmaudit's mutual check (a small product)."""
    passed = np.flatnonzero(np.asarray(d1) < u.RATIO * np.asarray(d2))
    chosen, slot = np.unique(np.asarray(i1)[passed], return_inverse=True)
    back = (q @ p[chosen].T).argmax(0) if len(chosen) else np.zeros(0, np.int64)
    keep = passed[back[slot] == passed]
    return set(zip(keep.tolist(), np.asarray(i1)[keep].tolist(), strict=True))


def _opencv(matcher, q: np.ndarray, p: np.ndarray) -> set[tuple[int, int]]:
    """Forward top-2 with an OpenCV DescriptorMatcher (its index built inside the call)."""
    two = matcher.knnMatch(q, p, k=2)
    d1 = [m[0].distance for m in two]
    d2 = [m[1].distance if len(m) > 1 else np.inf for m in two]
    return _finish(q, p, d1, d2, [m[0].trainIdx for m in two])


def _flann_index(p: np.ndarray):
    """OpenCV FLANN kd-tree over the points (4 trees)."""
    return cv2.flann_Index(p, {"algorithm": 1, "trees": 4})


def _flann_search(index, q: np.ndarray, p: np.ndarray) -> set[tuple[int, int]]:
    """Forward top-2 in a built FLANN index (64 checks); it returns squared distances."""
    idx, dist = index.knnSearch(q, 2, params={"checks": 64})
    return _finish(q, p, np.sqrt(dist[:, 0]), np.sqrt(dist[:, 1]), idx[:, 0].astype(np.int64))


def _faiss_index(faiss, p: np.ndarray, kind: str):
    """faiss exact (flat L2) or HNSW (32 links) index over the points."""
    index = faiss.IndexFlatL2(128) if kind == "flat" else faiss.IndexHNSWFlat(128, 32)
    index.add(p)
    return index


def _faiss_search(index, q: np.ndarray, p: np.ndarray) -> set[tuple[int, int]]:
    """Forward top-2 in a built faiss index; it returns squared distances."""
    dist, idx = index.search(q, 2)
    return _finish(q, p, np.sqrt(dist[:, 0]), np.sqrt(dist[:, 1]), idx[:, 0])


def _unit(x: np.ndarray) -> np.ndarray:
    """float32 rows of unit length, as the matcher sees them."""
    x = x.astype(np.float32)
    return x / np.maximum(np.linalg.norm(x, axis=1, keepdims=True), 1e-6)


def distractors(pool: np.ndarray, n: int, rng: np.random.Generator) -> np.ndarray:
    """n SIFT-like rows: pool rows under the 8 turns and flips of their 4x4 grid of histograms."""
    cells = pool.reshape(-1, 4, 4, 8)
    out = []
    for k in range(8):
        turned = np.roll(np.rot90(cells, k % 4, axes=(1, 2)), 2 * (k % 4), axis=3)
        out.append((turned[:, :, ::-1, ::-1] if k >= 4 else turned).reshape(-1, 128))
    rows = np.concatenate(out)
    return rows[rng.choice(len(rows), n, replace=n > len(rows))]


def _timed(run, slow_s: float = 2.0) -> tuple[float, set]:
    """Median seconds of 3 runs (1 if the first is slower than slow_s) and the result."""
    seconds = []
    for _ in range(3):
        start = time.perf_counter()
        found = run()
        seconds.append(time.perf_counter() - start)
        if seconds[0] > slow_s:
            break
    return float(np.median(seconds)), found


def time_matchers(query: np.ndarray, points: np.ndarray, pool: np.ndarray, seed: int) -> list:
    """Seconds and agreement with brute force per matcher, at growing numbers of points."""
    try:
        import faiss  # optional: timed only where installed, not a dependency
    except ImportError:
        faiss = None
    rng = np.random.default_rng(seed)
    rows = []
    for times in MATCH_SIZES:
        p8 = np.concatenate([points, distractors(pool, (times - 1) * len(points), rng)])
        q, p = _unit(query), _unit(p8)
        methods = {
            "numpy brute force (sfmaudit)": lambda p8=p8: {
                tuple(m) for m in u.match_descriptors(query, p8).tolist()
            },
            "OpenCV BFMatcher": lambda q=q, p=p: _opencv(cv2.BFMatcher(cv2.NORM_L2), q, p),
            "OpenCV FLANN kd-tree, index built per query": lambda q=q, p=p: _flann_search(
                _flann_index(p), q, p
            ),
        }
        flann = _flann_index(p)
        methods["OpenCV FLANN kd-tree, search only"] = lambda f=flann, q=q, p=p: _flann_search(
            f, q, p
        )
        if faiss is not None:
            faiss.omp_set_num_threads(1)
            for kind in ("flat", "hnsw"):
                built = _faiss_index(faiss, p, kind)
                methods[f"faiss {kind}, index built per query"] = lambda k=kind, q=q, p=p: (
                    _faiss_search(_faiss_index(faiss, p, k), q, p)
                )
                methods[f"faiss {kind}, search only"] = lambda b=built, q=q, p=p: _faiss_search(
                    b, q, p
                )
        reference = None
        for label, run in methods.items():
            seconds, found = _timed(run)
            reference = found if reference is None else reference
            rows.append(
                {
                    "matcher": label,
                    "keypoints": len(query),
                    "points": len(p8),
                    "seconds": round(seconds, 4),
                    "matches": len(found),
                    "agreement": round(len(found & reference) / max(len(reference), 1), 3),
                }
            )
            print(rows[-1], flush=True)
    return rows


# ---------------------------------------------------------------- report


def _pct(x: float | None, digits: int = 1) -> str:
    """Percentage, '–' for None."""
    return "–" if x is None else f"{100 * x:.{digits}f} %"


def _num(x: float | None, fmt: str) -> str:
    """Formatted number, '–' for None."""
    return "–" if x is None else format(x, fmt)


def _features(v: dict) -> str:
    """Where the variant's queries' features came from: 'database 24', 'extracted 13'; results
    from before the column were all extracted."""
    found = v.get("features") or {"extracted": v["queries_tried"]}
    return ", ".join(f"{k} {n}" for k, n in found.items()) if v["descriptors"] else "–"


def leaks_from(path: Path) -> dict[tuple[str, str], dict]:
    """(scene, variant label) -> leak block of bench/leak.py's JSON, when it has been run."""
    if not path.is_file():
        return {}
    out = {}
    for scene in json.loads(path.read_text()):
        name = (
            "examples/room"
            if scene["scene"].startswith(("room", "examples/room"))
            else scene["scene"]
        )
        for v in scene["variants"]:
            out[(name, v["variant"])] = v["leak"]
    return out


def markdown(doc: dict, leaks: dict[tuple[str, str], dict] | None = None) -> str:
    """The results as the Markdown page bench/results/utility.md (leak from bench/leak.py)."""
    leaks = leaks or {}
    lines = [
        "# Localisation utility of stripped variants",
        "",
        "`python bench/utility.py` (under `flock /tmp/heavy.lock`), seed "
        f"{doc['seed']}, one BLAS thread. Every registered image with a photo is a query, held "
        "out of the map (its observations leave every track; points then seen fewer than twice "
        "are dropped; each point's descriptor comes from another image). Features: where the "
        "queries' keypoints and descriptors came from: `database`, the image's own stored "
        "features (checked against the model, as `compare` takes them), or `extracted`, SIFT "
        "as COLMAP extracts it from the photo (scenes without a database). Mutual nearest "
        "neighbours + ratio 0.8, `pycolmap.estimate_and_refine_absolute_pose` (12 px), "
        f"localised at ≥ {u.MIN_INLIERS} inliers. Recall R1-R3 is over all queries tried; "
        "median errors are over the localised ones. s/query: leave-one-out + matching + pose "
        "for that variant; features s/query: reading or extracting them, paid once per query "
        "(cached across variants). Leak: the mean leak "
        "score of the same variant from bench/leak.py (bench/results/leak.json, its own "
        "cameras: up to 8 per scene at 256²), '–' where that bench did not run the scene.",
        "",
    ]
    for name, scene in doc["scenes"].items():
        units = "m" if scene["scale"] else "map units"
        lines += [
            f"## {name}",
            "",
            f"Thresholds R1, R2, R3: {'; '.join(scene['thresholds'])}. Scene extent "
            f"{scene['extent']:.3g} map units"
            + (f" = {scene['extent'] * scene['scale']:.2f} m." if scene["scale"] else "."),
            "",
            "| variant | leak | points | observations | SIFT | features | tried | localised | "
            f"R1 | R2 | R3 | med. rot. (°) | med. transl. ({units}) | med. transl. (% extent) | "
            "s/query | features s/query |",
            "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|",
        ]
        for label, v in scene["variants"].items():
            trans = v["median_translation_m"] if scene["scale"] else v["median_translation"]
            leak = leaks.get((name, label))
            lines.append(
                f"| {label} | {_num(leak['mean'] if leak else None, '.3f')} | "
                f"{v['points']:,} | {v['observations']:,} | "
                f"{'yes' if v['descriptors'] else 'no'} | {_features(v)} | {v['queries_tried']} | "
                f"{v['queries_localised']} | "
                + " | ".join(_pct(t["recall"]) for t in v["recall"])
                + f" | {_num(v['median_rotation_deg'], '.3f')} | {_num(trans, '.4f')} | "
                f"{_pct(v['median_translation_rel'], 2)} | {v['seconds_per_query']:.3f} | "
                f"{v['extract_seconds_per_query']:.3f} |"
            )
        reasons = {v["reason"] for v in scene["variants"].values() if v["reason"]}
        lines += [""] + [f"Not localisable: {r}." for r in sorted(reasons)]
        failed = [
            (k, v["failure_note"]) for k, v in scene["variants"].items() if v.get("failure_note")
        ]
        lines += [f"Failed, {label}: {note}." for label, note in failed] + [""]
    fast = {n: sc for n, sc in doc["scenes"].items() if "first_octave_0" in sc}
    if fast:
        lines += [
            "## Cheaper query SIFT",
            "",
            "The unstripped map again, with the query's SIFT at first_octave 0 instead of the "
            "map's -1 (no 2x upsampling). Not the default: queries use the map's own options.",
            "",
            "| scene | SIFT s/query, map's options | first_octave 0 | R1 | R1, first_octave 0 | "
            "med. rot. (°) | first_octave 0 | keypoints | first_octave 0 |",
            "|---|---|---|---|---|---|---|---|---|",
        ]
        for name, sc in fast.items():
            a, b = sc["variants"]["unstripped"], sc["first_octave_0"]
            kps = [np.mean([q["keypoints"] for q in v["per_query"]]) for v in (a, b)]
            lines.append(
                f"| {name} | {a['extract_seconds_per_query']:.3f} | "
                f"{b['extract_seconds_per_query']:.3f} | {_pct(a['recall'][0]['recall'])} | "
                f"{_pct(b['recall'][0]['recall'])} | {_num(a['median_rotation_deg'], '.4f')} | "
                f"{_num(b['median_rotation_deg'], '.4f')} | {kps[0]:.0f} | {kps[1]:.0f} |"
            )
        lines.append("")
    lines += [
        "## Matcher",
        "",
        f"One query photo's {doc['matchers'][0]['keypoints']} SIFT descriptors against "
        f"{doc['matcher_scene']}'s held-out point descriptors, padded for larger maps with "
        "distractors (the other scenes' descriptors, turned and flipped as a rotated patch "
        "would be); median of 3 runs on one thread (1 run above 2 s). Every matcher does the "
        "forward top-2 search its own way, then the same ratio test (0.8) and mutual check. "
        "'Index built per query' is what a leave-one-out evaluation pays: every query sees a "
        "different point set. 'Search only' is the lower bound had the index been built once. "
        "Agreement: share of the brute force matches a matcher also returns.",
        "",
        "| matcher | points | seconds | matches | agreement |",
        "|---|---|---|---|---|",
    ]
    lines += [
        f"| {m['matcher']} | {m['points']:,} | {m['seconds']:.3f} | {m['matches']} | "
        f"{m['agreement']:.3f} |"
        for m in doc["matchers"]
    ]
    return "\n".join(lines) + "\n"


def main() -> None:
    """Evaluate every scene and variant, time the matchers, write the .md and .json."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cache", type=Path, default=Path("/root/sfm-cache"))
    ap.add_argument("--scenes", nargs="*", default=None, help="cache scenes (default: all built)")
    ap.add_argument("--queries", type=int, default=None, help="seeded sample per scene")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", type=Path, default=REPO / "bench" / "results" / "utility.md")
    ap.add_argument(
        "--leak", type=Path, default=REPO / "bench" / "results" / "leak.json", help="leak column"
    )
    ap.add_argument(
        "--from-json", action="store_true", help="only rewrite the .md from the .json (and leak)"
    )
    ap.add_argument(
        "--merge", action="store_true", help="keep the existing JSON's scenes not rerun here"
    )
    args = ap.parse_args()
    if args.from_json:
        doc = json.loads(args.out.with_suffix(".json").read_text())
        args.out.write_text(markdown(doc, leaks_from(args.leak)))
        print(f"wrote {args.out}")
        return
    names = (
        args.scenes
        if args.scenes is not None
        else (list_scenes(args.cache) if args.cache.is_dir() else [])
    )
    doc = {"seed": args.seed, "scenes": {}}
    scenes_loaded = {"examples/room": room_scene(args.seed)}
    scenes_loaded |= {name: cache_scene(args.cache / name, args.seed) for name in names}
    for name, loaded in scenes_loaded.items():
        doc["scenes"][name] = run_scene(name, loaded, args.queries, args.seed)
    old = json.loads(args.out.with_suffix(".json").read_text()) if args.merge else None
    if old is not None:  # the scenes this run did not redo, as they were
        doc["scenes"] = {**old["scenes"], **doc["scenes"]}
    largest = max(scenes_loaded.items(), key=lambda s: s[1][0].num_points)
    name, (sfm, descriptors, settings, _, _) = largest
    if old is not None and old["matcher_scene"] not in scenes_loaded:
        doc["matcher_scene"], doc["matchers"] = old["matcher_scene"], old["matchers"]
    else:
        # Distractors come from the other scenes, never from this one's own points.
        pool = np.concatenate(
            [loaded[1].descriptors for other, loaded in scenes_loaded.items() if other != name]
        )
        query = u.queries_from_map(sfm, 1, args.seed)[0]
        feats = u.extract_query_features(query.photo, settings)
        _, ids, idxs = u.held_out_points(sfm, query.image_id, np.random.default_rng(args.seed))
        doc["matcher_scene"] = name
        doc["matchers"] = time_matchers(
            feats.descriptors, descriptors.lookup(ids, idxs), pool, args.seed
        )
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(markdown(doc, leaks_from(args.leak)))
    args.out.with_suffix(".json").write_text(json.dumps(doc, indent=1, allow_nan=False) + "\n")
    print(f"wrote {args.out} and {args.out.with_suffix('.json')}")


if __name__ == "__main__":
    main()
