"""High-level entry points that mirror the CLI: simulate a scenario (and, later, plan it)."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

from needleplan.insertion import InsertionResult, StepRecord, simulate_insertion
from needleplan.scenario import Problem, Scenario


def simulate(
    scenario: Scenario | None = None,
    *,
    base_dir: str | Path | None = None,
    keep_frames: bool = False,
    progress: Callable[[StepRecord], None] | None = None,
) -> tuple[InsertionResult, Problem]:
    """Run the insertion a scenario describes (default: the embedded paper scenario).

    Returns the result and the built problem (mesh, tissue, pose, law, targets, settings).
    """
    sc = scenario or Scenario.default()
    problem = sc.build(Path(base_dir) if base_dir else None, keep_frames=keep_frames)
    result = simulate_insertion(
        problem.tissue, problem.pose, problem.law, problem.targets, problem.settings, progress
    )
    return result, problem
