"""Realtime pacing (lockstep.pacer) on a fake clock: no graph, no real time."""
import pytest

from hiflpc_ros.lockstep.pacer import Pacer


class Clock:
    def __init__(self, t=100.0):
        self.t = t

    def __call__(self):
        return self.t


def test_fast_publishes_everything_at_once():
    c = Clock()
    p = Pacer("fast", 100, clock=c)
    for k in (100, 200, 300):
        p.push(k, k)
    assert p.pop_due() == [100, 200, 300]
    assert p.may_integrate(10**6) and p.wait_s(0) is None and p.late_s(500) == 0.0


def test_realtime_publishes_each_item_when_its_sample_is_due():
    c = Clock()
    p = Pacer("realtime", 100, clock=c, wall_ns=lambda: 0)
    p.push(100, "a")
    assert p.pop_due() == ["a"]       # not anchored yet: nothing waits
    p.anchor_at(0)                    # sample 0 due now (t = 100 s)
    p.push(100, "b")
    p.push(200, "c")
    assert p.pop_due() == []
    assert p.wait_s(None) == pytest.approx(0.01)
    c.t += 0.0099
    assert p.pop_due() == [] and p.due_soon(0.002)
    c.t += 0.0001
    assert p.pop_due() == ["b"]
    c.t += 0.05                       # late: both the due item and the lateness show
    assert p.pop_due() == ["c"] and p.late_s(200) == pytest.approx(0.04)


def test_integration_leads_wall_time_by_at_most_the_lead():
    c = Clock()
    p = Pacer("realtime", 100, lead_periods=1.5, clock=c, wall_ns=lambda: 0)
    p.anchor_at(0)
    assert p.may_integrate(149)       # due in 14.9 ms < 1.5 periods of 10 ms
    assert not p.may_integrate(151)
    p.push(100, "x")                  # the next wake-up: integration time of period 400
    assert p.wait_s(400) == pytest.approx(0.01)
    assert p.wait_s(200) == pytest.approx(0.005)


def test_a_lagging_plant_catches_up_without_skipping():
    """After a stall (the controller answered late) every queued item comes out, in order,
    at once; the lateness then falls back to zero as wall time is caught up."""
    c = Clock()
    p = Pacer("realtime", 100, clock=c, wall_ns=lambda: 0)
    p.anchor_at(0)
    c.t += 0.5                        # stalled half a second
    for k in range(100, 5200, 100):
        p.push(k, k)
    out = p.pop_due()
    assert out == list(range(100, 5001, 100))   # everything due by 0.5 s, nothing skipped
    assert [k for k, _ in p.queue] == [5100]    # the rest waits for its time
    assert p.late_s(5000) == pytest.approx(0.0)
    c.t += 0.01
    assert p.pop_due() == [5100]


def test_switching_mode_reanchors():
    c = Clock()
    p = Pacer("fast", 100, clock=c, wall_ns=lambda: 10**18)
    p.set_mode("realtime", k_now=5000)
    assert p.paced and p.due(5000) == pytest.approx(c.t)
    assert p.anchor_unix_ns == 10**18 - int(0.5e9)
    p.set_mode("fast")
    assert not p.paced
    with pytest.raises(ValueError, match="mode"):
        p.set_mode("sideways")
