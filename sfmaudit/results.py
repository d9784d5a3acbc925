"""What one camera of one variant gave: its scores, leak, re-identification and the record."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .gate import Threshold, camera_failures, finite
from .leak import Candidate, Leak, Reference
from .metrics import LEAK, REID, of_kind
from .scores import Scores
from .viewpoints import View


@dataclass
class CameraResult:
    """What the attack recovered at one viewpoint, and how close it came to the photo."""

    view: View
    points: int  # points in the window after the z-buffer
    kept: int  # of those, left after the visibility step
    scores: Scores | None  # of the reported reconstruction (the best attack by SSIM)
    note: str | None  # why unscored
    timings: dict[str, float]
    thumbs: dict[str, np.ndarray] = field(default_factory=dict)  # RGB u8, THUMB px long side
    attack_used: str = "interpolation"  # which attack produced the reported reconstruction
    candidates: list[Candidate] = field(default_factory=list)  # every scored guess
    reference: Reference | None = None
    leak: Leak | None = None
    reid: dict | None = None  # rank of the true photo among the map's photos
    image: np.ndarray | None = None  # the reported reconstruction, until it is re-identified
    # Full-size RGB u8 images (recon, photo, reference) when the plan asks, until written.
    full: dict[str, np.ndarray] = field(default_factory=dict)

    def metrics(self) -> dict[str, float] | None:
        """The values the gate reads at this camera (None when unscored)."""
        if self.scores is None:
            return None
        out = self.scores.to_dict()
        if self.leak is not None:
            out |= {m.name: self.leak.values[m.of] for m in of_kind(LEAK)}
        if self.reid is not None:
            out |= reid_metrics(self.reid)
        return out

    def to_dict(self, thresholds: tuple[Threshold, ...]) -> dict:
        """JSON-ready record (thumbnail paths are added by the report)."""
        leak = None if self.leak is None else {**self.leak.to_dict(), **(self.reid or {})}
        return {
            **self.view.describe(),
            "scored": self.scores is not None,
            "attack_used": self.attack_used,
            "setting": "release" if self.attack_used == "patches" else "paper",
            "note": self.note,
            "points": self.points,
            "visible_points": self.kept,
            "scores": _scores_dict(self.scores),
            "reference": None if self.reference is None else _finite(self.reference.to_dict()),
            "leak": None if leak is None else _finite(leak),
            "candidates": [
                {"name": c.name, "kind": c.kind, **_scores_dict(c.scores)} for c in self.candidates
            ],
            "gate_failures": camera_failures(self.metrics(), thresholds),
            "timing_s": {k: round(v, 6) for k, v in self.timings.items()},
        }


def reid_metrics(reid: dict) -> dict[str, float]:
    """Gate values of one camera's re-identification (`reid`: top-1 above chance, see metrics)."""
    return {m.name: m.read(reid) for m in of_kind(REID)}


def _scores_dict(scores: Scores | None) -> dict | None:
    """Scores as JSON (an infinite PSNR becomes null)."""
    return None if scores is None else {k: finite(v) for k, v in scores.to_dict().items()}


def _finite(record: dict) -> dict:
    """A flat dict with non-finite floats as null."""
    return {k: finite(v) if isinstance(v, float) else v for k, v in record.items()}
