"""ROS 2 nodes of hiflpc_ros: plant, controller and recorder (rclpy)."""
