"""The seed's model-based design study (ch. 6.6, Figs 6-14 to 6-16) on the task engine.

- sweep: what is swept (KEY=START:STOP:N, the three presets) and what follows from it
  (inertance and device mass from A2 and L2);
- point: one point's repeatable cycle, its figures, the injection that fully pumps;
- run: the points as tasks on hiflpc_ros.parallel and the JSON contract;
- report: JSON, CSV, the plot in the seed's form.
docs/design_study.md describes the definitions and the results.
"""
from .point import StudyRules, evaluate
from .run import CONTRACT, build_tasks, evaluate_task, run_study
from .sweep import PRESETS, Sweep, parse_sweep, preset_sweep

__all__ = ["StudyRules", "evaluate", "CONTRACT", "build_tasks", "evaluate_task", "run_study",
           "PRESETS", "Sweep", "parse_sweep", "preset_sweep"]
