"""The plant's and the controller's side of the lockstep protocol, without ROS.

The ROS nodes (hiflpc_ros.nodes.plant / .controller) are thin wrappers around `PlantLogic`
(plant.py) and `ControllerLogic` (controller.py); params.py says which node owns which
parameter; `run_lockstep` wires the two together in one process exactly as the
graph does, period by period:

  1. the plant asks for commands for the next controller period [k_from, k_until) and sends
     what the four sensors read at its last sample (`sample_hold`);
  2. the controller plans that period from the sensor sample (`commands`);
  3. the plant integrates the period (never past the commands it holds) and goes to 1.

This is the order `core.runner.run_open_loop` uses, so an open-loop run gives the same samples
here, on the graph in `fast` mode, on the graph in `realtime` mode and in `hiflpc simulate`.

Guarded look-ahead (`ControllerLogic.respond(req, lookahead=n)`): the answer may also hold the
next n periods as the controller would plan them if no reading changed its decisions, each
guarded by the readings under which that is so (the buffer regulator's no-change band, the
closed loop's no-fire band). The plant uses them period by period while the guards hold at
each boundary and otherwise asks again from there; the controller keeps its state at every
boundary and re-plans from the one asked for. The commands are exactly those of a one-period
lockstep, with one round trip per n + 1 periods.

The controller's two modes (`open_loop`, the seed's RTW diagram, and `closed_loop`) are those
of `core.controller.Controller`, which ControllerLogic extends. `bagsink.py` writes a run's
messages as the graph would publish them (`hiflpc simulate --bag`); `pacer.py` paces a
realtime plant against a monotonic clock; `recorders.py` keeps a fast plant within a lead of
what its recorders have written.
"""
from .controller import ControllerLogic
from .params import SYNC_KEY, controller_keys, plant_keys, plant_restart_only
from .plant import (Batch, PlantLogic, PlantOutputs, Step, accumulators, sensor_noise,
                    step_messages)
from .runner import (DRAW_PROFILE, LockstepResult, closed_loop_experiment, run_lockstep,
                     setpoint_error)
from ..core.controller import MODES, ClosedLoopSettings

__all__ = ["ControllerLogic", "PlantLogic", "PlantOutputs", "Batch", "Step", "accumulators",
           "sensor_noise", "step_messages", "run_lockstep", "LockstepResult", "closed_loop_experiment",
           "setpoint_error", "DRAW_PROFILE", "plant_keys", "controller_keys",
           "plant_restart_only", "SYNC_KEY", "MODES", "ClosedLoopSettings"]
