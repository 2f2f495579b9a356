"""Odometry over a stream of scans (numpy only; the pipeline comes in from ``registration``).

``odometry`` (Odometry, OdometryStep): pairing at a gap, priors, accept / reject,
accumulation. ``deskew``: motion compensation. ``slot``: the latest-wins hand-over between
the node's callback and its worker. ``stats``: running statistics. ``runner``: odometry over
a whole recording, as ``regformer run`` and the pseudo labels drive it.
"""
