"""Registration of one pair of scans: the network proposes, GICP refines and verifies.

``pipeline`` (RegistrationPipeline, Scan) is the way in; ``refine`` is the geometry
(small_gicp); ``registrar`` and ``compiled`` are the network half, and the only modules here
that import torch. Importing this package imports none of them.
"""
