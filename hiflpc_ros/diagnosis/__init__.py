"""Sim-to-real gap diagnosis (issue 4), ROS-free.

    from hiflpc_ros.diagnosis import diagnose, load_run
    result = diagnose(load_run("run.csv"))     # the JSON contract as a dict

Modules: `data` (CSV and bag input), `replay` (the model driven by the recorded commands),
`phases` (cycle segmentation), `gap` (normalised error map and per-cycle figures), `effects`
(the candidate library and its extension point), `fit` (bounded least squares with held-out
evaluation), `engine` (the whole diagnosis and its decision rule), `report` (HTML), `synth` and
`harness` (data whose effect is withheld, and the study that shows the tool works).
"""
from .data import DataError, RunData, load_run
from .effects import (Effect, Param, PlantEffect, SensorEffect, ConfigEffect, get_effect,
                      library, register_effect)

__all__ = ["DataError", "RunData", "load_run", "Effect", "Param", "PlantEffect",
           "SensorEffect", "ConfigEffect", "get_effect", "library", "register_effect",
           "diagnose"]


def diagnose(run, cfg=None, **kw):
    """The diagnosis of a recorded run (see `engine.diagnose`)."""
    from .engine import diagnose as _diagnose
    return _diagnose(run, cfg, **kw)
