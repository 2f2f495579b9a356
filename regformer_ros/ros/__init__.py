"""ROS 2: messages in and out, and the node.

``pointcloud2`` (PointCloud2 <-> numpy), ``msgconv`` (stamps, poses, covariances) and
``node_config`` (the node's parameters) work on rclpy and rosbags messages alike and import
no ROS library; ``node`` is the rclpy glue between ROS messages and the odometry.
"""
