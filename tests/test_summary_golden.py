"""The scan's output does not drift: summaries of the bundled room match the recorded ones.

First recorded with the code before the scan's plan was split out of the CLI (the split left it
unchanged); rerecorded when the leak score, subset attacks, re-identification and the whole-frame
attack changed the numbers on purpose. Rerun with SFMAUDIT_UPDATE_GOLDEN=1 only when a change of
the numbers is intended, and say so in the commit.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import pytest
from conftest import EXAMPLE, REPO, run_summary, stable

pytestmark = pytest.mark.slow  # two scans of the room with the shipped nets: about 18 s

GOLDEN = Path(__file__).parent / "data"
MODELS = REPO / "models"  # the shipped cascade, not the suite's default
RUNS = {
    "scan": ["scan", "--size", "128", "--max-cameras", "4"],
    "compare": [
        "compare",
        "--size",
        "128",
        "--max-cameras",
        "3",
        "--strip",
        "color",
        "--strip",
        "keypoints",
        "--keep",
        "0.5",
    ],
}


def _close(a, b, path="") -> list[str]:
    """Where two JSON values differ (floats to 1e-6)."""
    if isinstance(a, dict) and isinstance(b, dict):
        keys = sorted(set(a) | set(b))
        return [d for k in keys for d in _close(a.get(k), b.get(k), f"{path}.{k}")]
    if isinstance(a, list) and isinstance(b, list) and len(a) == len(b):
        return [
            d
            for i, (x, y) in enumerate(zip(a, b, strict=True))
            for d in _close(x, y, f"{path}[{i}]")
        ]
    if isinstance(a, float) and isinstance(b, float):
        return [] if abs(a - b) <= 1e-6 * max(1.0, abs(a)) else [f"{path}: {a} != {b}"]
    return [] if a == b else [f"{path}: {a!r} != {b!r}"]


@pytest.mark.skipif(not EXAMPLE.is_dir(), reason="examples/room not generated")
@pytest.mark.parametrize("command", sorted(RUNS))
def test_room_summary_matches_the_recorded_one(command, tmp_path):
    args = [
        RUNS[command][0],
        str(EXAMPLE),
        "-o",
        str(tmp_path / "r"),
        "-q",
        "--models",
        str(MODELS),
    ]
    args += RUNS[command][1:]
    summary = stable(run_summary(*args))
    golden = GOLDEN / f"golden_{command}_room.json"
    if os.environ.get("SFMAUDIT_UPDATE_GOLDEN"):
        golden.write_text(json.dumps(summary, indent=1) + "\n")
    assert not _close(summary, json.loads(golden.read_text()))[:10]
