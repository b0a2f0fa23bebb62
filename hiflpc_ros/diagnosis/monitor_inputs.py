"""What the live monitor can be fed besides our `pressures` and `state` batches (docs/monitor.md).

Each adapter turns one kind of input into the rows MonitorCore takes (`add_pressures` rows
(t_s, p_comb, p_comp, p_res); `add_levels(t_s, levels, p_buf)`), ROS-free, sample by sample on
the 10 kHz grid (sample k at t = k * 1e-4 s):

- SensorJoin: one reading per sample per sensor (a rig driver's sensor_msgs/FluidPressure
  topics): the three chamber sensors joined on their sample index into rows; the buffer sensor,
  if it has a topic, as a fifth column (its last reading at or before the row's sample, or the
  configured initial buffer pressure until one is heard).
- CommandLevels: the levels the plant applied, from the controller's `commands` batches and the
  plant's `sample_hold` requests, by the plant's own rules (lockstep.plant): a batch is taken
  only if it continues the commands held (and, once a request has been heard, answers one of
  them); its events hold unconditionally through t_until; its look-ahead is known to have been
  applied up to where the plant's next request starts (the plant asks from where it stopped
  taking it). Levels are known, and given to the monitor, up to there. The two topics need not
  arrive in order: a batch whose request has not been heard yet waits for it (for at most
  HOLD_REQUESTS further requests; then it answered none and is refused). A request also carries
  the actuators' levels and the four sensors at its start: the levels a monitor started on a
  running plant begins from, and the buffer reading.
- InferredLevels: no command source at all. The timing comes from the controller config and
  each cycle's phase from the data, as `diagnose` does for a DAQ without command channels
  (daq.infer_cycle_starts: the configured period unless the data's differs, the phase from the
  feature of the cycle the commands fix that the model reproduces best): once `CAL_CYCLES`
  periods of data are in, the cycle starts are inferred over them and the levels of the
  configured schedule given from the first sample; later starts are extrapolated at the
  inferred period, and re-inferred over the last `CAL_CYCLES` periods every `recal_cycles`
  cycles (the rig's clock and the config's may differ slightly), moving only starts the monitor
  has not yet been given. No buffer valve channel: MonitorCore then runs the controller's
  buffer regulator on the model's own buffer (regulate_buffer=True), as the replay does.
"""
from __future__ import annotations

import numpy as np

from ..core.channels import C, N_COMMANDS, SAMPLE_DT_S, SENSOR_INDEX
from ..core.config import Config
from ..core.controller import CycleTiming
from ..core.protocol import CommandBatch, Request
from .data import DataError

CHAMBER_SENSORS = ("combustion", "compression", "reservoir")
JOIN_REACH = 2000       # samples one sensor may run ahead of another before the gap is given up
HOLD_REQUESTS = 4       # requests a batch waits for its own before it is refused
CAL_CYCLES = 8           # periods of data the timing is inferred over


def _rows_t(k0: int, n: int) -> np.ndarray:
    return (k0 + np.arange(n)) * SAMPLE_DT_S


class SensorJoin:
    """Per-sensor samples joined into pressure rows on their sample index."""

    def __init__(self, buffer_default_pa: float):
        self.pending = {s: {} for s in CHAMBER_SENSORS}
        self.latest = dict.fromkeys(CHAMBER_SENSORS, -1)   # the newest sample of each sensor
        self.next_k: int | None = None
        self.p_buf = float(buffer_default_pa)
        self.buffer: dict[int, float] = {}
        self.dropped = 0                # samples some sensor never delivered

    def add_buffer(self, k: int, value: float) -> None:
        if self.next_k is not None and k < self.next_k:
            self.p_buf = float(value)  # late: holds from the next row on
        else:
            self.buffer[k] = float(value)

    def add(self, sensor: str, k: int, value: float) -> np.ndarray | None:
        """Take one reading; the rows (t_s, comb, comp, res, p_buf) now complete, in order, or
        None."""
        if sensor not in self.pending:
            raise KeyError(sensor)
        if self.next_k is not None and k < self.next_k:
            return None                 # a repeat, or older than rows already given
        self.pending[sensor][k] = float(value)
        if k > self.latest[sensor]:
            self.latest[sensor] = k
        if self.next_k is not None and k != self.next_k and \
                min(self.latest.values()) - self.next_k <= JOIN_REACH:
            return None                 # the row waited for is still incomplete
        return self._ready()

    def _ready(self) -> np.ndarray | None:
        pend = self.pending
        if self.next_k is None:
            common = set(pend["combustion"]).intersection(pend["compression"], pend["reservoir"])
            if not common:
                return None
            self.next_k = min(common)
            for d in pend.values():                  # older partial samples: never complete
                for k in [k for k in d if k < self.next_k]:
                    del d[k]
        out = []
        k = self.next_k
        while True:
            if all(k in d for d in pend.values()):
                due = sorted(kb for kb in self.buffer if kb <= k)
                if due:                          # the latest reading at or before the row
                    self.p_buf = self.buffer[due[-1]]
                    for kb in due:
                        del self.buffer[kb]
                out.append((k, *(pend[s].pop(k) for s in CHAMBER_SENSORS), self.p_buf))
                k += 1
                continue
            # a sample one sensor lacks: wait unless every sensor is far past it
            ahead = min(self.latest.values())
            if ahead - k <= JOIN_REACH:
                break
            common = [j for j in pend["combustion"] if j > k and all(j in d for d in pend.values())]
            if not common:
                break
            k2 = min(common)
            for d in pend.values():
                for j in [j for j in d if j < k2]:
                    del d[j]
            self.dropped += k2 - k
            k = k2
        self.next_k = k
        if not out:
            return None
        a = np.array(out, float)
        a[:, 0] *= SAMPLE_DT_S
        return a


class CommandLevels:
    """Command levels, sample by sample, from `commands` batches and `sample_hold` requests."""

    def __init__(self, buffer_default_pa: float, log=print):
        self.log = log
        self.levels = np.zeros(N_COMMANDS)   # held at sample k - 1
        self.k: int | None = None            # first sample whose levels are not yet given
        self.known = None                    # levels are determined for samples < known
        self.events: list = []               # (k, channel, value) not yet applied, in order
        self.spec = None                     # (k_spec, events) of the last batch's look-ahead
        self.tokens: dict[int, int] = {}     # token -> k_from of the requests heard
        self.p_buf = float(buffer_default_pa)
        self._p_buf_at: list = []            # (k, p_buf) from requests, not yet given
        self.held: list = []                 # [batch, requests heard since] awaiting a token
        self.refused = {"out_of_step": 0, "unknown_token": 0}

    def add_request(self, req: Request):
        """Take a request; the rows now known (held batches it answers), or None."""
        self.tokens[req.token] = req.k_from
        if len(self.tokens) > 256:
            for t in list(self.tokens)[:-256]:
                del self.tokens[t]
        if req.measured is not None:
            self._p_buf_at.append((req.k_from, float(req.measured[SENSOR_INDEX["buffer"]])))
        if self.k is None and req.levels is not None:
            self.levels = np.asarray(req.levels, float).copy()
        for h in self.held:
            if req.k_from > h[0].k_from:
                h[1] += 1                            # a request past the batch's own span
        return self._drain()

    def add_batch(self, b: CommandBatch):
        """Take a batch; the rows now known, as (t_s, levels, p_buf) or None."""
        if not self.tokens:                          # no requests heard: continuity only
            return self._batch(b)
        self.held.append([b, 0])
        return self._drain()

    def _drain(self):
        """The held batches in time order, each once its request is heard; one whose request
        never comes (HOLD_REQUESTS later requests) answered none: refused."""
        out = None
        self.held.sort(key=lambda h: h[0].k_from)
        while self.held:
            b, late = self.held[0]
            if b.token in self.tokens:
                self.held.pop(0)
                out = _cat(out, self._batch(b))
            elif late >= HOLD_REQUESTS or (self.known is not None and b.k_until <= self.known):
                self.held.pop(0)
                self.refused["unknown_token"] += 1
            else:
                # an unanswered batch first: the later ones wait, unless one of them continues
                # the commands held (then this one is a rogue's)
                nxt = next((i for i, h in enumerate(self.held) if h[0].token in self.tokens
                            and h[0].k_from == self.known), None)
                if nxt is None:
                    break
                out = _cat(out, self._batch(self.held.pop(nxt)[0]))
        return out

    def _batch(self, b: CommandBatch):
        if self.known is None:
            self.k = self.known = b.k_from
        if b.k_until <= self.known:
            return None                                          # a repeat
        if self.spec is not None and self.known < b.k_from <= self.spec[0]:
            # the plant asks from b.k_from: it took the look-ahead up to there
            self.events += [e for e in self.spec[1] if e[0] < b.k_from]
            self.known = b.k_from
        self.spec = None
        if b.k_from > self.known:
            self.log(f"monitor: no commands for samples {self.known} to {b.k_from}: levels "
                     f"restart at t = {b.k_from * SAMPLE_DT_S:.4f} s")
            rows = self._emit()
            self.k = self.known = b.k_from
            self.events = []
            out = self._take(b)
            return _cat(rows, out)
        if b.k_from < self.known:
            self.refused["out_of_step"] += 1
            return None
        return self._take(b)

    def _take(self, b: CommandBatch):
        self.events += list(b.events)
        self.known = b.k_until
        if b.k_spec is not None and b.k_spec > b.k_until:
            self.spec = (b.k_spec, list(b.spec_events))
        return self._emit()

    def _emit(self):
        a, e = self.k, self.known
        if e <= a:
            return None
        n = e - a
        lv = np.empty((n, N_COMMANDS))
        pb = np.empty(n)
        cur = self.levels.copy()
        evs = sorted(self.events, key=lambda x: x[0])
        rest = [x for x in evs if x[0] >= e]
        evs = [x for x in evs if x[0] < e]
        bufs = sorted(self._p_buf_at)
        self._p_buf_at = [x for x in bufs if x[0] >= e]
        bufs = [x for x in bufs if x[0] < e]
        # change points of either the levels or the buffer reading
        cuts = sorted({max(k, a) for k, _, _ in evs} | {max(k, a) for k, _ in bufs} | {a, e})
        ie = ib = 0
        for lo, hi in zip(cuts[:-1], cuts[1:]):
            while ie < len(evs) and max(evs[ie][0], a) <= lo:
                cur[C[evs[ie][1]]] = evs[ie][2]
                ie += 1
            while ib < len(bufs) and max(bufs[ib][0], a) <= lo:
                self.p_buf = bufs[ib][1]
                ib += 1
            lv[lo - a:hi - a] = cur
            pb[lo - a:hi - a] = self.p_buf
        self.levels = cur
        self.events = rest
        self.k = e
        return _rows_t(a, n), lv, pb


def _cat(x, y):
    if x is None:
        return y
    if y is None:
        return x
    return tuple(np.concatenate([p, q]) for p, q in zip(x, y))


class InferredLevels:
    """The configured schedule's levels, at cycle starts inferred from the data."""

    def __init__(self, cfg: Config, recal_cycles: int = 8, log=print):
        self.cfg = cfg
        self.log = log
        self.tm = CycleTiming.from_config(cfg)
        self.P = self.tm.period
        self.recal = max(1, int(recal_cycles))
        self.keep = CAL_CYCLES * self.P
        self.buf = np.zeros((0, 4))            # the last samples (comb, comp, res, p_buf)
        self.k_buf = None                      # sample index of buf's first row
        self.k = None                          # first sample whose levels are not yet given
        self.starts: list[int] = []            # cycle starts given or predicted (sample index)
        self.anchor = None                     # (sample, period): the last inference
        self.cycles_since = 0
        self.report = None
        self.failures = 0
        self.retry_at = -1                     # no inference before this sample
        self.p_buf = float(cfg["initial.p_buf_pa"])

    def add_pressures(self, rows: np.ndarray):
        """Take pressure rows (t_s, comb, comp, res[, p_buf]: the buffer's reading, if there
        is one, else p_buf); the level rows now known, or None."""
        rows = np.asarray(rows, float)
        if rows.shape[1] < 5:
            rows = np.column_stack([rows[:, :4], np.full(rows.shape[0], self.p_buf)])
        if not rows.shape[0]:
            return None
        k0 = int(round(rows[0, 0] / SAMPLE_DT_S))
        if self.k_buf is not None and k0 != self.k_buf + self.buf.shape[0]:
            if k0 < self.k_buf + self.buf.shape[0]:
                skip = self.k_buf + self.buf.shape[0] - k0
                rows, k0 = rows[skip:], k0 + skip
                if not rows.shape[0]:
                    return None
            else:                                  # a gap: infer afresh after it
                self.log(f"monitor: pressures missing before t = {k0 * SAMPLE_DT_S:.4f} s: "
                         f"inferring the timing afresh")
                self.buf, self.k_buf, self.k = np.zeros((0, 4)), None, None
                self.starts, self.anchor = [], None
        if self.k_buf is None:
            self.k_buf = k0
        self.buf = np.concatenate([self.buf, rows[:, 1:5]])
        end = self.k_buf + self.buf.shape[0]
        if self.anchor is None:
            if self.buf.shape[0] < self.keep or end < self.retry_at:
                return None
            if not self._infer():
                self.retry_at = end + self.P      # (an idle rig: try again a period later)
                self._trim(end)
                return None
        out = self._step(end)
        self._trim(end)
        return out

    def _trim(self, end: int) -> None:
        if self.buf.shape[0] > self.keep + self.P:
            cut = self.buf.shape[0] - self.keep
            self.buf = self.buf[cut:]
            self.k_buf += cut

    def _infer(self) -> bool:
        """Cycle starts over the data held (the first time: all of it; then the last
        CAL_CYCLES periods); starts already given stay as they were."""
        from .daq import infer_cycle_starts
        d = self.buf if self.k is None else self.buf[-self.keep:]
        k0 = self.k_buf + self.buf.shape[0] - d.shape[0]
        end = k0 + d.shape[0]
        try:
            starts, rep = infer_cycle_starts(d[:, 0], d[:, 1], d[:, 2], self.cfg)
        except DataError as exc:
            self.failures += 1
            if self.failures == 1:
                self.log(f"monitor: cannot infer the cycle timing yet: {exc}")
            return False
        starts = [s + k0 for s in starts if s + k0 < end]
        if not starts:
            return False
        period = rep["period_ms"] * 1e-3 / SAMPLE_DT_S
        if self.k is None:
            self.k = k0
            self.starts = starts
        else:
            # the starts already given stay; the predicted ones are replaced
            kept = [s for s in self.starts if s < self.k]
            floor = (kept[-1] + self.P // 2) if kept else self.k
            self.starts = kept + [s for s in starts if s >= self.k and s > floor]
        self.anchor = (self.starts[-1], period)
        self.report = rep
        self.cycles_since = 0
        return True

    def _extend(self, end: int) -> None:
        """Predicted starts, at the inferred period from the last inferred one, through a
        period past `end`."""
        last, period = self.anchor
        while self.starts[-1] < end + self.P:
            j = int(round((self.starts[-1] - last) / period)) + 1
            nxt = max(int(round(last + j * period)), self.starts[-1] + self.P // 2)
            self.starts.append(nxt)

    def _emit(self, end: int):
        """The levels of samples [k, end): the configured schedule of every start."""
        a = self.k
        if end <= a:
            return None
        lo = a - 2 * self.P
        lv = np.zeros((end - lo, N_COMMANDS))
        for s in self.starts:
            if s + self.P < lo or s >= end:
                continue
            for k, ch, v in self.tm.events(s):
                if k < end:
                    lv[max(k, lo) - lo:, C[ch]] = v
        self.cycles_since += sum(1 for s in self.starts if a <= s < end)
        self.starts = [s for s in self.starts if s + 2 * self.P >= end] or self.starts[-1:]
        self.k = end
        pb = self.buf[a - self.k_buf:end - self.k_buf, 3]
        return _rows_t(a, end - a), lv[a - lo:], pb

    def _step(self, end: int):
        if self.cycles_since >= self.recal:
            self._infer()              # on failure the last inference goes on
            self.cycles_since = 0
        self._extend(end)
        return self._emit(end)


__all__ = ["SensorJoin", "CommandLevels", "InferredLevels", "CHAMBER_SENSORS"]
