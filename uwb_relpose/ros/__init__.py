"""The ROS 2 nodes and their glue: the only layer that imports rclpy."""
