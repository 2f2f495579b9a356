"""Odometry over a stream of scans, in two lanes (the pipeline comes in from ``registration``;
no rclpy here).

``odometry`` (Odometry, OdometryStep, PairJob, PairStep): the tracking lane on every scan
(deskew, the map alignment from the best prediction, verification, accumulation, outages,
re-anchoring) and the gap pairs it hands to the network lane, whose answers it applies.
``lanes``: the network lane in this process; ``lane_process``: the same lane in its own
process, beside tracking (the node's real-time mode). ``local_map``: tracking's map.
``heading``: the driving direction. ``slot``: the latest-wins hand-over between the node's
callback and its worker. ``stats``: running statistics. ``runner``: both lanes over a whole
recording, as ``regformer run`` and the pseudo labels drive them. Motion compensation
(deskew) is ``geometry.motion_compensate``.
"""
