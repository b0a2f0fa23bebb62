"""The built-in plant effects: config values that switch on mechanisms the nominal model
leaves out."""
from __future__ import annotations

import math

from ...core.channels import SAMPLE_DT_S
from .base import ConfigEffect, Effect, Param

def _rel(lo, hi, both=True):
    """Draw a relative change of magnitude in [lo, hi], either sign (or only +)."""
    def draw(rng, nom):
        name, val = next(iter(nom.items()))
        sgn = rng.choice([-1.0, 1.0]) if both else 1.0
        return {name: val * math.exp(sgn * rng.uniform(math.log(1 + lo), math.log(1 + hi)))}
    return draw


def plant_library() -> list[Effect]:
    P = Param
    return [
        ConfigEffect("residual_piston_motion", {"flow_m3_s": "piston.residual_flow_m3_s"},
                     [P("flow_m3_s", 0.0, 1e-3, "m^3/s", "piston flow left when injection starts",
                        draw_lo=5e-5, draw_hi=3e-4, log=True)],
                     "the liquid piston is still moving when a cycle's injection starts",
                     "ch. 6.5: the model sets an initial position, not a velocity"),
        ConfigEffect("diaphragm_damping", {"damping_pa_s_m3": "piston.diaphragm_damping_pa_s_m3"},
                     [P("damping_pa_s_m3", 0.0, 3e8, "Pa s/m^3", "linear damping of the diaphragms",
                        draw_lo=3e7, draw_hi=2e8)],
                     "viscous damping in the diaphragms (rubber hysteresis)", "ch. 5 Eq 33 (elastic only)"),
        ConfigEffect("ignition_delay", {"delay_s": "combustion.ignition_delay_s"},
                     [P("delay_s", 0.0, 5e-3, "s", "spark to start of heat release",
                        draw_lo=5e-4, draw_hi=4e-3, step=SAMPLE_DT_S, phase=True)],
                     "delay between the spark and the start of heat release", "ch. 5 Eq 22-29"),
        ConfigEffect("combustion_energy", {"c_hr": "combustion.c_hr"},
                     [P("c_hr", 0.5, 1.2, "", "fraction of the fuel's heating value released")],
                     "combustion efficiency C_Hr differs", "ch. 5 Eq 22, Table 6-2",
                     draw_fn=_rel(0.06, 0.2)),
        ConfigEffect("wall_heat_loss", {"h_w_per_k": "combustion.wall_h_w_per_k"},
                     [P("h_w_per_k", 0.05, 10.0, "W/K", "combustion chamber wall conductance",
                        draw_lo=0.5, draw_hi=5.0, log=True)],
                     "more heat loss through the combustion chamber wall than the model's "
                     "0.05 W/K quench", "not in the seed (App. B has 0; docs/model.md: quench)"),
        ConfigEffect("reservoir_heat_loss", {"h_w_per_k": "reservoir.heat_loss_w_per_k"},
                     [P("h_w_per_k", 0.0, 3000.0, "W/K", "reservoir wall conductance H_res A_res")],
                     "reservoir heat loss differs from App. B's 200 W/K", "ch. 6 Eq 20",
                     draw_fn=_rel(1.0, 4.0)),
        ConfigEffect("reservoir_leak", {"area_m2": "reservoir.leak_area_m2"},
                     [P("area_m2", 0.0, 3e-7, "m^2", "leak orifice to atmosphere",
                        draw_lo=3e-8, draw_hi=1.5e-7, log=True)],
                     "the reservoir leaks to atmosphere", "not in the seed"),
        ConfigEffect("check_valve_leak", {"area_m2": "check_valve.leak_area_m2"},
                     [P("area_m2", 0.0, 3e-7, "m^2", "leak past the seated pump check valve",
                        draw_lo=4e-8, draw_hi=1.5e-7, log=True)],
                     "the pump check valve leaks back from the reservoir when seated", "ch. 6.5 (backflow)"),
        ConfigEffect("friction_factor", {"f": "piston.friction_factor"},
                     [P("f", 0.02, 0.4, "", "Darcy friction factor of the inertance tube")],
                     "inertance tube friction differs", "Table 5-2 (0.15), ch. 2-4 (0.02-0.025)",
                     draw_fn=_rel(0.3, 1.0)),
        ConfigEffect("diaphragm_stiffness", {"scale": "diaphragm.stiffness_scale"},
                     [P("scale", 0.1, 0.8, "", "scale on Eq 33's stiffness")],
                     "diaphragm stiffness differs from the Eq 33 fit", "ch. 5 Eq 33, Fig 5-8",
                     draw_fn=_rel(0.15, 0.5)),
        ConfigEffect("combustion_dead_volume",
                     {"v_comb_m3": ("chambers.v_comb_min_m3", "chambers.v_comb_init_m3")},
                     [P("v_comb_m3", 5e-6, 1.5e-5, "m^3", "combustion chamber volume at rest")],
                     "the chamber's rest volume differs (diaphragm plastic deformation)",
                     "ch. 6: V_comb,i TUNED, plastic deformation", draw_fn=_rel(0.2, 0.5)),
        ConfigEffect("pump_valve_discharge", {"cd": "check_valve.cd"},
                     [P("cd", 0.02, 0.3, "", "discharge coefficient of the pump check valve port")],
                     "the pump check valve's port (wire mesh) restricts the flow differently",
                     "docs/model.md calibration (least certain decision), ch. 6 Fig 6-5",
                     draw_fn=_rel(0.3, 0.7)),
    ]
