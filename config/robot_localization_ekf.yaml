# robot_localization ekf_node fusing regformer_ros's odometry by its TWIST (velocities).
#
#   ros2 run regformer_ros registration_node --ros-args -p publish_tf:=false -r points:=/velodyne_points
#   ros2 run robot_localization ekf_node --ros-args --params-file config/robot_localization_ekf.yaml
#
# Why the twist: the odometry pose drifts (its covariance grows with distance); fusing it as an
# absolute pose would let that drift fight other absolute sources (GNSS, a map). The twist
# (log(T_rel) / dt in base_link, covariance the step's / dt^2) is a fresh measurement per scan.
# regformer/odometry carries verified scans only: predictions during an outage are on
# regformer/odometry_predicted (on_reject:=separate, the default), which the filter must not
# take. The EKF publishes odom -> base_link, so the node's own TF is off (publish_tf:=false).
# Add your IMU / wheel odometry as imu0 / odom1 below.
ekf_filter_node:
  ros__parameters:
    frequency: 30.0
    sensor_timeout: 0.3          # 3 scans at 10 Hz without a verified scan: predict alone
    two_d_mode: false            # true for a ground robot on flat floors
    publish_tf: true
    map_frame: map
    odom_frame: odom             # = the node's odom_frame
    base_link_frame: base_link   # = the node's base_frame
    world_frame: odom

    odom0: regformer/odometry
    #              x      y      z      roll   pitch  yaw
    odom0_config: [false, false, false, false, false, false,
    #              vx     vy     vz     vroll  vpitch vyaw
                   true,  true,  true,  true,  true,  true,
    #              ax     ay     az
                   false, false, false]
    odom0_queue_size: 10
    odom0_differential: false
    odom0_relative: false
    # The alternative for a single odometry source: fuse the pose differentially
    # (odom0_config's first six true, odom0_differential: true): robot_localization then
    # differentiates consecutive poses with their covariances, equivalent to the twist here.
