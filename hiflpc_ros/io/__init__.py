"""ROS-free input and output: files (CSV, atomic writes), ROS message codecs, rosbag2 bags.

Layered above `hiflpc_ros.core` and below everything else: nothing here imports the lockstep,
the diagnosis, the nodes or the commands.
"""
