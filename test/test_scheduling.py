"""The host-level choices of the nodes: the realtime plant's loop at SCHED_FIFO
(nodes.common.ThreadScheduling), and the recorder's Fast DDS profile whose readers free what
they took (nodes.recorder.use_freeing_history, data/fastdds_recorder.xml)."""
import os
import subprocess
import sys
import threading

import pytest

from hiflpc_ros.nodes.common import ThreadScheduling
from hiflpc_ros.nodes import recorder


def _in_thread(fn):
    """fn() in a thread of its own (the scheduling policy is per thread); its result."""
    out = {}

    def run():
        try:
            out["value"] = fn()
        except BaseException as exc:  # noqa: BLE001 - handed to the caller
            out["error"] = exc
    t = threading.Thread(target=run)
    t.start()
    t.join()
    if "error" in out:
        raise out["error"]
    return out["value"]


def fifo_allowed() -> bool:
    """Whether this host lets a thread of this process take SCHED_FIFO."""
    def probe():
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(1))
        except OSError:
            return False
        os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
        return True
    return hasattr(os, "sched_setscheduler") and _in_thread(probe)


@pytest.mark.skipif(not fifo_allowed(), reason="this host refuses SCHED_FIFO")
def test_realtime_loop_runs_fifo_and_fast_mode_does_not():
    def run():
        s = ThreadScheduling(50)
        seen = []
        assert s.apply(True) is None
        seen.append((os.sched_getscheduler(0), os.sched_getparam(0).sched_priority, s.state))
        s.apply(False)                       # a switch to fast mode at run time
        seen.append((os.sched_getscheduler(0), os.sched_getparam(0).sched_priority, s.state))
        s.apply(True)
        seen.append((os.sched_getscheduler(0), os.sched_getparam(0).sched_priority, s.state))
        return seen
    rt, fast, rt2 = _in_thread(run)
    assert rt == (os.SCHED_FIFO, 50, "SCHED_FIFO 50")
    assert fast[:2] == (os.SCHED_OTHER, 0) and "SCHED_OTHER" in fast[2]
    assert rt2[:2] == (os.SCHED_FIFO, 50)
    # only the caller's thread changed
    assert os.sched_getscheduler(0) == os.SCHED_OTHER


def test_priority_zero_leaves_the_thread_alone():
    def run():
        s = ThreadScheduling(0)
        return s.apply(True), os.sched_getscheduler(0), s.state
    warning, policy, state = _in_thread(run)
    assert warning is None and policy == os.SCHED_OTHER and "SCHED_OTHER" in state


def test_refused_fifo_warns_once_and_says_why(monkeypatch):
    calls = []

    def refuse(*a):
        calls.append(a)
        raise PermissionError(1, "Operation not permitted")
    monkeypatch.setattr(os, "sched_setscheduler", refuse)
    s = ThreadScheduling(50)
    first = s.apply(True)
    assert first and "SCHED_FIFO priority 50" in first and "CAP_SYS_NICE" in first
    assert "refused: Operation not permitted" in s.state
    assert s.apply(True) is None and len(calls) == 2        # tried again, warned once


# --- the recorder's Fast DDS profile --------------------------------------------------------

def test_freeing_history_is_chosen_unless_the_user_chose():
    env = {}
    assert recorder.use_freeing_history(env)
    xml = env["FASTRTPS_DEFAULT_PROFILES_FILE"]
    assert env["FASTDDS_DEFAULT_PROFILES_FILE"] == xml and os.path.isfile(xml)
    assert env["RMW_FASTRTPS_USE_QOS_FROM_XML"] == "1"
    assert "<historyMemoryPolicy>DYNAMIC</historyMemoryPolicy>" in open(xml).read()
    for own in ({"FASTRTPS_DEFAULT_PROFILES_FILE": "/lab/profiles.xml"},
                {"FASTDDS_DEFAULT_PROFILES_FILE": "/lab/profiles.xml"},
                {"RMW_FASTRTPS_USE_QOS_FROM_XML": "0"},
                {"RMW_IMPLEMENTATION": "rmw_cyclonedds_cpp"}):
        env = dict(own)
        assert not recorder.use_freeing_history(env)
        assert env == own


_PARSE = """
import os, sys
env = {}
if sys.argv[1] == "shipped":
    from hiflpc_ros.nodes.recorder import use_freeing_history
    assert use_freeing_history(env)
else:
    env = {"FASTRTPS_DEFAULT_PROFILES_FILE": sys.argv[1],
           "FASTDDS_DEFAULT_PROFILES_FILE": sys.argv[1], "RMW_FASTRTPS_USE_QOS_FROM_XML": "1"}
os.environ.update(env)
import rclpy
from std_msgs.msg import String
rclpy.init()
node = rclpy.create_node("profile_check")
node.create_subscription(String, "profile_check", lambda m: None, 10)
node.destroy_node()
rclpy.shutdown()
print("created")
"""


def _log_of_profile(arg, ros_env):
    """What Fast DDS says creating a subscription with that profile (Jazzy's Fast DDS logs
    to stdout when it is not a terminal, Kilted's to stderr)."""
    r = subprocess.run([sys.executable, "-c", _PARSE, arg], env=ros_env, capture_output=True,
                       text=True, timeout=60)
    assert "created" in r.stdout, r.stderr
    return r.stdout + r.stderr


def test_fast_dds_reads_the_shipped_profile(ros_env, tmp_path):
    """The profile is read by this distribution's Fast DDS and parses: a broken one is
    reported (so the check can see a file that is read), the shipped one is not."""
    bad = tmp_path / "bad.xml"
    bad.write_text('<dds xmlns="http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles">'
                   '<profiles><data_reader profile_name="x" is_default_profile="true">'
                   "<historyMemoryPolicy>NO_SUCH_POLICY</historyMemoryPolicy>"
                   "</data_reader></profiles></dds>")
    assert "XMLPARSER" in _log_of_profile(str(bad), ros_env)
    assert "XMLPARSER" not in _log_of_profile("shipped", ros_env)
