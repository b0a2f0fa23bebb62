"""The Fast DDS profile each hiflpc node starts with (before rclpy.init), unless the user runs
another middleware or names a Fast DDS profile file of their own.

Two things the middleware's defaults get wrong for this graph:
- A reliable writer sends its periodic heartbeat every 3 s (Fast DDS' default). A reader learns
  of a sample it missed (a full shared-memory port or socket buffer on a busy host) from the
  writer's next heartbeat; while the writer keeps publishing, heartbeats ride on its data and
  the repair takes milliseconds, but a writer that has stopped (a fast plant held at its lead
  by the recorder, a recorder with nothing more to report) announces its last samples only
  with the periodic one. The lockstep then waits up to 3 s for a sample that is on its way:
  longer than `recorder_timeout_s` (2 s), so the plant let a recorder go that was only waiting
  for a repair (once an hour in the soak, bench_soak). Every node's writers here send it every
  HEARTBEAT_PERIOD_S instead.
- The recorder's readers free a sample once it is taken (historyMemoryPolicy DYNAMIC), so that
  a backlog it drains does not leave the largest backlog's memory held for the rest of the
  recording, as rmw_fastrtps' default (PREALLOCATED_WITH_REALLOC) does. That needs
  RMW_FASTRTPS_USE_QOS_FROM_XML=1, so the recorder's profile names its writers' policy too;
  the other nodes keep rmw_fastrtps' own choices (the flag unset) and take only the heartbeat.

Fast DDS 2 (Jazzy) spells the element `heartbeatPeriod` and reads FASTRTPS_DEFAULT_PROFILES_FILE;
Fast DDS 3 (Kilted) spells it `heartbeat_period` and reads FASTDDS_DEFAULT_PROFILES_FILE (each
refuses the other's spelling), hence one file per major version in hiflpc_ros/data.
"""
from __future__ import annotations

import os
from pathlib import Path

HEARTBEAT_PERIOD_S = 0.1
ROLES = ("node", "recorder")
PROFILE_ENV = ("FASTDDS_DEFAULT_PROFILES_FILE", "FASTRTPS_DEFAULT_PROFILES_FILE",
               "RMW_FASTRTPS_USE_QOS_FROM_XML")
_DATA = Path(__file__).resolve().parent.parent / "data"
# the ROS 2 distributions whose Fast DDS is of major version 2 (the rest: 3)
_FASTDDS2_DISTROS = ("humble", "iron", "jazzy")


def fastdds_major(env=os.environ) -> int | None:
    """2 or 3: the Fast DDS this Python's ROS 2 loads (the wheels' package name; else the
    sourced distribution's ROS_DISTRO); None if neither says."""
    from importlib import metadata
    for name, major in (("ros-fastdds", 3), ("ros-fastrtps", 2)):
        try:
            metadata.version(name)
            return major
        except metadata.PackageNotFoundError:
            pass
    distro = env.get("ROS_DISTRO", "").lower()
    if not distro:
        return None
    return 2 if distro in _FASTDDS2_DISTROS else 3


def profile_path(role: str, major: int) -> Path:
    if role not in ROLES or major not in (2, 3):
        raise ValueError(f"no Fast DDS profile for role {role!r}, Fast DDS {major}")
    return _DATA / f"fastdds{major}_{role}.xml"


def use_profile(role: str, env=os.environ) -> Path | None:
    """Name this node's profile in `env` (before rclpy.init); the path, or None where it is
    not ours to choose (another RMW, the user's own profile file) or the Fast DDS version is
    unknown."""
    rmw = env.get("RMW_IMPLEMENTATION", "rmw_fastrtps_cpp")
    if rmw != "rmw_fastrtps_cpp" or any(env.get(k) for k in PROFILE_ENV):
        return None
    major = fastdds_major(env)
    if major is None:
        return None
    xml = profile_path(role, major)
    if not xml.is_file():
        return None
    env["FASTRTPS_DEFAULT_PROFILES_FILE" if major == 2 else "FASTDDS_DEFAULT_PROFILES_FILE"] = str(xml)
    if role == "recorder":
        env["RMW_FASTRTPS_USE_QOS_FROM_XML"] = "1"
    return xml
