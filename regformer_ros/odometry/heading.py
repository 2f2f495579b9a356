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
since the car always moves along its own x. Only nearly straight steps count (at most
``max_turn_per_m`` of yaw per metre): turning in place, a LiDAR ahead of the axle moves
sideways (its lever arm), and that is not the driving direction.

:class:`HeadingEstimator` decides after ``min_travel_m`` of consistent planar motion, and keeps
revising: when the direction of all the straight motion so far moves more than ``revise_deg``
from the decision (a robot that reversed for its first metres, then drove forward), the
heading follows it. A heading within ``deadband_deg`` of +x is 0 (the network turns nothing,
which keeps every forward-looking LiDAR exactly as before). The odometry uses 0 when the mount
is known (the scans are then turned by the mount, whose base drives along +x), and a reset
starts the measurement again.

A holonomic base that moves sideways gets the direction it moved in: give the heading as a
number (``heading``: degrees) there.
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
        max_turn_per_m: steps that turn more than this (rad of yaw per metre of planar
            travel, 0.05: a turn of radius under 20 m) do not count: turning in place, or
            tightly, the LiDAR's lever arm moves it sideways.
        revise_deg: once decided, the heading follows the direction of all the straight
            motion so far (at least ``min_travel_m`` of it) when that direction moves further
            than this from the decision.
    """

    min_travel_m: float = 2.0
    min_step_m: float = 0.02
    min_consistency: float = 0.8
    deadband_deg: float = 20.0
    max_turn_per_m: float = 0.05
    revise_deg: float = 30.0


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
    """Accumulates verified pair motions -> the driving direction (degrees about z), decided
    and then revised while the evidence changes.

    ``add(T, gap)`` takes a verified (4, 4) T_ts (source = the newer scan, so its translation
    is where the LiDAR went, in the older scan's frame) over ``gap`` frames.
    """

    def __init__(self, config: HeadingConfig = HeadingConfig()):
        self.cfg = config
        self.sum_xy = np.zeros(2)
        self.travel_m = 0.0
        #: the heading in use (degrees, 0 inside the deadband), or None while undecided
        self.heading_deg: Optional[float] = None
        #: the measured direction before the deadband (degrees), once decided
        self.measured_deg: Optional[float] = None
        #: times the decision changed after the first
        self.n_revisions = 0
        #: metres of motion left out as turning (more than ``max_turn_per_m``)
        self.turning_m = 0.0

    @property
    def consistency(self) -> float:
        return float(np.linalg.norm(self.sum_xy) / self.travel_m) if self.travel_m > 0 else 0.0

    @property
    def direction_deg(self) -> float:
        """The direction of all the straight motion so far (degrees)."""
        return math.degrees(math.atan2(self.sum_xy[1], self.sum_xy[0]))

    def add(self, T: np.ndarray, gap: int = 1) -> Optional[float]:
        """Take one verified motion -> the heading when this call decides or changes it,
        else None."""
        T = np.asarray(T, dtype=np.float64)
        g = max(int(gap), 1)
        t = T[:2, 3] / g
        n = float(np.linalg.norm(t))
        yaw = abs(math.atan2(T[1, 0], T[0, 0])) / g
        if not (np.isfinite(n) and np.isfinite(yaw)) or n < self.cfg.min_step_m:
            return None
        if yaw > self.cfg.max_turn_per_m * n:
            self.turning_m += n
            return None
        self.sum_xy += t
        self.travel_m += n
        if self.heading_deg is None:
            if self.travel_m < self.cfg.min_travel_m - 1e-9 \
                    or self.consistency < self.cfg.min_consistency:
                return None
            return self._decide()
        if float(np.linalg.norm(self.sum_xy)) < self.cfg.min_travel_m - 1e-9:
            return None
        off = abs((self.direction_deg - self.measured_deg + 180.0) % 360.0 - 180.0)
        if off <= self.cfg.revise_deg:
            return None
        before = self.heading_deg
        self.n_revisions += 1
        h = self._decide()
        return h if h != before else None

    def _decide(self) -> float:
        self.measured_deg = self.direction_deg
        self.heading_deg = (0.0 if abs(self.measured_deg) <= self.cfg.deadband_deg
                            else self.measured_deg)
        return self.heading_deg

    def describe(self) -> str:
        """One log line about the decision."""
        if self.heading_deg is None:
            return (f"driving direction not known yet ({self.travel_m:.1f} of "
                    f"{self.cfg.min_travel_m:g} m travelled, consistency {self.consistency:.2f})")
        how = ("revised" if self.n_revisions else "measured") + \
            f" over {self.travel_m:.1f} m of straight verified motion"
        if self.heading_deg == 0.0:
            return (f"driving direction {self.measured_deg:+.1f} deg in the LiDAR frame ({how}; "
                    f"within {self.cfg.deadband_deg:g} deg of +x): the network sees the scans "
                    "as they are")
        return (f"driving direction {self.measured_deg:+.1f} deg in the LiDAR frame ({how}): the "
                f"network now sees the scans turned by {-self.measured_deg:+.1f} deg (its "
                "training data drove along +x)")


def heading_from_motions(motions: Iterable[Tuple[np.ndarray, int]],
                         config: HeadingConfig = HeadingConfig()) -> HeadingEstimator:
    """An estimator fed every (T (4, 4), gap) motion, in order (decided, then revised)."""
    est = HeadingEstimator(config)
    for T, gap in motions:
        est.add(T, gap)
    return est


def heading_from_poses(poses: np.ndarray, config: HeadingConfig = HeadingConfig()
                       ) -> HeadingEstimator:
    """(N, 4, 4) poses of consecutive scans (a teacher's, a trajectory's) -> the estimator fed
    their consecutive relative motions."""
    P = np.asarray(poses, dtype=np.float64)
    return heading_from_motions(((np.linalg.inv(P[i]) @ P[i + 1], 1) for i in range(len(P) - 1)),
                                config)
