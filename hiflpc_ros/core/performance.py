"""Per-cycle performance figures, computed the way the seed's ch. 6 computes them.

A cycle starts at the first injector opening after a spark (or the first of the run), and ends
where the next one starts (or where the run ends). For each cycle:
- reservoir pneumatic potential (ch. 6 Eq 2-12), from the reservoir sensor:
    E_adb(P) = P V / (g - 1) (1 - (P_atm / P)^((g - 1) / g)),   E_iso(P) = P V ln(P / P_atm);
- propane (ch. 6 Eq 13) from the buffer sensor's drop over the cycle,
    m = (P_buf,i - P_buf,f) V_buf / (R_propane T),
  valid while the regulating valve stays shut; in a cycle where it opened, the propane that
  flowed into the chamber (the model's own account) is used and `fuel_method` says so;
- efficiency = gain / (m LHV) (ch. 6 Eq 1), peak pressures from the two chamber sensors.
"""
from __future__ import annotations

import math

import numpy as np

from .channels import C, CYCLE_FIELDS, O, SAMPLE_DT_S, SENSOR_INDEX
from .model import SampleBlock

_PEAK_COLS = [SENSOR_INDEX["combustion"], SENSOR_INDEX["compression"]]
_NONE = np.empty(0, dtype=np.int64)


class CycleTracker:
    """Consumes SampleBlocks in order; yields finished cycles as dicts (CYCLE_FIELDS...)."""

    def __init__(self, cfg, keep: bool = True):
        """`keep`: hold every finished cycle in `cycles` (a run of bounded length); a node that
        runs for hours passes False and keeps only their number (`count`)."""
        self.keep = bool(keep)
        self.count = 0
        self.v_res = cfg["chambers.v_res_m3"]
        self.p_atm = cfg["gas.p_atm_pa"]
        self.gam = cfg["gas.cp_air_j_kg_k"] / cfg["gas.cv_air_j_kg_k"]
        self.v_buf = cfg["buffer.v_m3"]
        self.r_prop = cfg["gas.r_propane_j_kg_k"]
        self.t_amb = cfg["gas.t_amb_k"]
        self.lhv = cfg["gas.lhv_propane_j_kg"]
        self.cycles: list[dict] = []
        self._cur: dict | None = None
        self._inj_prev = False
        self._spark_prev = False
        self._armed = True  # no cycle started since the last spark
        self._last = None  # (t, p_res, p_buf, m_fuel_in) of the latest sample

    def e_adb(self, p: float) -> float:
        g = self.gam
        return p * self.v_res / (g - 1.0) * (1.0 - (self.p_atm / p) ** ((g - 1.0) / g))

    def e_iso(self, p: float) -> float:
        return p * self.v_res * math.log(p / self.p_atm)

    def feed(self, block: SampleBlock) -> list[dict]:
        """Process a block; returns the cycles completed in it."""
        done = []
        cmd = block.commands
        inj = (cmd[:, C["air_inj"]] > 0) | (cmd[:, C["fuel_inj"]] > 0)
        spark = cmd[:, C["spark"]] > 0
        starts = []
        inj_rise = spark_rise = _NONE
        if inj.any() or spark.any():    # (most periods have neither: skip the edge search)
            inj_rise = np.flatnonzero(inj & ~np.concatenate([[self._inj_prev], inj[:-1]]))
            spark_rise = np.flatnonzero(spark & ~np.concatenate([[self._spark_prev],
                                                                 spark[:-1]]))
        if inj_rise.size:
            edges = sorted([(int(i), 1) for i in inj_rise] + [(int(i), 0) for i in spark_rise])
            for i, is_inj in edges:
                if is_inj and self._armed:
                    starts.append(i)
                    self._armed = False
                elif not is_inj:
                    self._armed = True
        elif spark_rise.size:
            self._armed = True
        bounds = starts + [block.n]
        a = 0
        for b in bounds:
            if self._cur is not None and b > a:
                self._extend(block, a, b)
            if b < block.n:
                if self._cur is not None:
                    done.append(self._close(block, b))
                self._open(block, b)
            a = b
        self._inj_prev = bool(inj[-1])
        self._spark_prev = bool(spark[-1])
        m = block.measured[-1]
        self._last = (block.t_s[-1], m[SENSOR_INDEX["reservoir"]], m[SENSOR_INDEX["buffer"]],
                      block.true[-1, O["m_fuel_in_kg"]])
        return done

    def finish(self) -> list[dict]:
        """Close the cycle in progress at the end of the run."""
        if self._cur is None or self._last is None:
            return []
        t, p_res, p_buf, m_in = self._last
        c = self._finalise(p_res, p_buf, m_in)
        self._cur = None
        return [c]

    # internals ---------------------------------------------------------------------------
    def _open(self, block, i):
        m = block.measured[i]
        self._cur = dict(index=self.count, t_start_s=float(block.t_s[i]),
                         p_res_start_pa=float(m[SENSOR_INDEX["reservoir"]]),
                         p_buf_start_pa=float(m[SENSOR_INDEX["buffer"]]),
                         m_fuel_start=float(block.true[i, O["m_fuel_in_kg"]]),
                         peak_comb_pa=-math.inf, peak_comp_pa=-math.inf, refilled=False)

    def _extend(self, block, a, b):
        c = self._cur
        peak = block.measured[a:b, _PEAK_COLS].max(axis=0)
        c["peak_comb_pa"] = max(c["peak_comb_pa"], float(peak[0]))
        c["peak_comp_pa"] = max(c["peak_comp_pa"], float(peak[1]))
        if not c["refilled"] and block.commands[a:b, C["buf_valve"]].max() > 0:
            c["refilled"] = True

    def _close(self, block, i):
        m = block.measured[i]
        c = self._finalise(float(m[SENSOR_INDEX["reservoir"]]), float(m[SENSOR_INDEX["buffer"]]),
                           float(block.true[i, O["m_fuel_in_kg"]]))
        return c

    def _finalise(self, p_res_end, p_buf_end, m_fuel_end):
        c = self._cur
        if c["refilled"]:
            fuel, method = m_fuel_end - c["m_fuel_start"], "flow"
        else:
            fuel = (c["p_buf_start_pa"] - p_buf_end) * self.v_buf / (self.r_prop * self.t_amb)
            method = "eq13"
        e_fuel = fuel * self.lhv
        e_adb = self.e_adb(p_res_end) - self.e_adb(c["p_res_start_pa"])
        e_iso = self.e_iso(p_res_end) - self.e_iso(c["p_res_start_pa"])
        out = dict(index=c["index"], p_res_start_pa=c["p_res_start_pa"], p_res_end_pa=float(p_res_end),
                   fuel_kg=float(fuel), e_fuel_j=float(e_fuel), e_adb_j=float(e_adb),
                   e_iso_j=float(e_iso),
                   eff_adb=float(e_adb / e_fuel) if e_fuel > 0 else 0.0,
                   eff_iso=float(e_iso / e_fuel) if e_fuel > 0 else 0.0,
                   peak_comb_pa=c["peak_comb_pa"], peak_comp_pa=c["peak_comp_pa"],
                   t_start_s=c["t_start_s"], fuel_method=method)
        self.count += 1
        if self.keep:
            self.cycles.append(out)
        return out


def mean_cycle(cycles: list[dict]) -> dict:
    """The mean of every numeric cycle field; `index` holds the number of cycles averaged."""
    if not cycles:
        return {k: None for k in CYCLE_FIELDS}
    out = {k: float(np.mean([c[k] for c in cycles])) for k in CYCLE_FIELDS if k != "index"}
    out["index"] = len(cycles)
    return {k: out[k] for k in CYCLE_FIELDS}


__all__ = ["CycleTracker", "mean_cycle", "SAMPLE_DT_S"]
