"""The false-alarm rate of the diagnosis on null runs (diagnosis.null_rate): a null run has no
significant cell, a run with an effect does, and the rate does not depend on the workers."""
from hiflpc_ros.diagnosis.null_rate import null_alarm, null_rate, upper_bound


def test_a_null_run_is_quiet_and_an_effect_is_not():
    quiet = null_alarm({"seed": 4242, "cycles": 8})
    assert quiet["significant_cells"] == [] and quiet["z_max"] < 2.5
    leak = null_alarm({"seed": 4242, "cycles": 8, "members": [
        {"effect": "reservoir_leak", "sensor": None, "params": {"area_m2": 8e-8}}]})
    assert leak["significant_cells"] and leak["z_max"] > 2.5
    from hiflpc_ros.diagnosis.harness import DAQ_FORMS
    daq = null_alarm({"seed": 5, "cycles": 16, "form": dict(DAQ_FORMS[5])})   # 5 kHz, inferred
    assert daq["significant_cells"] == [] and 0 < daq["z_max"] < 2.5


def test_rate_and_bound_do_not_depend_on_the_workers():
    a = null_rate(3, seed=7, cycles=8, workers=0)
    b = null_rate(3, seed=7, cycles=8, workers=2, progress=False)
    assert a == b and a["runs"] == 3 and a["alarms"] == 0
    assert abs(upper_bound(0, 120) - 0.0247) < 5e-4        # 1 - 0.05 ** (1 / 120)
    assert upper_bound(3, 3) == 1.0
