"""The live gap monitor's ROS-free part: the model in lockstep with a rig's own commands, the
per-cycle gap over a sliding window (the normalisation of gap.py, as `diagnose`), and the
window's diagnosis in a worker process (docs/monitor.md).

Input, sample by sample (in blocks, in any interleaving of the two sources):
- `add_pressures(rows)`: rows (t_s, p_comb_pa, p_comp_pa, p_res_pa), what the rig's sensors read;
- `add_levels(t_s, levels, p_buf)`: the command levels as applied at each sample (columns in
  channels.COMMANDS order: the rig's solenoid states, our plant's `state` topic) and the
  buffer sensor's reading.
Joined samples drive the model: every change of a command is pushed at its sample, and the
model is advanced to the last whole controller period the data cover (a period is integrated
at once, so its commands must all be known).

Start: if the first sample is the rig's sample 0 the model starts there, from rest, as the
replay of `diagnose` does (the first cycle is the warm-up); otherwise the monitor waits for the
next cycle start (an opening of the injector the configured cycle opens first) and starts the
model there. A rig that was firing before
it (a command on before it, or that start within daq.QUIET_CYCLES configured cycles of the first
sample heard) is pre-rolled as `diagnose` pre-rolls a run picked up mid-operation: once the
first cycle's commands are in (the next cycle start), the model runs one cycle of them from
rest, its tanks are set to the data's own reservoir and buffer pressures, and the first cycle
is compared like the others (replay.Replay.start_simulator). A rig quiet for longer starts
from rest at that start, its first cycle the warm-up. A gap in the samples (a sample index that
does not follow) logs the gap and restarts the same way.

At the end of each complete cycle (once `SETTLE` samples of the next one are in, so that the
smoothing of the swing sees the same samples as the diagnosis of the whole run), `poll()`
returns a gap message: the window of the last `window_cycles` complete cycles after the
warm-up, GapModel(measured, cycles, labels, [(W, W)]).gap_map(model) (one fold: fit = held
out = the window; the diagnosis of a whole run uses two), the significant cells
(engine.significant) and the cycle figures of data and model for the cycle that ended.
"""
from __future__ import annotations

import math
import time
from concurrent.futures import ProcessPoolExecutor

import numpy as np

from ..core.channels import C, COMMAND_NAMES, N_COMMANDS, O, SAMPLE_DT_S, SENSOR_INDEX
from ..core.config import Config, load_config
from ..core.controller import BufferRegulator, CycleTiming
from .daq import at_rest_before
from .data import MID_OPERATION, from_arrays
from .gap import GAP_SENSORS, GapModel, cycle_figures
from .phases import PHASES, cycle_starts, labels as phase_labels, segment
from .replay import Replay

HOLD_ROWS = 30000      # rows of one source kept while the other has not caught up (3 s)
SETTLE = 16            # samples of the next cycle before a cycle's gap is computed
INIT_SAMPLES = 100     # samples from the start before the model's initial state is taken
_GAP_IDX = [SENSOR_INDEX[s] for s in GAP_SENSORS]
_EVENT_CHANNELS = ("spark", "air_inj", "fuel_inj", "exhaust", "draw_kg_s", "buf_valve")


class Grow:
    """A 2-D array grown at its end in amortised O(1) and cut at its start."""

    def __init__(self, cols: int):
        self.a = np.zeros((1024, cols))
        self.n = 0

    def append(self, rows: np.ndarray) -> None:
        rows = np.asarray(rows, float).reshape(-1, self.a.shape[1])
        m = rows.shape[0]
        if self.n + m > self.a.shape[0]:
            new = np.zeros((max(2 * self.a.shape[0], self.n + m), self.a.shape[1]))
            new[:self.n] = self.a[:self.n]
            self.a = new
        self.a[self.n:self.n + m] = rows
        self.n += m

    def drop(self, m: int) -> None:
        self.a[:self.n - m] = self.a[m:self.n].copy()
        self.n -= m

    @property
    def v(self) -> np.ndarray:
        return self.a[:self.n]


def _keep_last(src: list) -> None:
    """A held source [first sample index, rows] cut to its last HOLD_ROWS rows."""
    n = src[1].shape[0]
    if n > HOLD_ROWS:
        src[0], src[1] = src[0] + n - HOLD_ROWS, src[1][-HOLD_ROWS:]


WORKER_NICE = 10


def _lower_priority() -> None:
    import os
    try:
        os.nice(WORKER_NICE)
    except OSError:        # not allowed here: the worker runs at the monitor's priority
        pass


def _verdict_job(t_s, measured, commands, cfg, effect_ids):
    """The diagnosis of one window (runs in the worker process). The window starts at a cycle
    start of a rig that was firing before it (a window never holds a start from rest: its first
    cycle is cycle 1 or later of a start from rest, or of a pre-rolled start), so it is a run cut
    there mid-operation, and the diagnosis pre-rolls it (replay.replay_for) and compares every
    cycle of the window."""
    from .engine import diagnose
    run = from_arrays(t_s, measured, commands, source="monitor window")
    run.meta["trimmed"] = {"samples": 0, "seconds": 0.0, "why": MID_OPERATION}
    t0 = time.perf_counter()
    out = diagnose(run, cfg, effect_ids, progress=False, workers=1)
    return {"verdict": out["verdict"], "where": out["where"], "gap_total": out["gap_total"],
            "candidates": [{k: c[k] for k in ("label", "shrink", "explained", "params")}
                           for c in out["candidates"][:3]],
            "wall_s": time.perf_counter() - t0}


class MonitorCore:
    def __init__(self, cfg: Config | None = None, window_cycles: int = 8,
                 verdict_every_cycles: int = 8, verdict: bool = True, effect_ids=None,
                 cfg_overrides: dict | None = None, log=print, regulate_buffer: bool = False):
        if window_cycles < 2:
            raise ValueError("window_cycles must be at least 2")
        self.cfg_overrides = dict(cfg_overrides or {})
        self.cfg = cfg if cfg is not None else load_config(None, self.cfg_overrides or None)
        self.window = int(window_cycles)
        self.verdict_every = int(verdict_every_cycles)
        self.effect_ids = effect_ids
        self.log = log
        self.period = max(1, round(self.cfg["controller.period_s"] / SAMPLE_DT_S))
        self.timing = CycleTiming.from_config(self.cfg)
        # no buffer valve channel in the input (InferredLevels): the controller's regulator on
        # the model's own buffer sensor, decided at each period as the RTW controller does
        self.regulate_buffer = bool(regulate_buffer)
        from .engine import cfg_crack
        self.crack = cfg_crack(self.cfg)
        # the verdict worker runs at a lower priority: on a small machine it shares the cores
        # with the rig's own nodes (a realtime plant), which must not wait for it
        self.pool = ProcessPoolExecutor(max_workers=1, initializer=_lower_priority) \
            if verdict and verdict_every_cycles > 0 else None
        self.pending = None          # (future, window cycles, cycle index at submission)
        self.verdicts_skipped = 0
        self.restarts = 0
        self.last_verdict = None
        self._src = {"p": None, "l": None}   # per source: [k0, rows] not yet joined
        self._reset(None)

    # --- state -----------------------------------------------------------------------------
    def _reset(self, reason: str | None) -> None:
        if reason:
            self.restarts += 1
            self.log(f"monitor: {reason}: restarting the window at the next cycle start")
        self.k_next = None           # next rig sample expected (joined)
        self.origin = None           # rig sample index of the model's sample 0
        self.armed_prev = None       # injector state at the previous sample (waiting for start)
        self._meas, self._cmds = Grow(4), Grow(N_COMMANDS)
        self.sim = None
        self.sim_k0 = 0              # the simulator's sample of the model's sample 0 (pre-roll)
        self.prerolled = False
        self.waited = 0              # samples heard before the first cycle start
        self.heard_command = False   # ... and whether any command was on in them
        self._model = Grow(4)        # x_check lift, then the three modelled sensors
        self.base = 0                # model sample index of the buffers' first row
        self.cycle_base = 0          # cycles dropped with the samples before `base`
        self.next_check = SETTLE     # buffer length at which the cycles are looked at again
        self.pushed = 0              # samples whose command changes are pushed
        self.done_cycles = 0         # complete cycles already reported
        self.since_verdict = 0

    @property
    def n(self) -> int:
        return self._meas.n

    @property
    def unjoined_rows(self) -> int:
        """Rows of input held until the other source covers them."""
        return sum(v[1].shape[0] for v in self._src.values() if v is not None)

    @property
    def lag_samples(self) -> int:
        """Samples of data the model has not reached yet."""
        return 0 if self.sim is None else self.n - self._model.n

    meas = property(lambda self: self._meas.v)
    cmds = property(lambda self: self._cmds.v)
    xcheck = property(lambda self: self._model.v[:, 0])
    model_cols = property(lambda self: self._model.v[:, 1:])

    # --- input -----------------------------------------------------------------------------
    def add_pressures(self, rows: np.ndarray) -> None:
        rows = np.asarray(rows, float)
        if rows.shape[0]:
            self._add("p", int(round(rows[0, 0] / SAMPLE_DT_S)), rows[:, 1:4])

    def add_levels(self, t_s: np.ndarray, levels: np.ndarray, p_buf: np.ndarray) -> None:
        t_s = np.asarray(t_s, float)
        if t_s.size:
            lv = np.column_stack([np.asarray(levels, float), np.asarray(p_buf, float)])
            self._add("l", int(round(t_s[0] / SAMPLE_DT_S)), lv)

    def _add(self, key: str, k0: int, rows: np.ndarray) -> None:
        cur = self._src[key]
        if cur is not None:
            end = cur[0] + cur[1].shape[0]
            if k0 + rows.shape[0] <= end:
                return                                   # a repeat
            if k0 < end:
                rows, k0 = rows[end - k0:], end
            if k0 == end:
                cur[1] = np.concatenate([cur[1], rows])
            else:
                self._src[key] = [k0, rows]              # a gap in this source
        else:
            self._src[key] = [k0, rows]
        if self.k_next is not None and k0 + rows.shape[0] <= self.k_next:
            return
        self._join()

    def _join(self) -> None:
        p, l_ = self._src["p"], self._src["l"]
        if p is None or l_ is None:
            # one source heard only (no levels yet: timing not yet inferred, an idle rig):
            # keep its last HOLD_ROWS, as when one source is far ahead of the other
            s = p if l_ is None else l_
            if s is not None:
                _keep_last(s)
            return
        a = max(p[0], l_[0])
        b = min(p[0] + p[1].shape[0], l_[0] + l_[1].shape[0])
        if b <= a:
            # one source is far ahead of the other (a topic stopped): keep at most HOLD_ROWS
            _keep_last(p)
            _keep_last(l_)
            return
        P = p[1][a - p[0]:b - p[0]]
        L = l_[1][a - l_[0]:b - l_[0]]
        p[0], p[1] = b, p[1][b - p[0]:]
        l_[0], l_[1] = b, l_[1][b - l_[0]:]
        if self.k_next is not None and a != self.k_next:
            self._reset(f"samples missing from t = {self.k_next * SAMPLE_DT_S:.4f} s to "
                        f"{a * SAMPLE_DT_S:.4f} s")
        if self.origin is None:
            # a cycle starts where the injector the configured cycle opens first opens (the
            # other's opening can lie inside the cycle under way: daq.start_at_first_cycle)
            inj = L[:, C[self.timing.lead_injector]] > 0
            prev = np.concatenate([[self.armed_prev if self.armed_prev is not None else True],
                                   inj[:-1]])
            starts = np.flatnonzero(inj & ~prev)
            if a == 0:
                i0 = 0
            elif starts.size:
                i0 = int(starts[0])
            else:
                self.armed_prev = bool(inj[-1])
                self.k_next = b
                self.waited += b - a
                self.heard_command |= bool(L[:, :N_COMMANDS].any())
                return
            self.waited += i0
            self.heard_command |= bool(L[:i0, :N_COMMANDS].any())
            self.origin = a + i0
            P, L = P[i0:], L[i0:]
        self.k_next = b
        self._flush(np.column_stack([P, L[:, N_COMMANDS:]]), L[:, :N_COMMANDS])

    def _flush(self, rows_m, rows_c) -> None:
        if not len(rows_m):
            return
        self._meas.append(rows_m)
        self._cmds.append(rows_c)
        self._advance_model()

    # --- the model in lockstep ---------------------------------------------------------------
    def _running(self) -> bool:
        """Whether the rig was firing before the model's sample 0: it started at a cycle start
        after the rig's sample 0, with a command on before it or within QUIET_CYCLES configured
        cycles of the first sample heard (daq.at_rest_before, the rule of
        daq.start_at_first_cycle)."""
        return bool(self.origin) and (self.heard_command or
                                      not at_rest_before(self.waited, self.timing))

    def _advance_model(self) -> None:
        if self.sim is None:
            running = self._running()
            if running:
                # the pre-roll runs the first cycle's commands: wait for the next cycle start
                # (or two configured cycles: the first cycle's length is then the configured one)
                if len(cycle_starts(self.cmds)) < 2 and self.n < 2 * self.timing.period:
                    return
            elif self.n < INIT_SAMPLES:
                return
            n0 = self.n if running else INIT_SAMPLES
            rp = Replay(from_arrays(np.arange(n0) * SAMPLE_DT_S, self.meas[:n0], self.cmds[:n0]),
                        self.cfg, preroll=running)
            self.sim = rp.start_simulator()
            self.sim_k0, self.prerolled = rp.preroll_samples, running
            self.replay_info = rp.describe()
            self._reg = BufferRegulator(self.cfg["controller.buf_on_pa"],
                                        self.cfg["controller.buf_off_pa"]) \
                if self.regulate_buffer else None
            self._last_buf = None
            self._held = []
        a, b = self.pushed, self.n
        events = self._held + [(k + self.base, ch, v) for k, ch, v in self._events(a, b)]
        self._held = []
        self.pushed = b
        target = ((b + self.base) // self.period) * self.period
        k0 = self.sim_k0                  # model sample k is the simulator's k + k0
        if self._reg is None:
            for k, ch, v in events:
                self.sim.push(k + k0, ch, v)
            events = []
        while self.sim.next_sample - k0 < target:
            k = self.sim.next_sample - k0
            end = target if self._reg is None else min(target, (k // self.period + 1) * self.period)
            if self._reg is not None:
                if self._last_buf is not None and k % self.period == 0:
                    v = self._reg.decide(self._last_buf)
                    if v is not None:
                        self.sim.push(k + k0, "buf_valve", v)
                while events and events[0][0] < end:
                    e = events.pop(0)
                    self.sim.push(e[0] + k0, e[1], e[2])
            blk = self.sim.advance(end - k)
            self._last_buf = float(blk.measured[-1, SENSOR_INDEX["buffer"]])
            self._model.append(np.column_stack([blk.true[:, O["x_check_m"]],
                                                blk.measured[:, _GAP_IDX]]))
        self._held = events              # beyond the last whole period: after its decision

    def _events(self, a: int, b: int) -> list[tuple[int, str, float]]:
        ev = []
        for ch in _EVENT_CHANNELS:
            x = self.cmds[max(a - 1, 0):b, C[ch]]
            if a == 0 and x.size and x[0] != 0.0:
                ev.append((0, ch, float(x[0])))
            off = max(a - 1, 0)
            for i in np.flatnonzero(np.diff(x) != 0.0) + 1:
                ev.append((off + int(i), ch, float(x[i])))
        return sorted(ev, key=lambda e: e[0])

    # --- output ----------------------------------------------------------------------------
    def poll(self) -> list[dict]:
        """Gap messages (dicts) of the cycles that have ended since the last call, and the
        window verdicts the worker has finished ({'kind': 'verdict', ...})."""
        out = []
        if self.pending is not None and self.pending[0].done():
            fut, win, at = self.pending
            self.pending = None
            try:
                res = fut.result()
                res.update(kind="verdict", window_cycles=win, at_cycle=at)
            except Exception as exc:  # noqa: BLE001 - a window the diagnosis cannot take
                res = {"kind": "verdict", "window_cycles": win, "at_cycle": at,
                       "error": str(exc)}
            self.last_verdict = res
            out.append(res)
        nm = self._model.n
        if nm < self.next_check:
            return out
        cmds = self.cmds[:nm]
        inj = (cmds[:, C["air_inj"]] > 0) | (cmds[:, C["fuel_inj"]] > 0)
        lo = max(self.next_check - SETTLE - 1, 0)
        rising = np.flatnonzero(inj[lo + 1:nm - SETTLE + 1] & ~inj[lo:nm - SETTLE]) + lo + 1
        if not rising.size:                              # no cycle can have ended
            self.next_check = nm + 1
            return out
        self.next_check = nm + 1
        cycles = segment(cmds, self.xcheck)
        ended = [c for c in cycles[:-1] if c.end + SETTLE <= nm]
        new = [c for c in ended if c.index + self.cycle_base >= self.done_cycles]
        if not new:
            return out
        lab = phase_labels(cycles, nm)
        for c in new:
            msg = self._gap_message(cycles, c, lab, nm)
            if msg is not None:
                out.append(msg)
                self._maybe_verdict(cycles, msg)
        self.done_cycles = ended[-1].index + self.cycle_base + 1
        self._trim(cycles, ended)
        return out

    def _trim(self, cycles, ended) -> None:
        """Drop the samples before the cycle preceding the oldest one a window still needs."""
        keep = len(ended) - self.window - 2
        if keep < 4 * self.window:
            return
        cut = cycles[keep].start
        if cut <= 0 or cut > self._model.n:
            return
        for g in (self._meas, self._cmds, self._model):
            g.drop(cut)
        self.base += cut
        self.pushed -= cut
        self.cycle_base += keep
        self.next_check = max(self.next_check - cut, SETTLE)

    def window_of(self, cycles, last) -> list[int]:
        # cycle 0 of a model started from rest is the warm-up; a pre-rolled one compares it
        first = 1 if self.cycle_base == 0 and not self.prerolled else 0
        ok = [c.index for c in cycles[first:last.index + 1] if c.complete]
        return ok[-self.window:]

    def _gap_message(self, cycles, c, lab, nm) -> dict | None:
        from .engine import significant
        win = self.window_of(cycles, c)
        if len(win) < 2 or not c.complete:
            return None
        gm = GapModel(self.meas[:nm], cycles, lab, [(win, win)])
        g = gm.gap_map(self.model_cols)
        sig = [{"sensor": s, "phase": p, "gap": g["gap"][s][p], "floor": g["floor"][s][p]}
               for s in GAP_SENSORS for p in PHASES if significant(g, s, p)]
        sig.sort(key=lambda x: -x["gap"])
        meas_cols = self.meas[:nm, _GAP_IDX]
        fd = cycle_figures(meas_cols, [c], self.crack)
        fm = cycle_figures(self.model_cols, [c], self.crack)
        k0 = self.origin + self.base
        cb = self.cycle_base
        return {"kind": "gap", "cycle": c.index + cb, "t_start_s": (k0 + c.start) * SAMPLE_DT_S,
                "t_end_s": (k0 + c.end) * SAMPLE_DT_S, "window": [i + cb for i in win],
                "full": len(win) >= self.window, "restarts": self.restarts,
                "start_s": k0 * SAMPLE_DT_S,
                "gap": g["gap"], "floor": g["floor"], "raw": g["raw"], "gap_total": g["total"],
                "scale_pa": gm.scales, "significant": sig,
                "figures": {"data": fd[0] if fd else None, "model": fm[0] if fm else None}}

    def _maybe_verdict(self, cycles, msg) -> None:
        if self.pool is None or not msg["full"]:
            return
        # the first full window, then every verdict_every cycles
        self.since_verdict += 1
        if (self.since_verdict - 1) % self.verdict_every:
            return
        if self.pending is not None:
            self.verdicts_skipped += 1
            return
        win = [i - self.cycle_base for i in msg["window"]]
        by = {c.index: c for c in cycles}
        a, b = by[win[0]].start, by[win[-1]].end
        t = (self.origin + self.base + np.arange(a, b)) * SAMPLE_DT_S
        fut = self.pool.submit(_verdict_job, t, self.meas[a:b].copy(), self.cmds[a:b].copy(),
                               self.cfg, self.effect_ids)
        self.pending = (fut, msg["window"], msg["cycle"])

    def close(self) -> None:
        if self.pool is not None:
            self.pool.shutdown(wait=False, cancel_futures=True)
            self.pool = None


def status_of(gap: dict | None, verdict: dict | None, stalled_s: float | None,
              stall_after_s: float, behind_s: float, behind_limit_s: float):
    """(level, message, values) of the monitor's /diagnostics status (0 OK, 1 WARN, 2 ERROR)."""
    vals = {}
    if verdict is not None and "verdict" in verdict:
        v = verdict["verdict"]
        lead = v["effect"] + (f":{v['sensor']}" if v.get("sensor") else "")
        vals.update(verdict_effect=lead, verdict_shrink=v.get("shrink"),
                    verdict_confident=v.get("confident"))
    else:
        lead = None
    if stalled_s is not None and stalled_s > stall_after_s:
        return 2, f"no data for {stalled_s:.1f} s" + (f"; last verdict: {lead}" if lead else ""), vals
    if behind_s > behind_limit_s:
        return 2, f"the model cannot follow: {behind_s:.1f} s behind the data", vals
    if gap is None:
        return 0, "waiting for a cycle", vals
    vals.update(cycle=gap["cycle"], gap_total=gap["gap_total"])
    if gap["significant"]:
        top = gap["significant"][0]
        vals.update(where=f"{top['sensor']}/{top['phase']}")
        msg = (f"gap in {top['sensor']}/{top['phase']} {top['gap']:.3g} (floor "
               f"{top['floor']:.2g})")
        if lead and lead not in ("none",):
            msg += f"; leading effect: {lead}"
        return 1, msg, vals
    return 0, "within noise" + (f"; last verdict: {lead}" if lead else ""), vals


def jsonable(x):
    if isinstance(x, dict):
        return {k: jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [jsonable(v) for v in x]
    if isinstance(x, (np.floating, float)):
        return float(x) if math.isfinite(float(x)) else None
    if isinstance(x, (np.integer,)):
        return int(x)
    return x


__all__ = ["MonitorCore", "status_of", "jsonable", "COMMAND_NAMES"]
