"""The lockstep protocol's types and the command value rules, without ROS or message layouts.

A controller plans commands as `Event`s, (sample, channel, value), each taking effect at its
sample. The plant asks for the commands of a span with a `Request` (carrying what the four
sensors read at the sample before it) and the controller answers with a `CommandBatch`,
complete through `k_until` and optionally holding a guarded look-ahead. The message layouts of
both (std_msgs/Float64MultiArray) are in `hiflpc_ros.io.codec`; the logic on either side in
`hiflpc_ros.lockstep`. Every command value is checked by `check_command`, once, wherever it
enters: the Simulator, the plant's lockstep side and the message decoder all use it.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

from .channels import BINARY_COMMANDS, C, COMMAND_NAMES, SENSOR_INDEX

Event = tuple[int, str, float]          # (sample index, command channel, value)
Guard = tuple[int, str, float, float]   # (boundary sample, sensor, lo, hi)


class CommandError(ValueError):
    """A command is malformed, names an unknown channel, or lies in the simulated past."""


# Why a message was refused (`MessageError.kind`), as counted in the plant's and the
# controller's diagnostics.
REFUSAL_KINDS = (
    "malformed",          # wrong layout, sizes, non-finite or out-of-range values
    "too_large",          # over the size limit: refused before it is decoded
    "stale",              # answers no outstanding request (wrong token or span)
    "second_controller",  # from a controller other than the one in charge
    "out_of_step",        # does not continue the commands held (skips or overlaps them)
)


class MessageError(ValueError):
    """A message is malformed (wrong layout, sizes, non-finite or out-of-range values) or does
    not continue the lockstep (commands that skip or overlap those held); `kind` says which
    (REFUSAL_KINDS)."""

    def __init__(self, text: str, kind: str = "malformed"):
        super().__init__(text)
        self.kind = kind if kind in REFUSAL_KINDS else "malformed"


def check_command(channel: str, value) -> float:
    """A command's value rules; returns it as float or raises CommandError naming the fault."""
    if channel not in C:
        raise CommandError(f"unknown command channel '{channel}' (known: {', '.join(COMMAND_NAMES)})")
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise CommandError(f"command '{channel}': value {value!r} is not a number") from None
    if not math.isfinite(v):
        raise CommandError(f"command '{channel}': value {v} is not finite")
    if channel in BINARY_COMMANDS and v not in (0.0, 1.0):
        raise CommandError(f"command '{channel}': value {v} must be 0 or 1")
    if channel == "draw_kg_s" and not 0.0 <= v <= 1.0:
        raise CommandError(f"command 'draw_kg_s': {v} kg/s must lie in [0, 1]")
    return v


def check_event(channel: str, value: float) -> float:
    """`check_command` for a value that arrived in a message: MessageError instead."""
    try:
        return check_command(channel, value)
    except CommandError as exc:
        raise MessageError(str(exc)) from None


@dataclass(frozen=True)
class CommandBatch:
    """The controller's answer to a Request.

    `events`: every command in [k_from, k_until), unconditionally, in time order.
    Look-ahead (k_spec > k_until): `spec_events` in [k_until, k_spec), valid period by period:
    the part from a boundary k on holds only if, for every guard (k, sensor, lo, hi) at that
    boundary, the sensor's reading at sample k - 1 lies in [lo, hi].
    """
    k_from: int
    k_until: int
    events: tuple[Event, ...]
    k_spec: int | None = None
    spec_events: tuple[Event, ...] = ()
    guards: tuple[Guard, ...] = ()
    token: int = 0        # the token of the request it answers (0: none)
    controller: int = 0   # the id of the controller that sent it (0: none)

    @property
    def k_end(self) -> int:
        return self.k_spec if self.k_spec is not None else self.k_until


@dataclass(frozen=True)
class Request:
    """The plant needs commands for [k_from, k_until).

    `token`: a number the plant draws for this request; the answer must carry it.
    `controller`: the id of the controller the plant takes commands from (0: none yet, or the
    last one went silent). `levels`: the command levels (COMMAND_NAMES) the plant holds at
    k_from - 1, i.e. the actuators' state a new controller starts from."""
    k_from: int
    k_until: int
    measured: tuple[float, ...] | None   # the 4 sensors (SENSOR_NAMES) at k_from - 1
    token: int = 0
    controller: int = 0
    levels: tuple[float, ...] | None = None

    def sensor(self, name: str) -> float | None:
        return None if self.measured is None else self.measured[SENSOR_INDEX[name]]

    def level(self, channel: str) -> float | None:
        return None if self.levels is None else self.levels[C[channel]]


ID_LIMIT = 2 ** 48   # tokens and controller ids: integers in [1, ID_LIMIT), exact in float64
