"""The plant's and the controller's health as diagnostic statuses, without ROS.

The nodes publish these on /diagnostics once a second (diagnostic_msgs/DiagnosticArray, built
by `io.codec.encode_diagnostics`), as rqt_robot_monitor and Foxglove's diagnostics panel read
them: one status per node, level OK / WARN / ERROR, a one-line message naming what is wrong,
and key-values. The thresholds are here, once.
"""
from __future__ import annotations

from typing import Mapping

from ..core.protocol import REFUSAL_KINDS
from ..io import codec
from .gate import CommandGate, fmt_id

LAG_WARN_S = 0.020      # realtime: publication this late is a WARN ...
LAG_ERROR_S = 1.0       # ... and this late an ERROR
RECORDER_WARN_S = 0.5   # fast mode: waiting this long for a recorder is a WARN
RECENT_S = 5.0          # refusals and second controllers within this long are reported
PLANT_SILENT_S = 2.0    # controller: no request from a plant for this long is a WARN


def _worst(problems: list[tuple[int, str]], ok_text: str) -> tuple[int, str]:
    if not problems:
        return codec.OK, ok_text
    level = max(p[0] for p in problems)
    return level, "; ".join(t for lv, t in sorted(problems, key=lambda p: -p[0]))


def plant_status(name: str, hardware_id: str, *, mode: str, started: bool, finished: bool,
                 sim_t_s: float, lag_s: float | None, lag_max_s: float | None,
                 waiting_s: float | None, gate: CommandGate, queue_depth: int,
                 horizon_s: float, counts: Mapping[str, int],
                 scheduling: str | None = None, recorders: int = 0,
                 recorder_held_s: float | None = None) -> codec.DiagnosticStatus:
    """`lag_s` / `lag_max_s`: realtime lag now / the largest since the last status (None in
    fast mode); `waiting_s`: how long the outstanding request has gone unanswered (None if
    the plant holds the commands it needs); `queue_depth`: messages waiting for their due
    time; `recorders`: recorders a fast plant keeps within its lead of, `recorder_held_s`: how
    long one has held it (None: not held)."""
    problems: list[tuple[int, str]] = []
    if not started:
        problems.append((codec.WARN, "waiting for a controller on sample_hold"))
    if waiting_s is not None and not finished:
        if gate.paired is None and waiting_s >= gate.timeout_s:
            problems.append((codec.ERROR, f"stalled: no controller has answered for "
                                          f"{waiting_s:.1f} s"))
        elif waiting_s >= 0.5:
            problems.append((codec.WARN, f"waiting {waiting_s:.1f} s for commands from "
                                         f"controller {fmt_id(gate.paired)}"))
    lag = max(x for x in (lag_s, lag_max_s, 0.0) if x is not None)
    if lag >= LAG_ERROR_S:
        problems.append((codec.ERROR, f"realtime lag {lag * 1e3:.0f} ms"))
    elif lag >= LAG_WARN_S:
        problems.append((codec.WARN, f"realtime lag {lag * 1e3:.1f} ms"))
    if recorder_held_s is not None and recorder_held_s >= RECORDER_WARN_S:
        problems.append((codec.WARN, f"waiting {recorder_held_s:.1f} s for a recorder to "
                                     "write what was published (fast mode)"))
    others = gate.others_within(RECENT_S)
    if others:
        problems.append((codec.WARN, f"second controller {', '.join(map(fmt_id, others))} "
                                     f"refused: controller {fmt_id(gate.paired)} is in charge"))
    recent = {k: n for k, n in gate.refused_within(RECENT_S).items()
              if k != "second_controller"}
    if recent:
        problems.append((codec.WARN, "refused input: " + ", ".join(sorted(recent))))
    level, message = _worst(problems, "finished" if finished else f"running ({mode})")
    values = {
        "mode": mode, "simulated time s": sim_t_s,
        "realtime lag ms": None if lag_s is None else lag_s * 1e3,
        "realtime lag max ms (last 1 s)": None if lag_max_s is None else lag_max_s * 1e3,
        "controller in charge": fmt_id(gate.paired),
        "second controllers refused (last 5 s)": ", ".join(map(fmt_id, others)) or "none",
        "waiting for commands s": waiting_s,
        "holds commands until s": horizon_s,
        "queue depth": queue_depth,
        **{f"refused {k}": gate.refused.get(k, 0) for k in REFUSAL_KINDS},
        "refused reservoir/draw": counts.get("draws_refused", 0),
        "look-aheads capped": gate.capped,
        "controller hand-overs": gate.handovers,
        "commands taken": counts.get("commands", 0),
        "requests": counts.get("requests", 0),
        "recorders kept up with (fast mode)": recorders,
        "waiting for a recorder s": recorder_held_s,
    }
    if scheduling is not None:
        values["loop scheduling"] = scheduling
    return codec.diagnostic_status(name, level, message, values, hardware_id)


def controller_status(name: str, hardware_id: str, *, ident: int, in_charge: bool | None,
                      plant_controller: int | None, mode: str, fired: int,
                      since_request_s: float | None, answered: Mapping[str, int],
                      refused: Mapping[str, int], last_refused_age_s: float | None,
                      pending: int) -> codec.DiagnosticStatus:
    problems: list[tuple[int, str]] = []
    if since_request_s is None:
        problems.append((codec.WARN, "no plant heard on sample_hold yet"))
    elif since_request_s >= PLANT_SILENT_S:
        problems.append((codec.WARN, f"no request from the plant for {since_request_s:.1f} s"))
    if in_charge is False:
        problems.append((codec.WARN, f"standby: controller {fmt_id(plant_controller)} is in "
                                     "charge of the plant (this one's answers are refused)"))
    if last_refused_age_s is not None and last_refused_age_s <= RECENT_S:
        problems.append((codec.WARN, "refused input: " + ", ".join(
            sorted(k for k, n in refused.items() if n))))
    level, message = _worst(problems, "in charge of the plant")
    values = {
        "controller id": fmt_id(ident), "in charge": bool(in_charge),
        "controller in charge": fmt_id(plant_controller), "mode": mode, "cycles fired": fired,
        "since last request s": since_request_s, "pending commands": pending,
        **{f"answered {k}": n for k, n in answered.items()},
        **{f"refused {k}": n for k, n in refused.items()},
    }
    return codec.diagnostic_status(name, level, message, values, hardware_id)
