"""hiflpc_ros: ROS 2 emulator of the propane HIFLPC free-piston compressor.

The numerical core (:mod:`hiflpc_ros.core`) does not depend on ROS; the ROS 2
nodes live in :mod:`hiflpc_ros.nodes` and the command line in
:mod:`hiflpc_ros.cli`.
"""

__version__ = "0.1.0"
