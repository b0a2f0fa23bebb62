"""`hiflpc diagnose --emit-config FILE.yaml`: the accepted set handed back as config overrides.

Plant effects are their config keys; sensor effects the `sensors.*` keys of core/sensors.py
(gain, offset, lag, recess, offset jumps), composed with what the configuration already holds
(Effect.config_values). Each key is written as `{value, source}` (config.load_config reads the
value and ignores the source), the source saying that it was fitted, on which data, by which
effect, with its 1-sigma uncertainty (propagated from the fitted parameters). Keys the
configuration the diagnosis ran with already set away from the packaged default are written
too, so that the file alone gives the augmented model:

    hiflpc simulate --config FILE.yaml ...          the augmented model, without ROS
    plant --ros-args -p config_file:=FILE.yaml      the same on the graph
    hiflpc diagnose DATA --config FILE.yaml         on the same data: `none`
"""
from __future__ import annotations

import math

import yaml

from ..core.config import Config, ConfigError
from . import effects as fx


def _sigma_of_keys(eff, params: dict, sigma: dict, cfg: Config, sensor) -> dict:
    """Linear propagation: each parameter moved by its sigma, the change of every key."""
    base, _ = _values(eff, params, cfg, sensor)
    acc = {k: 0.0 for k in base}
    known = {k: True for k in base}
    for name, v in params.items():
        s = sigma.get(name)
        if s is None:
            for k in base:
                known[k] = False
            continue
        moved, _ = _values(eff, {**params, name: v + s}, cfg, sensor)
        for k in base:
            acc[k] += (moved[k] - base[k]) ** 2
    return {k: (math.sqrt(acc[k]) if known[k] else None) for k in base}


def _values(eff, params, cfg, sensor):
    got = eff.config_values(params, cfg, sensor) if eff.kind == "sensor" else \
        (eff.overrides(params, cfg), "")
    return got if got is not None else (None, "")


def emitted(result: dict, cfg: Config, data_name: str) -> tuple[dict, list[str]]:
    """({flat key: (value, source)}, notes) for the verdict of a diagnosis result."""
    v = result["verdict"]
    notes = []
    out: dict[str, tuple[float, str]] = {}
    defaults = {k: s.default for k, s in cfg.specs.items()}
    for k, val in cfg.items():
        if val != defaults[k]:
            out[k] = (val, "from the configuration the diagnosis ran with")
    cyc = result.get("cycles", {})
    n_used = len({c for f in cyc.get("folds", []) for c in f["fit"]})
    after = ("after the warm-up" if cyc.get("warm_up", [0]) else
             "from the first, after a model pre-roll cycle")
    where = (f"{data_name} ({n_used} cycles {after}, fitted on each of "
             f"{len(cyc.get('folds', []))} folds, values the fold mean)")
    for m in v.get("effects", []):
        eff = fx.get_effect(m["effect"])
        sensor = m.get("sensor")
        specs = {p.name: p for p in eff.param_specs(cfg, sensor)}
        params = {k: specs[k].clip(x) if k in specs else x for k, x in m["params"].items()}
        vals, note = _values(eff, params, cfg, sensor)
        if vals is None:
            notes.append(f"{m['label']}: no config key reproduces it (an effect of a plugin); "
                         f"not written")
            continue
        sig = _sigma_of_keys(eff, params, m.get("uncertainty") or {}, cfg, sensor)
        pdesc = ", ".join(f"{k} = {x:.6g}" + (f" +- {m['uncertainty'][k]:.2g}"
                                               if (m.get("uncertainty") or {}).get(k) else "")
                          for k, x in params.items())
        for key, val in vals.items():
            s = sig.get(key)
            src = (f"fitted by hiflpc diagnose: effect {m['label']} ({pdesc}; share "
                   f"{m['share']:.2f} of the held-out gap, confident: "
                   f"{'yes' if m['confident'] else 'no'}) on {where}; this key "
                   + (f"+- {s:.3g} (1 sigma)" if s is not None else "uncertainty unknown")
                   + (f"; {note}" if note else ""))
            out[key] = (float(val), src)
    return out, notes


def render(result: dict, cfg: Config, data_name: str) -> str:
    """The overrides file's text; ConfigError if a fitted value lies outside a key's range."""
    values, notes = emitted(result, cfg, data_name)
    cfg.with_values({k: v for k, (v, _) in values.items()})   # range-checked
    v = result["verdict"]
    labels = " + ".join(m["label"] for m in v.get("effects", [])) or v["effect"]
    head = [f"# hiflpc diagnose --emit-config: the model augmented with the accepted set",
            f"# data: {data_name}",
            f"# verdict: {labels}"
            + (f", held-out shrink {v['shrink']:.2f}" if v.get("effects") else ""),
            "# use: hiflpc simulate --config THIS.yaml | plant config_file:=THIS.yaml | "
            "hiflpc diagnose DATA --config THIS.yaml"]
    if not v.get("effects"):
        head.append(f"# no effect was accepted ({v['effect']}): no fitted key")
    head += [f"# note: {n}" for n in notes]
    tree: dict = {}
    for key, (val, src) in sorted(values.items()):
        sec, name = key.split(".", 1)
        tree.setdefault(sec, {})[name] = {"value": val, "source": src}
    body = yaml.safe_dump(tree, sort_keys=True, width=100) if tree else "{}\n"
    return "\n".join(head) + "\n" + body


__all__ = ["render", "emitted", "ConfigError"]
