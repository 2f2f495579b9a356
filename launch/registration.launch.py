"""Launch registration_node with the package's parameter file (ROS 2 installs with launch_ros).

    ros2 launch regformer_ros registration.launch.py
    ros2 launch regformer_ros registration.launch.py points:=/velodyne_points use_sim_time:=true
    ros2 launch regformer_ros registration.launch.py namespace:=car1 rviz:=true

Arguments:
    params_file   parameter file (default: share/regformer_ros/config/registration_node.yaml)
    namespace     node namespace (topics are relative: <ns>/points, <ns>/regformer/...)
    points        the PointCloud2 topic to register (remaps the node's 'points')
    use_sim_time  true when replaying a bag with /clock (regformer replay BAG --clock)
    rviz          true to start RViz2 with config/regformer.rviz
    sensor        the LiDAR (auto = detect it, or a preset: vlp16, os1-128, pandar128, ...;
                  '' = what params_file says)
    namespaced_tf true: the node's /tf and /tf_static become <namespace>/tf, <namespace>/tf_static
                  (multi-robot setups that keep one TF tree per robot)
    dds_profile   Fast DDS profile of the node (default: share/regformer_ros/config/
                  fastdds_large_data.xml: shared memory, clouds travel whole instead of in
                  64 KB fragments; '' = Fast DDS's defaults, which a node on another machine
                  needs). Give the LiDAR driver the same FASTRTPS_DEFAULT_PROFILES_FILE.

The node runs with OMP_WAIT_POLICY=PASSIVE (OpenMP threads sleep instead of spinning when a
parallel region ends; the node sets it itself too): docs/speed/README.md, "On real scans, inside
the node".
"""
import os

from ament_index_python.packages import get_package_share_directory
from launch import LaunchDescription
from launch.actions import DeclareLaunchArgument, OpaqueFunction
from launch.conditions import IfCondition
from launch.substitutions import LaunchConfiguration
from launch_ros.actions import Node
from launch_ros.parameter_descriptions import ParameterValue


def _node(context, share):
    """The registration node, with the launch arguments resolved."""
    use_sim_time = LaunchConfiguration("use_sim_time").perform(context).lower() == "true"
    overrides = {"use_sim_time": use_sim_time}
    sensor = LaunchConfiguration("sensor").perform(context)
    if sensor:
        overrides["sensor"] = sensor
    remaps = [("points", LaunchConfiguration("points"))]
    if LaunchConfiguration("namespaced_tf").perform(context).lower() == "true":
        remaps += [("/tf", "tf"), ("/tf_static", "tf_static")]
    return [Node(
        package="regformer_ros",
        executable="registration_node",
        name="registration_node",
        namespace=LaunchConfiguration("namespace"),
        parameters=[LaunchConfiguration("params_file"), overrides],
        remappings=remaps,
        additional_env={"FASTRTPS_DEFAULT_PROFILES_FILE": LaunchConfiguration("dds_profile"),
                        "OMP_WAIT_POLICY": "PASSIVE"},
        output="screen",
        emulate_tty=True,
    )]


def generate_launch_description():
    share = get_package_share_directory("regformer_ros")
    use_sim_time = ParameterValue(LaunchConfiguration("use_sim_time"), value_type=bool)
    return LaunchDescription([
        DeclareLaunchArgument(
            "params_file", default_value=os.path.join(share, "config", "registration_node.yaml"),
            description="registration_node parameter file"),
        DeclareLaunchArgument("namespace", default_value="", description="node namespace"),
        DeclareLaunchArgument("points", default_value="points",
                              description="input sensor_msgs/PointCloud2 topic"),
        DeclareLaunchArgument("use_sim_time", default_value="false",
                              description="use /clock (bag replay)"),
        DeclareLaunchArgument("rviz", default_value="false", description="start RViz2"),
        DeclareLaunchArgument(
            "dds_profile", default_value=os.path.join(share, "config", "fastdds_large_data.xml"),
            description="Fast DDS profile of the node ('' = Fast DDS defaults)"),
        DeclareLaunchArgument("sensor", default_value="",
                              description="the LiDAR: auto or a preset ('' = params_file's)"),
        DeclareLaunchArgument("namespaced_tf", default_value="false",
                              description="remap /tf and /tf_static into the namespace"),
        OpaqueFunction(function=_node, args=[share]),
        Node(
            package="rviz2",
            executable="rviz2",
            name="rviz2",
            arguments=["-d", os.path.join(share, "config", "regformer.rviz")],
            parameters=[{"use_sim_time": use_sim_time}],
            condition=IfCondition(LaunchConfiguration("rviz")),
            output="screen",
        ),
    ])
