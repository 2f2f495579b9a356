"""Data: KITTI reader, synthetic LiDAR, rosbag2 reading and writing."""
