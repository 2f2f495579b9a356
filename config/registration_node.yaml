# registration_node parameters: every parameter with its default.
# Use: ros2 run regformer_ros registration_node --ros-args --params-file <this file>
# '/**' applies to the node under any name or namespace.
# Generated from regformer_ros/ros/node_config.py PARAMETERS by scripts/write_node_config.py.
/**:
  ros__parameters:
    # weight file path; 'default' = the shipped weights (an untrained network with a warning
    # if that file is missing); 'untrained' = a seeded untrained network (tests, benchmarks)
    weights: "default"
    # torch device: cpu, cuda, cuda:N or auto
    device: "cpu"
    # the LiDAR: auto = detect it from the first clouds (ring field, organised rows, scan-line
    # order or elevation histogram; logged), weights = the geometry stored with the weights,
    # or a preset: vlp16, vlp32c, hdl32e, hdl64e (kitti), os0-64, os0-128, os1-64, os1-128,
    # os2-64, os2-128, pandar64, pandar128, pandarxt32, nuscenes, ouster64
    sensor: "auto"
    # channels; 0 = from the preset or detection
    sensor_rows: 0
    # elevation of the top and bottom channel, degrees; [0, 0] = from the preset or detection
    sensor_fov: [0.0, 0.0]
    # firings per revolution; 0 = from the preset or detection
    sensor_columns: 0
    # scans with fewer finite, non-zero points are skipped
    min_points: 100
    # the network lane pairs each scan with the scan this many verified scans before it (10 =
    # the paper's protocol; the first scans pair with the first scan); odometry is tracked on
    # every scan whatever the gap
    gap: 1
    # header.frame_id of odometry, path and TF (REP-105)
    odom_frame: "odom"
    # child_frame_id of odometry and TF; '' = report the LiDAR frame itself (extrinsic must
    # then be identity)
    base_frame: "base_link"
    # frame id of the clouds; '' = take each cloud's header.frame_id (a change is rejected);
    # set = override whatever the header says
    lidar_frame: ""
    # LiDAR origin in the base frame, x y z metres
    extrinsic_translation: [0.0, 0.0, 0.0]
    # LiDAR orientation in the base frame: 3 values roll pitch yaw (rad) or 4 values
    # quaternion x y z w
    extrinsic_rotation: [0.0, 0.0, 0.0]
    # where tf2_ros is installed, look the LiDAR mount up in TF (base_frame <- the clouds'
    # frame, e.g. from a robot_state_publisher's /tf_static) before the first scan, and use it
    # instead of extrinsic_*; without tf2_ros, or when TF has none within tf_timeout, the
    # parameters stay (logged)
    extrinsic_from_tf: true
    # seconds to wait for the LiDAR mount in TF at the first scan (with no extrinsic_* the
    # node then runs on the identity mount, WARNs and keeps looking; a late mount restarts the
    # odometry in the base frame)
    tf_timeout: 2.0
    # how the network runs: auto = the compiled network (AOTInductor) if `regformer compile`
    # built one for these weights, sensor and device, else eager PyTorch; aoti = build it at
    # start if missing (about 4 minutes on a fresh 2-core machine, once); eager = plain
    # PyTorch
    backend: "auto"
    # cache folder of compiled networks; '' = $REGFORMER_CACHE or ~/.cache/regformer_ros
    compiled_dir: ""
    # gicp: the network proposes, GICP refines and verifies each gap pair; none: publish the
    # network's estimate unverified (the network then registers every scan for the odometry
    # too, in the tracking lane)
    refine: "gicp"
    # the network lane (RegFormer + GICP on the gap pairs): realtime = in its own process
    # beside the tracking lane, on the newest gap pair whenever it is free (odometry never
    # waits for it); every_pair = every gap pair, in order, before the next scan
    # (deterministic; the odometry waits); off = tracking alone, no relative poses
    network: "realtime"
    # niceness added to the network lane's process (realtime): when the CPU is short, tracking
    # keeps its rate and the lane's share falls
    network_nice: 10
    # seconds: with network realtime, gap pairs are withheld from the network lane for this
    # long after the tracking lane fell behind (a scan dropped, or one that waited over half a
    # period), so that the lane's process leaves the CPU to tracking; 0 = never (the default:
    # 1 s cost half the network poses for no measured gain in odometry,
    # docs/pipeline/lanes.md)
    network_backoff: 0.0
    # with network realtime: the share of the time the network lane may work, in (0, 1]: after
    # a pair that took t it waits t (1 / duty - 1) before the next (1 = at once); 0 = auto:
    # 0.5 on a CPU (the lane's process shares the cores with tracking: at full duty it cost
    # tracking 3-8 of 50 real scans against 2-3 at 0.5, docs/pipeline/lanes.md), 1 on a GPU
    network_duty: 0.0
    # CPUs the network lane's process (realtime) may run on: [] = any; negative numbers count
    # from the last (-1: the last CPU)
    network_cpus: [-1.0]
    # the driving direction in the LiDAR frame, which the network's input is turned by (its
    # weights learnt a forward-looking LiDAR): auto measures it from straight verified motion
    # (decided after 2 m, revised while the evidence changes, measured again after a reset; a
    # LiDAR within 20 deg of forward is left as it is; 0 when the mount is known from TF or
    # extrinsic_*); off; or degrees about z, e.g. 124
    heading: "auto"
    # how the tracking lane registers each scan: local_map = against a local map of recent
    # verified scans (VGICP, 1 m voxels); pairs = against the previous verified scan (GICP
    # coarse to fine)
    odometry_mode: "local_map"
    # GICP fine-stage voxel size, metres
    fine_voxel: 0.4
    # GICP uses points within this horizontal range, metres
    refine_max_range: 80.0
    # small_gicp threads of the network lane's pair GICP
    refine_threads: 1
    # small_gicp threads of the tracking lane (preprocessing, map alignment, verification)
    tracking_threads: 1
    # verification: reject a pair when fewer of the source's structure points (walls, poles:
    # not ground) lie within inlier_distance of the target
    min_structure_inliers: 0.35
    # verification inlier distance, metres
    inlier_distance: 0.3
    # verification: on sparse sensors the inlier distance of a point grows to this share of
    # the target scan's channel gap at its range (range x the measured elevation step between
    # channels; a VLP-16 at 35 m: 0.6 m); 0 = inlier_distance everywhere
    inlier_ring_share: 0.5
    # covariance: the roll and pitch sigma of a pair is at least this share of the scans'
    # measured channel spacing (sparse sensors: a VLP-16 0.1 deg); 0 = the Hessian's own
    tilt_floor_share: 0.05
    # verification: reject a degenerate pair whose translation sigma exceeds this, metres
    max_sigma_m: 0.5
    # verification: reject a degenerate pair whose rotation sigma exceeds this, degrees
    max_sigma_deg: 2.0
    # odometry of a scan tracking could not verify (the constant-velocity prediction, its
    # covariance >= 100x the last one and growing with the time since the last verified scan):
    # separate = on regformer/odometry_predicted only, so that regformer/odometry carries
    # measurements alone (what a fusion filter takes); inflate = on regformer/odometry too;
    # skip = nowhere
    on_reject: "separate"
    # seconds: once no scan has verified for longer, odometry is not published at all
    # (whatever on_reject says) and the diagnostics report ERROR, until a scan verifies again
    max_outage: 1.0
    # verification: reject a pair when more than this fraction of the source's structure lies
    # where the target scan saw through (free space; 1 = off)
    max_free_space: 0.075
    # verification: the free-space fraction leaves out this many of its 36 azimuth sectors (10
    # deg), those with the most points in free space (traffic that moved between the scans); 0
    # = all
    free_space_trim_sectors: 3
    # verification: where the weakest direction is weakly constrained, reject a pair whose
    # pose, slid 0.75-5 m along it, scores more than this higher (ambiguous, as in a street
    # canyon; 1 = off)
    max_slide_gain: 0.035
    # verification: reject a degenerate pair when a smaller share of the inlier surface faces
    # the weakest direction (a corridor: 0.0007)
    min_constraint_share: 0.03
    # verification: the 20 m^2 degeneracy area bound is waived where at least this share of
    # the inlier surface faces the weakest direction (sparse sensors sample less area)
    area_waiver_share: 0.08
    # floor of the odometry pose covariance diagonal (x y z rotX rotY rotZ); the covariance
    # itself accumulates the pairs'
    pose_covariance_diagonal: [1.0e-06, 1.0e-06, 1.0e-06, 1.0e-08, 1.0e-08, 1.0e-08]
    # floor of the odometry twist covariance diagonal
    twist_covariance_diagonal: [0.0001, 0.0001, 0.0001, 1.0e-06, 1.0e-06, 1.0e-06]
    # relative pose covariance diagonal where the registration gives none (refine none)
    relative_covariance_diagonal: [0.0025, 0.0025, 0.0025, 2.5e-05, 2.5e-05, 2.5e-05]
    # floor of the relative pose covariance diagonal (GICP's Hessian covariance can be
    # optimistic)
    relative_covariance_floor: [0.0001, 0.0001, 0.0001, 1.0e-06, 1.0e-06, 1.0e-06]
    # a cloud stamped more than time_jump_threshold s BEFORE the last one (a bag that loops or
    # restarts): reset = reset the odometry and start over from it; reject = skip it (and
    # every cloud until the stamps pass the last one again)
    on_time_jump: "reset"
    # seconds: a smaller backward step or a duplicate stamp is always skipped
    time_jump_threshold: 1.0
    # a cloud whose frame id differs from the stream's: reject = skip it until the reset
    # service is called; reset = reset the odometry and start over in the new frame
    on_frame_change: "reject"
    # motion-compensate clouds that carry per-point times (Velodyne time, Ouster t, Hesai
    # timestamp, Livox offset_time) with the last motion, to mid-sweep, before registration;
    # clouds without times are untouched
    deskew: true
    # 1: deskew with the predicted velocity only; 2: again with the scan's own tracked motion,
    # aligned once more (a second GICP preprocessing per scan; for rolling-shutter scans at
    # speed)
    deskew_passes: 1
    # seconds: after a larger gap in the stream the constant-velocity prediction is not used
    # (the motion since is unknown): tracking starts from the last pose, and a network pair
    # re-anchors it if that fails
    max_prior_gap: 1.0
    # broadcast odom -> base on /tf (needs tf2_ros; off with a log line where it is not
    # installed)
    publish_tf: true
    # input QoS: best_effort (sensor data) or reliable (bag replays of big clouds)
    qos_reliability: "best_effort"
    # input QoS history depth
    qos_depth: 5
    # scans waiting for the tracking lane; when full the oldest is dropped (latest wins)
    queue_size: 1
    # poses kept in regformer/path (oldest trimmed)
    path_max_poses: 5000
    # publish regformer/path at most once per this many seconds of scan time (a long Path
    # costs ms to send); 0 = after every scan
    path_interval: 1.0
    # seconds between latency/drop log lines and diagnostics (wall clock; 0 = off)
    stats_interval: 5.0
    # seconds between repeated warnings of one kind
    warn_throttle: 2.0
    # torch intra-op threads of the network lane; 0 = torch's default
    torch_threads: 1
    # use_sim_time (standard ROS parameter): true when replaying a bag with --clock
    use_sim_time: false
