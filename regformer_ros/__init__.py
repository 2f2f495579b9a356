"""regformer_ros: RegFormer LiDAR registration and odometry for ROS 2.

The registration core (``model``, ``registrar``, ``odometry``, ``data``, ``metrics``)
imports without rclpy; only ``node`` and the replay tool need ROS.
"""
__version__ = "0.1.0"
