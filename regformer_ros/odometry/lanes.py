"""The network lane: RegFormer proposes on the gap pairs, GICP refines and verifies them.

The tracking lane (``odometry.Odometry.process``) hands each scan's gap pair over as a
``PairJob``; the network lane registers it (``RegistrationPipeline.register``: the network's
four levels, the tracked chain and the identity as proposals, GICP coarse to fine, the
verification) and ``Odometry.apply`` turns the answer into a published relative pose, a check
of tracking and, where tracking had lost the scan, a re-anchoring.

Two ways to run it, one code path (``NetworkLane.register``):

- ``NetworkLane``, in the calling thread: every pair, in order, before the next scan
  (``network`` "every_pair": ``regformer run`` and ``eval``, deterministic);
- ``lane_process.LaneProcess``: the same lane in its own process beside the tracking lane,
  taking the newest pair whenever it is free (``network`` "realtime": the node's default).
  Its own process because small_gicp holds Python's GIL for a whole alignment (a 1 ms ticker
  stalled 45 ms; two threads aligning ran no faster than one after the other, 1.28 against
  1.18 s): in one process the two lanes would take turns.
"""
from __future__ import annotations

import time
from typing import Any, Optional

import numpy as np

from ..registration.pipeline import PairEstimate
from .odometry import PairJob

__all__ = ["NETWORK_MODES", "NetworkLane", "failed_estimate", "lite"]

#: How the network lane runs beside tracking (node parameter ``network``, ``--network``):
#: "realtime" in its own process on the newest gap pair whenever it is free (tracking never
#: waits for it; the node's default); "every_pair" every gap pair, in order, before the next
#: scan (deterministic: evaluation); "off" no network lane (tracking alone, no relative poses).
NETWORK_MODES = ("realtime", "every_pair", "off")


def failed_estimate(reason: str, ms: float = 0.0) -> PairEstimate:
    """A rejected estimate for a pair the lane could not register at all."""
    return PairEstimate(np.eye(4), accepted=False, reason=reason, network_ms=ms)


class NetworkLane:
    """The network lane in this process.

    Args:
        pipeline: a ``RegistrationPipeline`` with a network (or a ``FunctionPipeline``).
    """

    def __init__(self, pipeline: Any):
        self.pipeline = pipeline

    def register(self, job: PairJob) -> PairEstimate:
        """Register one gap pair -> its estimate (a rejected one, with the reason, when a scan
        is unusable or the network fails)."""
        reg = getattr(self.pipeline, "registrar", None)
        if reg is not None and hasattr(reg, "set_heading") and reg.heading_deg != job.heading_deg:
            reg.set_heading(job.heading_deg)
        t0 = time.perf_counter()
        try:
            return self.pipeline.register(job.source.scan, job.target.scan, prior=job.prior)
        except (ValueError, ArithmeticError, RuntimeError) as exc:
            return failed_estimate(f"registration failed: {type(exc).__name__}: {exc}",
                                   (time.perf_counter() - t0) * 1e3)

    def describe(self) -> str:
        return "every gap pair, in order (deterministic)"


def lite(estimate: PairEstimate) -> PairEstimate:
    """The estimate without its full ``RefineResult`` (what crosses the process boundary)."""
    out = PairEstimate(**{k: getattr(estimate, k) for k in estimate.__dataclass_fields__})
    out.refine = None
    out.extra = None
    return out

