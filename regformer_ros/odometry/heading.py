"""The driving direction in the LiDAR's frame, from verified motion (issue 23).

The network learnt the motion of a car whose LiDAR looks forward (+x): it carries a prior for
the direction of motion in its image. On a LiDAR mounted turned about z that prior points the
wrong way, and the network alone fails. Measured with the shipped v4 weights, network alone
(``regformer eval --refine none``), on the held-out halves of the two real drives
(``docs/adaptation/README.md``, "The heading"):

- the HDL-32E drive moves at 124 deg in its LiDAR's frame: gap 5 RR 0.0 %; the same scans
  turned by -124 deg, so that it moves along +x: 75.0 %; with the direction measured here
  (128 deg, from the half's first 2.4 m): 68.2 %;
- the KITTI raw drive (moving along +x): gap 10 RR 40.3 %; the same scans turned by 180 deg:
  0.0 %, and 40.3 % again with the measured direction.

So the network is shown its scans turned by the driving direction (``Registrar.set_heading``).
That direction is a property of the mount, and the odometry measures it from the motion that
GICP verified (no network needed: at small motion identity and constant-velocity seeds
verify), as the sum of the pair translations in each pair's own frame: turns do not move it,
since the car always moves along its own x. :class:`HeadingEstimator` decides once, after
``min_travel_m`` of consistent planar motion; a heading within ``deadband_deg`` of +x is
left at 0 (the network turns nothing, which keeps every forward-looking LiDAR exactly as
before).

A robot that reverses for its first metres, or that moves sideways (a holonomic base), gets
the direction it moved in: give the heading as a number (``heading``: degrees) there.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Iterable, Optional, Tuple, Union

import numpy as np

#: what ``heading`` settings accept besides a number of degrees
HEADING_MODES = ("auto", "off")


@dataclass(frozen=True)
class HeadingConfig:
    """When the estimator decides.

    Attributes:
        min_travel_m: planar distance travelled (summed pair translations, per pair gap) before
            it decides.
        min_step_m: pair translations shorter than this (planar) do not count: standing still,
            jitter.
        min_consistency: |sum of translations| / sum of |translations| at least this, else it
            keeps waiting (back and forth, sideways and forward mixed).
        deadband_deg: a heading within this of +x is taken as 0 (nothing turned). The network
            alone on the six real KITTI scans turned by 45 deg: 0.313 m RTE against 0.260 at
            0 (v4), 0.366 at 124 deg and 0.691 at 180 deg.
    """

    min_travel_m: float = 2.0
    min_step_m: float = 0.02
    min_consistency: float = 0.8
    deadband_deg: float = 20.0


def parse_heading(value: Union[str, float, int, None]) -> Union[str, float]:
    """A heading setting -> "auto", "off" or degrees (float). Raises ValueError."""
    if value is None:
        return "off"
    if isinstance(value, str):
        v = value.strip().lower()
        if v in HEADING_MODES:
            return v
        try:
            value = float(v)
        except ValueError:
            raise ValueError(f"heading must be auto, off or an angle in degrees, got "
                             f"{value!r}") from None
    deg = float(value)
    if not math.isfinite(deg):
        raise ValueError(f"heading must be a finite angle in degrees, got {value!r}")
    return deg


class HeadingEstimator:
    """Accumulates verified pair motions -> the driving direction (degrees about z), once.

    ``add(T, gap)`` takes a verified (4, 4) T_ts (source = the newer scan, so its translation
    is where the LiDAR went, in the older scan's frame) over ``gap`` frames.
    """

    def __init__(self, config: HeadingConfig = HeadingConfig()):
        self.cfg = config
        self.sum_xy = np.zeros(2)
        self.travel_m = 0.0
        #: the decided heading (degrees, 0 inside the deadband), or None while undecided
        self.heading_deg: Optional[float] = None
        #: the measured direction before the deadband (degrees), once decided
        self.measured_deg: Optional[float] = None

    @property
    def consistency(self) -> float:
        return float(np.linalg.norm(self.sum_xy) / self.travel_m) if self.travel_m > 0 else 0.0

    def add(self, T: np.ndarray, gap: int = 1) -> Optional[float]:
        """Take one verified motion -> the heading when this call decides it, else None."""
        if self.heading_deg is not None:
            return None
        t = np.asarray(T, dtype=np.float64)[:2, 3] / max(int(gap), 1)
        n = float(np.linalg.norm(t))
        if not np.isfinite(n) or n < self.cfg.min_step_m:
            return None
        self.sum_xy += t
        self.travel_m += n
        if self.travel_m < self.cfg.min_travel_m - 1e-9 \
                or self.consistency < self.cfg.min_consistency:
            return None
        self.measured_deg = math.degrees(math.atan2(self.sum_xy[1], self.sum_xy[0]))
        self.heading_deg = (0.0 if abs(self.measured_deg) <= self.cfg.deadband_deg
                            else self.measured_deg)
        return self.heading_deg

    def describe(self) -> str:
        """One log line about the decision."""
        if self.heading_deg is None:
            return (f"driving direction not known yet ({self.travel_m:.1f} of "
                    f"{self.cfg.min_travel_m:g} m travelled, consistency {self.consistency:.2f})")
        if self.heading_deg == 0.0:
            return (f"driving direction {self.measured_deg:+.1f} deg in the LiDAR frame (within "
                    f"{self.cfg.deadband_deg:g} deg of +x): the network sees the scans as they are")
        return (f"driving direction {self.measured_deg:+.1f} deg in the LiDAR frame, measured over "
                f"{self.travel_m:.1f} m of verified motion: the network now sees the scans turned "
                f"by {-self.measured_deg:+.1f} deg (its training data drove along +x)")


def heading_from_motions(motions: Iterable[Tuple[np.ndarray, int]],
                         config: HeadingConfig = HeadingConfig()) -> HeadingEstimator:
    """An estimator fed (T (4, 4), gap) motions in order, stopped at its decision."""
    est = HeadingEstimator(config)
    for T, gap in motions:
        if est.add(T, gap) is not None:
            break
    return est


def heading_from_poses(poses: np.ndarray, config: HeadingConfig = HeadingConfig()
                       ) -> HeadingEstimator:
    """(N, 4, 4) poses of consecutive scans (a teacher's, a trajectory's) -> the estimator fed
    their consecutive relative motions."""
    P = np.asarray(poses, dtype=np.float64)
    return heading_from_motions(((np.linalg.inv(P[i]) @ P[i + 1], 1) for i in range(len(P) - 1)),
                                config)
