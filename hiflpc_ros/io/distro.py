"""Which ROS 2 distribution this environment runs, read without importing rclpy.

`make setup` builds one venv per distribution (Jazzy, the default, in `.venv`; Kilted in
`.venv-kilted`); the ROS 2 wheels installed there say which it is: rclpy 7.x is Jazzy, 9.x
Kilted (the `ros-rclpy` distribution's version, from its metadata). Without those wheels (a
system ROS install, or none) `ROS_DISTRO` from the environment decides, then Jazzy.
"""
from __future__ import annotations

import os
from importlib import metadata

DISTROS = ("jazzy", "kilted")
DEFAULT = "jazzy"
RCLPY_MAJOR = {7: "jazzy", 9: "kilted"}   # rclpy's major version in each distribution


def ros_distro() -> str:
    """'jazzy' or 'kilted'."""
    try:
        major = int(metadata.version("ros-rclpy").split(".")[0])
    except (metadata.PackageNotFoundError, ValueError):
        major = None
    if major in RCLPY_MAJOR:
        return RCLPY_MAJOR[major]
    env = os.environ.get("ROS_DISTRO", "")
    return env if env in DISTROS else DEFAULT
