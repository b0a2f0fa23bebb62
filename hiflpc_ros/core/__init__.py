"""ROS-free numerical core of hiflpc_ros: channels, config, model kernel, sensors, analysis."""
