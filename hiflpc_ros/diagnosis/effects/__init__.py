"""The library of candidate unmodelled effects, and the extension point for one's own.

An effect is an augmentation of the model (a *plant* effect: config values that switch on a
mechanism the nominal model leaves out) or of one sensor (a *sensor* effect: a transform of the
sensor's reading). Each has named parameters with bounds; the nominal model is one point of its
parameter space (`nominal`), so "how much of the gap does it close" is always measured from the
same baseline. `draw` gives the magnitudes the withheld-effect study uses (harness.py): random,
within the bounds, and large enough to matter on a rig.

Extension point (no package edit needed)
----------------------------------------
Define an Effect and register it, in a module that `hiflpc diagnose --plugin MODULE` imports
(a dotted module name or a path to a .py file), or that a distribution exposes as an entry point
in the group `hiflpc_ros.effects` (the entry point may name an Effect, a list of them, a
function returning them, or a module that registers them on import):

    from hiflpc_ros.diagnosis.effects import ConfigEffect, SensorEffect, Param, register_effect

    register_effect(ConfigEffect(
        "exhaust_restriction", {"area_m2": "valves.exh_area_m2"},
        [Param("area_m2", 1e-5, 7.854e-5, "m^2")], "exhaust valve smaller than drawn"))

    class Hysteresis(SensorEffect):          # or a sensor effect: transform one sensor column
        id, sensors = "sensor_hysteresis", ("compression",)
        params = (Param("band_pa", 0.0, 2e4, "Pa"),)
        def transform(self, v, cfg, x, true, commands, t_s, state): ...
    register_effect(Hysteresis())

`transform` receives consecutive blocks of one run in order (state: a dict that persists from
block to block), so the same code serves the vectorised whole-run fit and `hiflpc simulate
--effect` (core SensorBank transform hook).
"""
from .base import (DIAGNOSED_SENSORS, REFERENCE_PA, ConfigEffect, Effect, Param,  # noqa: F401
                   PlantEffect, SensorEffect)
from .sensor import SensorDeadVolume, SensorGain, SensorLag, SensorOffsetJump  # noqa: F401
from .plant import plant_library  # noqa: F401
from .registry import (BUILTIN_IDS, ENTRY_POINT_GROUP, Candidate, candidates,  # noqa: F401
                       get_effect, library, load_entry_points, load_plugin, register_effect,
                       unregister_effect)
from .active import ActiveEffect, parse_effect_arg  # noqa: F401
