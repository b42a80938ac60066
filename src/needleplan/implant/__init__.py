"""Whole implant plans: needles through a template, seeds landed by simulation, dose judged."""

from needleplan.implant.plan import ImplantPlan, PlanError, load_plan, plan_json_schema
from needleplan.implant.run import build_tasks, run_implant, summarize

__all__ = [
    "ImplantPlan",
    "PlanError",
    "build_tasks",
    "load_plan",
    "plan_json_schema",
    "run_implant",
    "summarize",
]
