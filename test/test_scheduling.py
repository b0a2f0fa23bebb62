"""The host-level choices of the nodes: the realtime plant's loop at SCHED_FIFO
(nodes.common.ThreadScheduling), and each node's Fast DDS profile (nodes.dds_profile,
data/fastdds{2,3}_{node,recorder}.xml): reliable writers' heartbeat every 0.1 s, the
recorder's readers freeing what they took."""
import os
import subprocess
import sys
import threading

import pytest

from hiflpc_ros.nodes.common import ThreadScheduling
from hiflpc_ros.nodes import dds_profile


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


# --- the nodes' Fast DDS profiles ----------------------------------------------------------

def test_the_profile_is_chosen_unless_the_user_or_another_middleware_chose(monkeypatch):
    for major, var in ((2, "FASTRTPS_DEFAULT_PROFILES_FILE"), (3, "FASTDDS_DEFAULT_PROFILES_FILE")):
        monkeypatch.setattr(dds_profile, "fastdds_major", lambda env=None, m=major: m)
        for role in dds_profile.ROLES:
            env = {}
            xml = dds_profile.use_profile(role, env)
            assert xml == dds_profile.profile_path(role, major) and xml.is_file()
            # one variable only: Fast DDS 3 reads both, and the same file named twice is
            # loaded twice ("Error adding profile")
            expected = {var: str(xml)}
            if role == "recorder":
                expected["RMW_FASTRTPS_USE_QOS_FROM_XML"] = "1"
            assert env == expected, (major, role, env)
            text = xml.read_text()
            element = "heartbeatPeriod" if major == 2 else "heartbeat_period"
            ns = round(dds_profile.HEARTBEAT_PERIOD_S * 1e9)     # the files say 0.1 s
            assert ns == 100_000_000
            assert f"<{element}><sec>0</sec><nanosec>{ns}</nanosec></{element}>" in text
            assert ("<historyMemoryPolicy>DYNAMIC</historyMemoryPolicy>" in text) == (role == "recorder")
    for own in ({"FASTRTPS_DEFAULT_PROFILES_FILE": "/lab/profiles.xml"},
                {"FASTDDS_DEFAULT_PROFILES_FILE": "/lab/profiles.xml"},
                {"RMW_FASTRTPS_USE_QOS_FROM_XML": "0"},
                {"RMW_IMPLEMENTATION": "rmw_cyclonedds_cpp"}):
        for role in dds_profile.ROLES:
            env = dict(own)
            assert dds_profile.use_profile(role, env) is None
            assert env == own


def test_the_fast_dds_version_comes_from_the_installed_ros():
    from importlib import metadata
    installed = {n for n in ("ros-fastdds", "ros-fastrtps")
                 if _installed(metadata, n)}
    if installed:                       # the wheels: their package says
        assert dds_profile.fastdds_major({}) == (3 if "ros-fastdds" in installed else 2)
    else:                               # a sourced ROS 2: its distribution says
        assert dds_profile.fastdds_major({"ROS_DISTRO": "jazzy"}) == 2
        assert dds_profile.fastdds_major({"ROS_DISTRO": "kilted"}) == 3
        assert dds_profile.fastdds_major({}) is None
    with pytest.raises(ValueError):
        dds_profile.profile_path("plant", 2)


def _installed(metadata, name):
    try:
        metadata.version(name)
        return True
    except metadata.PackageNotFoundError:
        return False


_PARSE = """
import os, sys
role = sys.argv[1]
if role in ("node", "recorder"):
    from hiflpc_ros.nodes.dds_profile import use_profile
    assert use_profile(role) is not None
else:
    os.environ.update({"FASTRTPS_DEFAULT_PROFILES_FILE": role,
                       "FASTDDS_DEFAULT_PROFILES_FILE": role})
import rclpy
from std_msgs.msg import String
rclpy.init()
node = rclpy.create_node("profile_check")
node.create_subscription(String, "profile_check", lambda m: None, 10)
node.create_publisher(String, "profile_check", 10)
node.destroy_node()
rclpy.shutdown()
print("created")
"""


def _log_of_profile(arg, ros_env):
    """What Fast DDS says creating a subscription and a publisher with that profile (Jazzy's
    Fast DDS logs to stdout when it is not a terminal, Kilted's to stderr)."""
    env = {k: v for k, v in ros_env.items() if k not in dds_profile.PROFILE_ENV}
    r = subprocess.run([sys.executable, "-c", _PARSE, arg], env=env, capture_output=True,
                       text=True, timeout=60)
    assert "created" in r.stdout, r.stderr
    return r.stdout + r.stderr


def test_fast_dds_reads_the_shipped_profiles(ros_env, tmp_path):
    """The profiles are read by this distribution's Fast DDS and parse: a broken one is
    reported (so the check can see a file that is read), the shipped ones are not."""
    bad = tmp_path / "bad.xml"
    bad.write_text('<dds xmlns="http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles">'
                   '<profiles><data_reader profile_name="x" is_default_profile="true">'
                   "<historyMemoryPolicy>NO_SUCH_POLICY</historyMemoryPolicy>"
                   "</data_reader></profiles></dds>")
    assert "XMLPARSER" in _log_of_profile(str(bad), ros_env)
    for role in dds_profile.ROLES:
        log = _log_of_profile(role, ros_env)
        assert "XMLPARSER" not in log and "Error" not in log, (role, log)


# One reliable sample, published by a writer that then stays silent, must reach a reader that
# joined just before. The first DATA may go out before discovery completes, so the reader gets
# it from a heartbeat-driven repair; the writer sees it acknowledged after a heartbeat period.
_SUB = """
import sys, time
import rclpy
from std_msgs.msg import String
rclpy.init()
node = rclpy.create_node("ack_reader")
node.create_subscription(String, "ack_check", lambda m: None, 10)
print("ready", flush=True)
end = time.monotonic() + float(sys.argv[1])
while time.monotonic() < end:
    rclpy.spin_once(node, timeout_sec=0.05)
"""
_PUB = """
import sys, time
from hiflpc_ros.nodes.dds_profile import use_profile
if sys.argv[1] != "none":
    assert use_profile(sys.argv[1]) is not None
import rclpy
from std_msgs.msg import String
rclpy.init()
node = rclpy.create_node("ack_writer")
pub = node.create_publisher(String, "ack_check", 10)
end = time.monotonic() + 20
while pub.get_subscription_count() == 0 and time.monotonic() < end:
    time.sleep(0.001)
took = []
for i in range(3):
    t0 = time.monotonic()
    pub.publish(String(data="x"))
    pub.wait_for_all_acked(rclpy.duration.Duration(seconds=10))
    took.append(time.monotonic() - t0)
    time.sleep(0.2)
print("took", max(took), flush=True)
"""


def _ack_time(role, ros_env):
    env = {k: v for k, v in ros_env.items() if k not in dds_profile.PROFILE_ENV}
    sub = subprocess.Popen([sys.executable, "-c", _SUB, "40"], env=env, text=True,
                           stdout=subprocess.PIPE, stderr=subprocess.DEVNULL)
    try:
        assert sub.stdout.readline().strip() == "ready"
        r = subprocess.run([sys.executable, "-c", _PUB, role], env=env, capture_output=True,
                           text=True, timeout=60)
    finally:
        sub.kill()
        sub.wait()
    line = [x for x in r.stdout.splitlines() if x.startswith("took")]
    assert line, r.stdout + r.stderr
    return float(line[0].split()[1])


def test_a_paused_writer_has_its_last_sample_acknowledged_within_the_heartbeat(ros_env):
    """Without the profile, Fast DDS' 3 s heartbeat leaves a sample sent just after discovery
    unacknowledged for about 2.8 s (measured 2.80-3.01 s on Jazzy and Kilted); with either shipped
    profile it is acknowledged in 0.106-0.118 s. The bounds sit between the two."""
    without = _ack_time("none", ros_env)
    assert without > 1.0, without
    for role in dds_profile.ROLES:
        took = _ack_time(role, ros_env)
        assert took < 0.5, (role, took, without)
