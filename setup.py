"""ament_python package definition for regformer_ros.

``colcon build`` installs the executables to ``lib/regformer_ros`` (see
setup.cfg) so that ``ros2 run regformer_ros registration_node`` finds them.
"""
from glob import glob

from setuptools import find_packages, setup

PACKAGE = "regformer_ros"

setup(
    name=PACKAGE,
    version="0.1.0",
    packages=find_packages(exclude=["test", "test.*"]),
    package_data={PACKAGE: ["weights/*.pt", "weights/*.md"]},
    data_files=[
        ("share/ament_index/resource_index/packages", [f"resource/{PACKAGE}"]),
        (f"share/{PACKAGE}", ["package.xml"]),
        (f"share/{PACKAGE}/config", glob("config/*")),
        (f"share/{PACKAGE}/launch", glob("launch/*")),
    ],
    install_requires=["setuptools"],
    zip_safe=False,
    maintainer="regformer_ros developers",
    maintainer_email="dev@regformer-ros.invalid",
    description="RegFormer learned LiDAR registration and odometry for ROS 2",
    license="Apache-2.0",
    tests_require=["pytest"],
    entry_points={
        "console_scripts": [
            "registration_node = regformer_ros.ros.node:main",
            "regformer = regformer_ros.cli.main:main",
        ],
    },
)
