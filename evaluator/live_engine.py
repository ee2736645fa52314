"""The metric engine as the live service and re-evaluation use it: one import site, so the
live code calls exactly the functions `navtest evaluate` calls."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from evaluator.metrics import RunAccumulator
from evaluator.metrics import evaluate_run as _evaluate_run
from evaluator.metrics import flush_many as flush_many
from evaluator.report import write_report as _write_report
from evaluator.runs import RunSegmenter
from navtest.fixes import FixArray
from navtest.trial import RoverSpec, Trial


def evaluate_run(
    fixes: FixArray, rover: RoverSpec, trial: Trial, *, run: int = 1
) -> dict[str, Any]:
    """The engine's batch evaluation of one run (a report["runs"] or ["static"] item)."""
    return dict(_evaluate_run(fixes, rover, trial, run=run))


def new_accumulator(rover: RoverSpec, trial: Trial, *, run: int = 1) -> RunAccumulator:
    """The engine's streaming accumulator for one run (`.update(FixArray)`, `.snapshot()`)."""
    return RunAccumulator(rover, trial, run=run)


def new_segmenter(rover: RoverSpec, trial: Trial) -> RunSegmenter | None:
    """The engine's streaming auto-mode segmenter, or None when the rover has no path."""
    if rover.path is None:
        return None
    return RunSegmenter(rover, trial)


def write_report(report: dict[str, Any], out_dir: Path, *, figures: bool = True) -> list[Path]:
    """The engine's report writer (JSON + Markdown + figures unless `figures` is False)."""
    return list(_write_report(report, out_dir, figures=figures))
