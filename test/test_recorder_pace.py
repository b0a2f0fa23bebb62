"""A fast plant keeps within its lead of what its recorders have written
(hiflpc_ros.lockstep.recorders, the `recorded` message of io.codec)."""
import numpy as np
import pytest

from hiflpc_ros.core.protocol import MessageError
from hiflpc_ros.io import codec
from hiflpc_ros.lockstep.recorders import RecorderPace

LEAD = 2500        # 0.25 s, the plant's default recorder_lead_s


def test_recorded_round_trip_and_refusals():
    B = codec.rosbags_backend()
    assert codec.decode_recorded(codec.encode_recorded(B, 123456, 0xABCDEF)) == (123456, 0xABCDEF)
    assert codec.decode_recorded(codec.encode_recorded(B, -1, 7)) == (-1, 7)
    assert codec.recorded_topic("/rig/pressures") == "/rig/recorded"
    for samples, ident in ((-2, 7), (1.5, 7), (np.nan, 7), (10, 0), (10, 2.0 ** 49)):
        with pytest.raises(MessageError):
            codec.decode_recorded(codec.encode_recorded(B, samples, ident))
    wrong = codec.encode_sample_hold(B, 0, 100, None)
    with pytest.raises(MessageError, match="recorded"):
        codec.decode_recorded(wrong)


def test_no_recorder_never_holds():
    pace = RecorderPace(LEAD)
    assert pace.holds(10 ** 9, 0.0) == (False, [])


def test_holds_at_the_lead_and_lets_go_on_a_report():
    pace = RecorderPace(LEAD, timeout_s=2.0)
    assert "is recording" in pace.note(1, 1000, 0.0)
    assert pace.holds(1000 + LEAD - 1, 0.1) == (False, [])
    assert pace.holds(1000 + LEAD, 0.1) == (True, [])          # the lead reached: wait
    assert pace.held_since == 0.1 and pace.waits == 1
    assert pace.wait_s(0.1) == pytest.approx(1.9)              # until it is due to be let go
    assert pace.note(1, 1100, 0.2) is None
    assert pace.holds(1000 + LEAD, 0.2) == (False, [])         # it wrote on: go
    assert pace.held_since is None


def test_the_slowest_recorder_sets_the_pace():
    pace = RecorderPace(LEAD)
    pace.note(1, 50000, 0.0)
    pace.note(2, 10000, 0.0)
    assert pace.holds(10000 + LEAD, 0.0)[0]
    pace.note(2, 49000, 0.1)
    assert not pace.holds(10000 + LEAD, 0.1)[0]
    assert pace.recorders == 2


def test_a_silent_recorder_is_let_go_and_taken_back_when_it_reports():
    pace = RecorderPace(LEAD, timeout_s=2.0)
    pace.note(1, 0, 0.0)
    assert pace.holds(LEAD, 1.9) == (True, [])
    held, gone = pace.holds(LEAD, 2.0)
    assert not held and len(gone) == 1 and "no longer waited for" in gone[0]
    assert pace.recorders == 0
    assert pace.holds(10 * LEAD, 3.0) == (False, [])             # gone: the plant runs on
    assert "reports again" in pace.note(1, 5 * LEAD, 4.0)
    assert pace.holds(10 * LEAD, 4.0)[0]                         # and it is kept up with again


def test_a_stopped_recorder_is_forgotten_at_once_and_lead_zero_never_waits():
    pace = RecorderPace(LEAD)
    pace.note(1, 0, 0.0)
    assert "has stopped" in pace.note(1, -1, 0.1)
    assert pace.holds(10 * LEAD, 0.1) == (False, [])
    assert pace.note(9, -1, 0.1) is None                          # never heard: nothing to say
    off = RecorderPace(0)
    off.note(1, 0, 0.0)
    assert off.holds(10 ** 9, 100.0) == (False, [])


def test_a_hold_asks_for_its_status_once_as_it_reaches_warn_after():
    """The plant publishes /diagnostics at once when a hold reaches warn_after_s (its WARN),
    so that a hold shorter than the 1 s status period is seen; the plant's loop wakes for it."""
    pace = RecorderPace(LEAD, timeout_s=1.0, warn_after_s=0.5)
    pace.note(1, 0, 0.0)
    assert pace.holds(LEAD, 0.2) == (True, [])
    assert pace.wait_s(0.2) == pytest.approx(0.5)       # wake at 0.7 s for the status
    assert not pace.warn_due(0.69)
    assert pace.warn_due(0.7)
    assert not pace.warn_due(0.8)                       # once per hold
    assert pace.wait_s(0.8) == pytest.approx(0.2)       # then until the let-go is due
    pace.note(1, 100, 0.9)
    assert pace.holds(LEAD, 0.9) == (False, [])
    assert pace.holds(LEAD + 100, 1.0) == (True, [])    # a new hold asks again
    assert not pace.warn_due(1.4) and pace.warn_due(1.5)
    assert not RecorderPace(LEAD).warn_due(10.0)        # no warn_after_s: never


def test_a_recorder_that_reports_again_but_writes_nothing_is_named_as_deaf():
    """Taken back after a let-go, a recorder that writes nothing more before it is let go
    again receives nothing the plant publishes: the let-go says so. One that writes on is
    not named, however often it is let go."""
    pace = RecorderPace(LEAD, timeout_s=1.0)
    pace.note(1, 0, 0.0)
    _, gone = pace.holds(LEAD, 1.0)
    assert len(gone) == 1 and "receive nothing" not in gone[0]
    pace.note(1, 0, 1.5)                                   # reports again, as far as before
    _, gone = pace.holds(LEAD, 2.5)
    assert len(gone) == 1 and "seems to receive nothing the plant publishes" in gone[0]
    pace.note(1, 100, 3.0)                                 # reports again, and writes on
    pace.note(1, 200, 3.1)
    _, gone = pace.holds(LEAD + 200, 4.2)
    assert len(gone) == 1 and "receive nothing" not in gone[0]
