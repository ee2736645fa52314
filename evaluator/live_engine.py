"""The metric engine as the live service and re-evaluation use it (one place that imports it).

Everything metric comes from the engine (`evaluate_run`, `RunAccumulator`, `RunSegmenter`,
`write_report`); this module only adapts names so the live code has one import site.
"""

from __future__ import annotations

import importlib
from pathlib import Path
from typing import Any

from navtest.errors import EvaluationError
from navtest.fixes import FixArray
from navtest.trial import RoverSpec, Trial

# where the engine helper's modules define the API (first hit wins)
_CANDIDATES = (
    "evaluator.runs",
    "evaluator.metrics",
    "evaluator.engine",
    "evaluator.report",
    "evaluator.segment",
    "evaluator.offline",
    "evaluator.static",
)


def _find(name: str) -> Any:
    for mod in _CANDIDATES:
        try:
            m = importlib.import_module(mod)
        except ImportError:
            continue
        obj = getattr(m, name, None)
        if obj is not None:
            return obj
    raise EvaluationError(
        f"the metric engine does not provide {name!r} (looked in {', '.join(_CANDIDATES)})"
    )


def evaluate_run(
    fixes: FixArray, rover: RoverSpec, trial: Trial, *, run: int = 1
) -> dict[str, Any]:
    """The engine's batch evaluation of one run (a report["runs"] or ["static"] item)."""
    fn = _find("evaluate_run")
    return dict(fn(fixes, rover, trial, run=run))


def new_accumulator(rover: RoverSpec, trial: Trial, *, run: int = 1) -> Any:
    """The engine's streaming accumulator for one run (`.update(FixArray)`, `.snapshot()`)."""
    cls = _find("RunAccumulator")
    return cls(rover, trial, run=run)


def new_segmenter(rover: RoverSpec, trial: Trial) -> Any | None:
    """The engine's streaming auto-mode segmenter, or None when the rover has no path."""
    if rover.path is None:
        return None
    cls = _find("RunSegmenter")
    return cls(rover, trial)


def write_report(report: dict[str, Any], out_dir: Path) -> list[Path]:
    """The engine's report writer (JSON + Markdown + figures)."""
    fn = _find("write_report")
    return list(fn(report, out_dir))
