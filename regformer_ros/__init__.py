"""regformer_ros: RegFormer LiDAR registration and odometry for ROS 2.

Layers, each importing only the ones above it:

- ``protocol``, ``geometry``, ``fileio``, ``metrics``: constants, SE(3) in numpy, files,
  the paper's evaluation protocol (numpy only).
- ``model/``: the RegFormer network (torch).
- ``registration/``: one pair of scans. The network proposes (``registrar``, ``compiled``:
  the only torch here), GICP refines and verifies (``refine``), ``pipeline`` ties them.
- ``odometry/``: a stream of scans, in two lanes: tracking every scan, the network lane on
  the gap pairs (in its own process in the node), statistics, and ``runner`` over a whole
  recording (no rclpy).
- ``ros/``: ROS 2 messages and the node. ``pointcloud2``, ``msgconv`` and ``node_config``
  are ROS-free; only ``ros.node`` imports rclpy.
- ``data/``: KITTI, rosbag2, the simulator, training sets. ``train/``: training.
- ``cli/``: the ``regformer`` tools.
"""
__version__ = "0.1.0"

from .blas import limit_blas_threads as _limit_blas_threads
from .malloc import fix_mmap_threshold as _fix_mmap_threshold

#: numpy's BLAS threads (1 unless OPENBLAS_NUM_THREADS says otherwise; ``blas``)
BLAS_THREADS = _limit_blas_threads()
#: glibc's mmap threshold fixed, so that freed scans' memory goes back (``malloc``)
MMAP_THRESHOLD_FIXED = _fix_mmap_threshold()
