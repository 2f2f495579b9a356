"""Geometric refinement and verification of a pair estimate: small_gicp GICP, coarse to fine.

Nothing here imports torch or rclpy. The pipeline (``registration.pipeline``) hands this module
*seeds* (the network's level estimates, the constant-velocity prediction, the identity);
this module turns them into one verified estimate with a covariance, or a reject.

Stages (``GeometricRefiner.refine``)::

    preprocess(points) -> GeoCloud     once per scan, reused while the scan is a target
    coarse GICP from every distinct seed          (coarse_voxel, coarse_max_corr)
    fine GICP from every distinct coarse result   (fine_voxel, fine_max_corr, then polish)
    verify each fine result -> score; select; accept or reject; covariance

Verification score (what we found robust in repetitive streets, see docs/pipeline/README.md):
    ``structure_inlier_fraction``: of the source's *structure* points (fine voxels whose local
    surface is not horizontal: walls, poles, trunks, cars; the ground matches anywhere and says
    nothing about x, y or yaw) that land inside the target's cropped disc, the fraction whose
    nearest target point is within ``inlier_distance``. A pair is accepted when that fraction
    is at least ``min_structure_inliers``, enough structure overlaps (``min_structure_points``)
    and the covariance is bounded in every direction (``max_sigma_m``, ``max_sigma_deg``: a
    degenerate scene, such as a featureless corridor, is rejected as unverifiable).

Covariance (``covariance``): small_gicp linearises ``T <- T exp(delta)``, delta = (omega, v)
(rotation first, right perturbation). The 6 x 6 inverse Hessian at the optimum, scaled by the
residual (``2 E / (3 n - 6)``, E = small_gicp's error, n inliers) and by the calibration factor
``covariance_scale``, is mapped to ROS order (x, y, z, rotX, rotY, rotZ) as a perturbation in
the *target* frame: ``p' = p + dp``, ``R' = exp(dtheta) R``.
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass, fields, replace
from typing import Any, Dict, List, Optional, Sequence, Tuple

import numpy as np

from ..geometry import floor_covariance, largest_sigmas
from ..sensors import channel_spacing_deg

try:  # small_gicp is a hard dependency of refinement, imported lazily for a clear error
    import small_gicp as _sg
except ImportError:  # pragma: no cover - exercised only where the wheel is missing
    _sg = None

__all__ = [
    "RefineConfig",
    "LocalMap",
    "MapAlignment",
    "GeoCloud",
    "Candidate",
    "RefineResult",
    "GeometricRefiner",
    "RefineError",
    "REFINE_MODES",
]

#: Values of the ``refine`` option everywhere (node parameter, ``--refine``).
REFINE_MODES = ("gicp", "none")
#: Fine results closer than this are one hypothesis (its ``support`` lists every seed).
_SAME_SOLUTION_M = 0.05
_SAME_SOLUTION_DEG = 0.2
#: Azimuth sectors of the free-space measure (10 deg each), of which the worst are trimmed
#: (``RefineConfig.free_space_trim_sectors``).
FREE_SPACE_SECTORS = 36


class RefineError(RuntimeError):
    """Refinement cannot run (small_gicp missing, or a scan without usable points)."""


@dataclass(frozen=True)
class RefineConfig:
    """Every setting of the geometric stage, with its default.

    Attributes:
        min_range: points nearer than this (3D norm, metres) are dropped (ego vehicle).
        max_range: points farther than this horizontally (metres) are dropped.
        coarse_voxel, coarse_max_corr: voxel size and correspondence distance of stage 1.
        fine_voxel, fine_max_corr: the same for stage 2.
        polish_max_corr: stage 3 re-runs the fine stage with this tighter correspondence
            distance (0 = off). Wide correspondences let sampling patterns (ground rings that
            move with the sensor) pull consecutive scans toward zero motion: 1-4 cm per metre
            on our development towns, removed by this stage.
        num_neighbors: neighbours for each voxel's covariance.
        max_iterations: Gauss-Newton iterations per stage.
        threads: small_gicp threads.
        seed_merge_m, seed_merge_deg: seeds (and coarse results) closer than this are one.
        max_candidates: at most this many distinct coarse results go on to the fine stage.
        min_seed_overlap: a seed under which fewer of the source's coarse points have a target
            point within coarse_max_corr is not refined (one nearest-neighbour query; true
            pairs are at 0.8-1.0, garbage and hopeless seeds far below). Bounds the cost of
            garbage: random points took 12-19 s of GICP without it.
        max_coarse_points, max_fine_points: larger downsampled clouds are thinned (evenly)
            to this many points (real 64-beam scans: about 3,000 / 12,000).
        inlier_distance: a source point is an inlier when its nearest target point is nearer
            (or nearer than the ring allowance below, where that is larger).
        inlier_ring_share: the inlier distance of a point at range r from the target's
            sensor grows to this share of the target's channel gap there, r * spacing
            (``GeoCloud.channel_spacing``), where that exceeds ``inlier_distance``. A sparse
            sensor samples a wall only on its rings: seen from 7 m away, the other scan's
            rings cross the wall at other heights, up to half a gap from any of its own
            (a VLP-16's 2 deg: 0.6 m at 35 m), so right gap-10 pairs of an open VLP-16 town
            scored 0.23-0.28 at a fixed 0.3 m, under the 0.35 bound. Dense sensors keep 0.3 m
            (an HDL-64E's 0.3-0.43 deg stay under it to 80 m). 0 = a fixed distance.
        max_channel_spacing_deg: a measured channel spacing above this (degrees) is taken as
            this (the sparsest common spinning LiDAR, an OS0-32, has 2.9 deg).
        structure_max_normal_z: |normal z| below this marks a point as structure (not ground).
        min_structure_inliers: accept only when the structure inlier fraction reaches this.
        min_structure_points: accept only when at least this many structure points overlap.
        min_constraint: reject when less inlier surface (m^2, see ``Score.constraint``)
            constrains the weakest translation direction (a degenerate scene).
        min_constraint_share: reject when a smaller share of the inlier surface faces the
            weakest direction (``Score.constraint_share``; a corridor: 0.0007).
        area_waiver_share: ``min_constraint`` is waived when at least this share faces the
            weakest direction. The share does not depend on how densely the sensor samples
            the surfaces, the area does: a VLP-16's right pairs in an open town have 14-19
            m^2 with shares of 0.09 and more, and a fixed 20 m^2 rejected 81 % of them; the
            wrong hypotheses under 20 m^2 on the development towns (7700-7703) had shares of
            0.045 and less.
        max_sigma_m, max_sigma_deg: reject when a covariance direction is less certain.
        map_voxel, map_max_corr: voxel size of the tracking lane's local map (VGICP Gaussian
            voxels) and the correspondence distance of its scan-to-map alignment (odometry
            mode local_map). 1 m: 0.5 m voxels diverged on sparse sensors (a VLP-16 suburb and
            an HDL-32E open town of the development set 9301-9304: ATE 7.7 and 35 m against
            0.27 and 0.12 m at 1 m), at no gain on the real drives (KITTI raw 0.208 against
            0.225 m, HDL-32E 0.94 both); docs/speed/lanes.
        map_fine_voxel: a second, finer map the alignment continues on from the first one's
            result (0 = none, the default): the precision the 1 m voxels lack, at a cost. On
            the development set 9301-9304 and the real drives, 0.5 m gave ATE 0.006 / 0.289 /
            0.009 / 0.080 m and 0.208 / 0.940 m (KITTI raw, HDL-32E) against 0.010 / 0.272 /
            0.009 / 0.116 and 0.225 / 0.938 m with the 1 m map alone, but one iteration on it
            costs 20 ms and its insertion 7 ms on one thread (the 1 m stage: 14 and 3 ms): too
            much for the tracking lane at 10 Hz on 2 cores. The pseudo-label teacher, offline,
            uses it.
        map_horizon: voxels not seen by the last this many inserted scans are forgotten.
        track_covariance_scale: calibration of the tracking step's covariance (the VGICP
            Hessian's, ``hessian_covariance``), as ``covariance_scale`` is the pair's.
        clear_structure_inliers: early exit. The first proposal (the network's level 0, or
            the first seed given) is refined alone first; when it verifies with at least
            this structure inlier fraction (and passes every other check), the other
            proposals are not refined at all. Below it, every proposal is refined and the
            best selected, exactly as without the early exit. > 1 turns it off. Real gap-1
            pairs verify at 0.85-0.95, so the early exit saves 4-5 coarse alignments there.
        covariance_scale: calibration of the Hessian covariance: the residual-scaled inverse
            Hessian treats neighbouring voxels as independent and under-states the spread of
            the estimates under re-noised, thinned, grid-shifted inputs by 1.6-11x in sigma
            (development towns, worst along z); 50 (sigma x 7) covers the worst axis.
        tilt_floor_share: the covariance's roll and pitch sigma (rotX, rotY in the target
            frame) is at least this share of the scans' channel spacing (the larger of the
            two ``GeoCloud.channel_spacing``). Roll and pitch rest on the ground, which a
            sparse sensor samples on a few rings that move with it; the Hessian treats those
            residuals as independent and under-stated the pitch spread of a VLP-16 by 2-3x in
            sigma (NEES 1.8-8.7 on the development towns 8501-8505). 0.05: a VLP-16 0.1 deg,
            an HDL-32E 0.067 deg; dense sensors stay under the odometry's 0.057 deg floor.
        free_space_cell_deg: cell of the free-space image (azimuth x elevation, degrees).
            The target's fine points are binned by direction from its sensor; each cell keeps
            the nearest return, eroded over the 3 x 3 neighbourhood, so a cell is "seen
            through up to r" only where every ray around it reached r. Cells without a return
            (sky, beyond range, between the beams of a sparse sensor) are unknown.
        free_space_margin_m, free_space_margin_frac: a source point lies in the target's free
            space when it is nearer than the cell's range minus (margin_m + margin_frac *
            range): in front of what the target sensor saw through.
        max_free_space: reject when more than this fraction of the overlapping source
            structure points (with a known cell) lies in the target's free space (1 = off).
            A hypothesis that slides scans along a street keeps facades on facades (the
            inlier fraction stays high) but moves poles, trunks and cars into the road the
            other scan saw through.
        free_space_trim_sectors: the free-space fraction leaves out this many of its 36
            azimuth sectors (10 deg each): those where most points lie in free space. Traffic moves
            between the scans of a right pair and puts its returns where the other scan saw
            through, in a few sectors: on the development towns 8501-8505 (gap 10) 73-96 % of a
            right pair's free-space points sat in its 3 worst sectors, against 44-64 % for
            wrong poses, which spread them all around. 0 = every sector counts. Trimmed, right
            pairs reached at most 0.062 there (VLP-16 gap 10; untrimmed 0.106), 0.016 on dev
            canyons and streets (7703, 8541-8544) and 0.015 on the real drives, while the one
            wrong pose that passed every other check (real HDL-32E, slid 6.5 m) had 0.094
            (untrimmed 0.119): hence ``max_free_space`` 0.075.
        max_slide_gain, slide_check_share: where the inlier surface constrains its weakest
            direction weakly (``Score.constraint_share`` below slide_check_share), the
            selected hypothesis is slid along that direction by 0.75-5 m both ways and
            scored again; when a slid pose scores more than max_slide_gain above it, GICP's
            optimum is not the best-supported pose along that direction (periodic facades in a
            street canyon pull GICP 1.8 m off the truth, from the truth itself, while the
            truth scores 0.07 higher) and the pair is rejected as ambiguous. 1 = off.
    """

    min_range: float = 2.0
    max_range: float = 80.0
    coarse_voxel: float = 1.0
    coarse_max_corr: float = 3.0
    fine_voxel: float = 0.4
    fine_max_corr: float = 1.0
    polish_max_corr: float = 0.5
    num_neighbors: int = 10
    max_iterations: int = 30
    threads: int = 2
    seed_merge_m: float = 0.3
    seed_merge_deg: float = 1.0
    max_candidates: int = 3
    min_seed_overlap: float = 0.2
    max_coarse_points: int = 15000
    max_fine_points: int = 40000
    inlier_distance: float = 0.3
    inlier_ring_share: float = 0.5
    max_channel_spacing_deg: float = 3.0
    structure_max_normal_z: float = 0.7
    min_structure_inliers: float = 0.35
    min_structure_points: int = 200
    min_constraint: float = 20.0
    min_constraint_share: float = 0.03
    area_waiver_share: float = 0.08
    max_sigma_m: float = 0.5
    max_sigma_deg: float = 2.0
    covariance_scale: float = 50.0
    tilt_floor_share: float = 0.05
    map_voxel: float = 1.0
    map_fine_voxel: float = 0.0
    map_max_corr: float = 1.0
    map_horizon: int = 30
    track_covariance_scale: float = 50.0
    clear_structure_inliers: float = 0.6
    free_space_cell_deg: float = 1.0
    free_space_margin_m: float = 0.5
    free_space_margin_frac: float = 0.05
    max_free_space: float = 0.075
    free_space_trim_sectors: int = 3
    max_slide_gain: float = 0.035
    slide_check_share: float = 0.15

    def __post_init__(self) -> None:
        positive = ("coarse_voxel", "coarse_max_corr", "fine_voxel", "fine_max_corr",
                    "max_range", "seed_merge_m", "seed_merge_deg", "inlier_distance",
                    "max_sigma_m", "max_sigma_deg", "covariance_scale", "map_voxel",
                    "map_max_corr", "track_covariance_scale", "free_space_cell_deg")
        for name in positive:
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ValueError(f"refine {name} must be a positive number, got {v!r}")
        if not (math.isfinite(self.polish_max_corr) and self.polish_max_corr >= 0):
            raise ValueError("refine polish_max_corr must be >= 0 (0 = off)")
        for name in ("num_neighbors", "max_iterations", "threads", "max_candidates",
                     "map_horizon", "max_coarse_points", "max_fine_points"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise ValueError(f"refine {name} must be an integer >= 1, got {v!r}")
        if self.num_neighbors < 5:
            raise ValueError("refine num_neighbors must be >= 5 (covariances need 5 points)")
        if not 0 <= self.min_range < self.max_range:
            raise ValueError(f"refine needs 0 <= min_range < max_range, got "
                             f"{self.min_range}, {self.max_range}")
        if not 0 < self.structure_max_normal_z <= 1:
            raise ValueError("refine structure_max_normal_z must be in (0, 1]")
        if not 0 <= self.min_structure_inliers <= 1:
            raise ValueError("refine min_structure_inliers must be in [0, 1]")
        if not (math.isfinite(self.clear_structure_inliers)
                and self.clear_structure_inliers >= self.min_structure_inliers):
            raise ValueError("refine clear_structure_inliers must be >= min_structure_inliers "
                             "(> 1 turns the early exit off)")
        if not (math.isfinite(self.free_space_margin_m) and self.free_space_margin_m >= 0
                and math.isfinite(self.free_space_margin_frac)
                and self.free_space_margin_frac >= 0):
            raise ValueError("refine free_space_margin_m and free_space_margin_frac must be "
                             ">= 0")
        if not (math.isfinite(self.max_slide_gain) and self.max_slide_gain >= 0):
            raise ValueError("refine max_slide_gain must be >= 0 (1 = off)")
        if not 0 <= self.slide_check_share <= 1:
            raise ValueError("refine slide_check_share must be in [0, 1]")
        if not 0 <= self.inlier_ring_share <= 1:
            raise ValueError("refine inlier_ring_share must be in [0, 1] (0 = a fixed inlier "
                             "distance)")
        if not (math.isfinite(self.max_channel_spacing_deg) and self.max_channel_spacing_deg >= 0):
            raise ValueError("refine max_channel_spacing_deg must be >= 0")
        if not (math.isfinite(self.tilt_floor_share) and self.tilt_floor_share >= 0):
            raise ValueError("refine tilt_floor_share must be >= 0 (0 = off)")
        if isinstance(self.free_space_trim_sectors, bool) or not isinstance(
                self.free_space_trim_sectors, int) or not \
                0 <= self.free_space_trim_sectors < FREE_SPACE_SECTORS:
            raise ValueError(f"refine free_space_trim_sectors must be an integer in 0-"
                             f"{FREE_SPACE_SECTORS - 1}")
        if not 0 <= self.max_free_space <= 1:
            raise ValueError("refine max_free_space must be in [0, 1] (1 = off)")
        if not 0 <= self.min_seed_overlap <= 1:
            raise ValueError("refine min_seed_overlap must be in [0, 1]")
        if not (math.isfinite(self.min_constraint) and self.min_constraint >= 0):
            raise ValueError("refine min_constraint must be >= 0")
        for name in ("min_constraint_share", "area_waiver_share"):
            if not 0 <= getattr(self, name) <= 1.0 / 3.0:
                raise ValueError(f"refine {name} must be in [0, 1/3]")
        if self.min_structure_points < 0:
            raise ValueError("refine min_structure_points must be >= 0")
        if self.fine_voxel > self.coarse_voxel:
            raise ValueError("refine fine_voxel must not exceed coarse_voxel")
        if not (math.isfinite(self.map_fine_voxel) and 0 <= self.map_fine_voxel < self.map_voxel):
            raise ValueError("refine map_fine_voxel must be >= 0 and below map_voxel (0 = off)")

    @classmethod
    def field_names(cls) -> Tuple[str, ...]:
        return tuple(f.name for f in fields(cls))

    def with_overrides(self, **kw: Any) -> "RefineConfig":
        """A copy with the given fields replaced (None values are ignored)."""
        kw = {k: v for k, v in kw.items() if v is not None}
        unknown = sorted(set(kw) - set(self.field_names()))
        if unknown:
            raise ValueError(f"unknown refine settings: {', '.join(unknown)}")
        return replace(self, **kw)


@dataclass
class GeoCloud:
    """One scan preprocessed for GICP; built once, reused while the scan is a target.

    Attributes:
        fine, fine_tree: small_gicp PointCloud (fine_voxel) with covariances, and its KD-tree.
        coarse, coarse_tree: the same at coarse_voxel (downsampled from the fine cloud); None
            until ``GeometricRefiner.ensure_coarse`` (the tracking lane needs only the fine
            cloud).
        fine_xyz: (Nf, 3) float64 fine voxel centres.
        normals: (Nf, 3) float64 their surface normals.
        structure: (Nf,) bool, fine points on non-horizontal surfaces.
        max_range: the horizontal crop radius the scan was cut to.
        ms: preprocessing time, milliseconds.
        free: (rows, cols) float32 free-space image (see ``RefineConfig.free_space_cell_deg``),
            built the first time the scan is a target of a verification (None until then).
        channel_spacing: the scan's elevation step between neighbouring channels, radians
            (``sensors.channel_spacing_deg``, capped at ``max_channel_spacing_deg``); 0 when
            it could not be measured (then the inlier distance is fixed).
    """

    fine: Any
    fine_tree: Any
    coarse: Any
    coarse_tree: Any
    fine_xyz: np.ndarray
    normals: np.ndarray
    structure: np.ndarray
    max_range: float
    ms: float
    free: Optional[np.ndarray] = None
    channel_spacing: float = 0.0

    def __len__(self) -> int:
        return int(self.fine_xyz.shape[0])


@dataclass
class Score:
    """Verification measures of one hypothesis.

    Attributes:
        structure_inliers: of the source's structure points that overlap the target disc, the
            fraction whose nearest target point is within the inlier distance
            (``RefineConfig.inlier_distance``, widened on sparse sensors: ``inlier_ring_share``).
        inliers: the same over all overlapping source points (ground included).
        n_structure: overlapping structure points.
        constraint: smallest eigenvalue of sum n n^T over the inliers' normals, times
            fine_voxel^2: the inlier surface (m^2) that constrains the weakest translation
            direction (a corridor: about 2 m^2; streets: 100-800 m^2).
        constraint_share: the same smallest eigenvalue over the trace (the inlier count): the
            share of the inlier surface facing the weakest direction, independent of how
            densely the sensor samples it (at most 1/3).
        weakest: (3,) unit vector, that weakest direction in the source frame (None when no
            point is an inlier).
        free_space: of the overlapping source structure points whose direction the target
            saw, the fraction lying in the target's free space, outside the
            ``free_space_trim_sectors`` worst azimuth sectors (NaN when none could be
            checked).
    """

    structure_inliers: float
    inliers: float
    n_structure: int
    constraint: float
    free_space: float = float("nan")
    constraint_share: float = 0.0
    weakest: Optional[np.ndarray] = None


@dataclass(kw_only=True)
class Candidate(Score):
    """One refined hypothesis: its verification measures (the :class:`Score` fields:
    ``structure_inliers``, the verification score in [0, 1], ``inliers``, ``n_structure``,
    ``constraint``, ``free_space``, ``constraint_share``, ``weakest``) and what it came from.

    Attributes:
        seed_name: the seed it started from ("net0".."net3", "prior", "identity"; "check"
            for a transform verified from outside, ``verify_transform``).
        seed: (4, 4) the seed transform.
        transform: (4, 4) T_ts after the fine stage.
        covariance: (6, 6) ROS-order covariance of transform (target frame); None if singular.
        slide_gain: see ``RefineConfig.max_slide_gain`` (NaN where not checked).
    """

    seed_name: str
    seed: np.ndarray
    transform: np.ndarray
    covariance: Optional[np.ndarray] = None
    slide_gain: float = float("nan")

    @classmethod
    def scored(cls, score: Score, **kw: Any) -> "Candidate":
        """A candidate with ``score``'s measures and the given seed, transform, ..."""
        return cls(**{f.name: getattr(score, f.name) for f in fields(Score)}, **kw)


@dataclass
class _Seed:
    """A distinct seed of one refinement: its name and (4, 4) T_ts (by its index ``k`` in
    ``refine``'s list, the memo's key)."""

    k: int
    name: str
    T: np.ndarray


@dataclass
class _Coarse:
    """A distinct coarse result: the seed it came from, (4, 4) T_ts after the coarse stage
    and its inlier fraction (the fine stage's ranking)."""

    seed: _Seed
    T: np.ndarray
    inlier_fraction: float


@dataclass
class RefineResult:
    """The selected, verified (or rejected) estimate.

    Attributes:
        transform: (4, 4) T_ts of the selected candidate.
        accepted: True when the selected candidate passed verification.
        reason: why it was rejected ("" when accepted).
        covariance: (6, 6) ROS-order covariance (target frame), None when rejected or singular.
        best: the selected Candidate (None when no seed survived).
        ms: refinement time (coarse + fine + verification), milliseconds, preprocessing excluded.
        kind: what refused it (``REFUSAL_KINDS``; "" when accepted).
    """

    transform: np.ndarray
    accepted: bool
    reason: str
    covariance: Optional[np.ndarray]
    best: Optional[Candidate]
    ms: float
    kind: str = ""


#: What refused a pair (``RefineResult.kind``): "overlap" (too little structure seen from
#: both scans, or too few of it within the inlier distance), "free_space" (structure where
#: the other scan saw through: inconsistent), "degenerate" (consistent, but the surface
#: leaves a direction weakly constrained, or the covariance is unbounded), "ambiguous"
#: (a pose slid along that direction scores higher), "diverged" (no seed converged).
#: Only free_space and diverged say the pose is wrong; overlap, degenerate and ambiguous say
#: the scans cannot tell it alone (odometry takes the weak direction from the tracked chain:
#: ``Odometry.apply``).
REFUSAL_KINDS = ("overlap", "free_space", "degenerate", "ambiguous", "diverged")


def _need_sg():
    if _sg is None:
        raise RefineError("small_gicp is not installed: pip install small_gicp "
                          "(or run with refine none)")
    return _sg


def _close(A: np.ndarray, B: np.ndarray, tol_m: float, tol_deg: float) -> bool:
    D = np.linalg.solve(A, B)
    c = float(np.clip((np.trace(D[:3, :3]) - 1.0) / 2.0, -1.0, 1.0))
    return bool(np.linalg.norm(D[:3, 3]) < tol_m and math.degrees(math.acos(c)) < tol_deg)


def _thin(cloud, max_points: int):
    """A small_gicp PointCloud with at most ``max_points`` points (every k-th kept)."""
    n = cloud.size()
    if n <= max_points:
        return cloud
    sg = _need_sg()
    step = int(math.ceil(n / max_points))
    return sg.PointCloud(np.asarray(cloud.points())[::step, :3].copy())


def hessian_covariance(H: np.ndarray, T: np.ndarray, error: float, n_inliers: int,
                       scale: float = 1.0) -> Optional[np.ndarray]:
    """small_gicp Hessian at the optimum -> (6, 6) ROS-order covariance in the target frame.

    Args:
        H: (6, 6) Gauss-Newton Hessian over (omega, v) of ``T <- T exp(delta)``.
        T: (4, 4) the optimum T_ts.
        error: small_gicp's final error (0.5 * sum of squared Mahalanobis residuals).
        n_inliers: correspondences in that error.
        scale: calibration factor.
    Returns:
        (6, 6) covariance of (dp, dtheta) with ``p' = p + dp``, ``R' = exp(dtheta) R``, or None
        when H is singular or non-finite.
    """
    H = np.asarray(H, dtype=np.float64)
    if H.shape != (6, 6) or not np.isfinite(H).all():
        return None
    dof = max(3 * int(n_inliers) - 6, 1)
    s2 = 2.0 * max(float(error), 0.0) / dof
    try:
        w, V = np.linalg.eigh(0.5 * (H + H.T))
    except np.linalg.LinAlgError:
        return None
    if not (w > 1e-9 * max(w.max(), 1e-30)).all():
        return None
    cov_sg = (V / w) @ V.T * (s2 * scale)      # over (omega, v)
    R = np.asarray(T, dtype=np.float64)[:3, :3]
    A = np.zeros((6, 6))                       # (dp, dtheta) = A (omega, v)
    A[:3, 3:] = R
    A[3:, :3] = R
    cov = A @ cov_sg @ A.T
    return 0.5 * (cov + cov.T)


#: Elevations covered by the free-space image (degrees): every common spinning LiDAR's FOV
#: (an OS0's +-45 deg included); directions outside are unknown.
_FREE_ELEV_DEG = (-50.0, 50.0)


def _cells(p: np.ndarray, cell_deg: float) -> Tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(N, 3) points -> (flat cell index (N,) int64, -1 outside the image; range (N,) float32;
    (rows, cols))."""
    q = np.asarray(p, dtype=np.float32)
    r = np.sqrt(np.einsum("ij,ij->i", q, q))
    rows = int(round((_FREE_ELEV_DEG[1] - _FREE_ELEV_DEG[0]) / cell_deg))
    cols = int(round(360.0 / cell_deg))
    k = np.float32(180.0 / math.pi / cell_deg)
    with np.errstate(invalid="ignore", divide="ignore"):
        el = np.arcsin(np.clip(q[:, 2] / r, -1.0, 1.0)) * k
        az = np.arctan2(q[:, 1], q[:, 0]) * k
    row = np.floor(el - np.float32(_FREE_ELEV_DEG[0] / cell_deg)).astype(np.int64)
    col = np.floor(az + np.float32(180.0 / cell_deg)).astype(np.int64) % cols
    idx = row * cols + col
    idx[(row < 0) | (row >= rows) | ~(r > 0)] = -1
    return idx, r, (rows, cols)


def free_space_image(xyz: np.ndarray, cell_deg: float) -> np.ndarray:
    """(N, 3) points in their sensor's frame -> (rows, cols) float32: per direction cell the
    nearest return, eroded (minimum) over the 3 x 3 neighbourhood (azimuth wraps); inf where
    no return is known."""
    idx, r, (rows, cols) = _cells(xyz, cell_deg)
    ok = idx >= 0
    img = np.full(rows * cols, np.inf, dtype=np.float32)
    np.minimum.at(img, idx[ok], r[ok])
    img = img.reshape(rows, cols)
    # an empty neighbour is unknown, not free: the erosion must not let inf win
    m = np.minimum(img, np.minimum(np.roll(img, 1, axis=1), np.roll(img, -1, axis=1)))
    e = m.copy()
    e[1:] = np.minimum(e[1:], m[:-1])
    e[:-1] = np.minimum(e[:-1], m[1:])
    return e


def free_space_fraction(image: np.ndarray, p: np.ndarray, cell_deg: float, margin_m: float,
                        margin_frac: float, trim_sectors: int = 0) -> float:
    """Fraction of the points ``p`` (M, 3), in the image's sensor frame, that lie in its free
    space (nearer than the cell's range minus the margin), among those whose cell holds a
    return; NaN when none does.

    ``trim_sectors``: the points of this many 10 deg azimuth sectors (of
    ``FREE_SPACE_SECTORS``), those with the most points in free space, are left out of both
    counts.
    A moving car, or a pedestrian, puts the other scan's returns where this one saw through
    in one or two sectors; a wrong pose puts them all around."""
    if len(p) == 0:
        return float("nan")
    idx, r, (_, cols) = _cells(p, cell_deg)
    ok = idx >= 0
    seen = image.reshape(-1)[idx[ok]]
    known = np.isfinite(seen)
    if not known.any():
        return float("nan")
    seen, r = seen[known], r[ok][known]
    free = r < seen - (margin_m + margin_frac * seen)
    if trim_sectors <= 0:
        return float(free.mean())
    # each point's sector from its image column (the azimuth _cells already binned)
    sector = (idx[ok][known] % cols) * FREE_SPACE_SECTORS // cols
    n_free = np.bincount(sector[free], minlength=FREE_SPACE_SECTORS)
    n_known = np.bincount(sector, minlength=FREE_SPACE_SECTORS)
    worst = np.argsort(-n_free, kind="stable")[:trim_sectors]
    rest = int(n_known.sum() - n_known[worst].sum())
    if rest == 0:
        return float("nan")
    return float((n_free.sum() - n_free[worst].sum()) / rest)


class GeometricRefiner:
    """small_gicp coarse-to-fine GICP with verification, on :class:`GeoCloud` scans."""

    def __init__(self, config: RefineConfig = RefineConfig()):
        _need_sg()
        self.cfg = config

    # ------------------------------------------------------------------ preprocessing
    def preprocess(self, points: np.ndarray, level_rotation: Optional[np.ndarray] = None,
                   coarse: bool = True) -> GeoCloud:
        """(N, 3+) finite points in the LiDAR frame -> GeoCloud (cropped, downsampled, covs).

        Args:
            points: (N, 3+) the scan (levelled, when the LiDAR is mounted tilted).
            level_rotation: (3, 3) the rotation that levelled ``points`` (LiDAR -> level
                frame), None when they are in the LiDAR's own frame: the channel spacing is
                measured in the LiDAR's frame, where each channel has one elevation.
            coarse: also build the coarse cloud (pair refinement needs it; the tracking lane
                does not, and :meth:`ensure_coarse` adds it later: 6.5 of 42 ms on one thread
                for a real HDL-64E scan).
        Raises:
            RefineError: fewer than 2 * num_neighbors points survive the crop.
        """
        sg = _need_sg()
        c = self.cfg
        t0 = time.perf_counter()
        # the crop in the points' own dtype, one float64 copy of what is kept (7 -> 4 ms on
        # a 123k-point real scan)
        p = np.asarray(points)[:, :3]
        h2 = p[:, 0] * p[:, 0] + p[:, 1] * p[:, 1]
        keep = (h2 < c.max_range ** 2) & (h2 + p[:, 2] * p[:, 2] > c.min_range ** 2)
        xyz = np.ascontiguousarray(p[keep], dtype=np.float64)
        if len(xyz) < 2 * c.num_neighbors:
            raise RefineError(f"{len(xyz)} points within {c.min_range}-{c.max_range} m: too few "
                              "to refine")
        fine = _thin(sg.voxelgrid_sampling(xyz, c.fine_voxel, num_threads=c.threads),
                     c.max_fine_points)
        if fine.size() < 2 * c.num_neighbors:
            raise RefineError(f"scan downsamples to {fine.size()} voxels of {c.fine_voxel} m: "
                              "too few to refine")
        # measured whatever inlier_ring_share is now: that setting is live, a scan's
        # preprocessing is not redone
        deg = channel_spacing_deg(p, level_rotation)
        spacing = math.radians(min(deg, c.max_channel_spacing_deg)) if math.isfinite(deg) else 0.0
        return self._from_fine(fine, spacing, coarse, t0)

    def preprocess_downsampled(self, fine_xyz: np.ndarray, channel_spacing: float,
                               coarse: bool = True) -> GeoCloud:
        """The GeoCloud of a scan another process already cropped and downsampled
        (``GeoCloud.fine_xyz`` (Nf, 3) and ``channel_spacing`` of its :meth:`preprocess`): the
        same fine points in the same order give the same neighbours, normals and covariances,
        without the crop and the voxel grid again (the network lane's process)."""
        sg = _need_sg()
        t0 = time.perf_counter()
        fine = sg.PointCloud(np.ascontiguousarray(fine_xyz, dtype=np.float64))
        if fine.size() < 2 * self.cfg.num_neighbors:
            raise RefineError(f"{fine.size()} fine points: too few to refine")
        return self._from_fine(fine, float(channel_spacing), coarse, t0)

    def _from_fine(self, fine, spacing: float, coarse: bool, t0: float) -> GeoCloud:
        """The fine cloud's KD-tree, normals and covariances, structure mask -> GeoCloud."""
        sg = _need_sg()
        c = self.cfg
        fine_tree = sg.KdTree(fine, num_threads=c.threads)
        sg.estimate_normals_covariances(fine, fine_tree, num_neighbors=c.num_neighbors,
                                        num_threads=c.threads)
        fine_xyz = np.asarray(fine.points())[:, :3].copy()
        # a voxel's normal is the smallest eigenvector of its neighbourhood's covariance
        normals = np.asarray(fine.normals())[:, :3].copy()
        structure = np.abs(normals[:, 2]) < c.structure_max_normal_z
        geo = GeoCloud(fine, fine_tree, None, None, fine_xyz, normals, structure, c.max_range,
                       0.0, channel_spacing=spacing)
        geo.ms = (time.perf_counter() - t0) * 1e3
        if coarse:
            self.ensure_coarse(geo)
        return geo

    def ensure_coarse(self, geo: GeoCloud) -> float:
        """Build the coarse cloud of a GeoCloud made without it (``preprocess(coarse=False)``)
        -> ms spent (0 when it had one); the time is added to ``geo.ms``.

        Raises:
            RefineError: the scan downsamples to too few coarse voxels.
        """
        if geo.coarse is not None:
            return 0.0
        sg = _need_sg()
        c = self.cfg
        t0 = time.perf_counter()
        coarse = _thin(sg.voxelgrid_sampling(geo.fine, c.coarse_voxel, num_threads=c.threads),
                       c.max_coarse_points)
        if coarse.size() < c.num_neighbors:
            raise RefineError(f"scan downsamples to {coarse.size()} voxels of "
                              f"{c.coarse_voxel} m: too few to refine")
        coarse_tree = sg.KdTree(coarse, num_threads=c.threads)
        sg.estimate_covariances(coarse, coarse_tree, num_neighbors=c.num_neighbors,
                                num_threads=c.threads)
        geo.coarse, geo.coarse_tree = coarse, coarse_tree
        ms = (time.perf_counter() - t0) * 1e3
        geo.ms += ms
        return ms

    def _inlier_radius2(self, target: GeoCloud, p: np.ndarray):
        """Squared inlier distance for points ``p`` (M, 3) in the target's frame: (M,), or a
        float where the target's channel spacing does not widen it (dense or unknown)."""
        c = self.cfg
        k = c.inlier_ring_share * target.channel_spacing
        if k * target.max_range <= c.inlier_distance:
            return c.inlier_distance ** 2
        r = np.sqrt(np.einsum("ij,ij->i", p, p))
        return np.maximum(c.inlier_distance, k * r) ** 2

    # ------------------------------------------------------------------ verification
    def score(self, source: GeoCloud, target: GeoCloud, T: np.ndarray) -> "Score":
        """Verification measures of ``source`` mapped by T into ``target`` (see :class:`Score`)."""
        c = self.cfg
        p = source.fine_xyz @ T[:3, :3].T + T[:3, 3]
        inside = np.hypot(p[:, 0], p[:, 1]) < target.max_range - c.fine_max_corr
        if not inside.any():
            return Score(0.0, 0.0, 0, 0.0)
        _, d2 = target.fine_tree.batch_nearest_neighbor_search(p[inside], num_threads=c.threads)
        d2 = np.asarray(d2, dtype=np.float64).reshape(-1)
        ok = d2 < self._inlier_radius2(target, p[inside])
        st = source.structure[inside]
        n_st = int(st.sum())
        frac_st = float(ok[st].mean()) if n_st else 0.0
        # How much inlier surface constrains the least constrained translation direction:
        # the smallest eigenvalue of sum n n^T (a corridor's walls and floor leave the corridor
        # axis at ~0, whatever the GICP Hessian's in-plane terms claim).
        n = source.normals[inside][ok]
        info = n.T @ n
        # in m^2 of surface: each fine point stands for about fine_voxel^2 of it
        lam, weakest = 0.0, None
        if len(n):
            w, V = np.linalg.eigh(info)
            lam, weakest = float(w[0]), V[:, 0]
        constraint = lam * c.fine_voxel ** 2
        share = lam / len(n) if len(n) else 0.0
        free = float("nan")
        if c.max_free_space < 1.0 and n_st:
            if target.free is None:
                target.free = free_space_image(target.fine_xyz, c.free_space_cell_deg)
            free = free_space_fraction(target.free, p[inside][st], c.free_space_cell_deg,
                                       c.free_space_margin_m, c.free_space_margin_frac,
                                       c.free_space_trim_sectors)
        return Score(frac_st, float(ok.mean()), n_st, constraint, free, share, weakest)

    # ------------------------------------------------------------------ refinement
    def _align(self, target_cloud, target_tree, source_cloud, T0, max_corr):
        sg = _need_sg()
        return sg.align(target_cloud, source_cloud, target_tree, T0, registration_type="GICP",
                        max_correspondence_distance=max_corr, num_threads=self.cfg.threads,
                        max_iterations=self.cfg.max_iterations)

    def refine(self, source: GeoCloud, target: GeoCloud,
               seeds: Sequence[Tuple[str, np.ndarray]]) -> RefineResult:
        """Refine every distinct seed coarse to fine, verify, select one.

        With the early exit (``clear_structure_inliers`` <= 1) the first distinct seed is
        refined alone first and, when it verifies clearly, selected without refining the
        others; otherwise (and with the early exit off) the result is that of refining all.

        Args:
            source, target: preprocessed scans; the estimate maps source into target.
            seeds: (name, (4, 4) T_ts) in order of preference (the first wins ties).
        """
        c = self.cfg
        t0 = time.perf_counter()
        distinct: List[_Seed] = []
        for name, T in seeds:
            T = np.asarray(T, dtype=np.float64)
            if T.shape != (4, 4) or not np.isfinite(T).all():
                continue
            if not any(_close(d.T, T, c.seed_merge_m, c.seed_merge_deg) for d in distinct):
                distinct.append(_Seed(len(distinct), name, T))
        memo: Dict[Tuple[str, int], Any] = {}    # (stage, seed index) -> result, both passes
        if c.clear_structure_inliers <= 1.0 and len(distinct) > 1:
            quick = self._refine_seeds(source, target, distinct[:1], memo, t0)
            if quick.accepted and quick.best.structure_inliers >= c.clear_structure_inliers:
                return quick
        return self._refine_seeds(source, target, distinct, memo, t0)

    def _overlap(self, source: GeoCloud, target: GeoCloud, T: np.ndarray) -> float:
        """Fraction of the source's coarse points with a target point within coarse_max_corr
        under T (one nearest-neighbour query)."""
        c = self.cfg
        q = np.asarray(source.coarse.points())[:, :3] @ T[:3, :3].T + T[:3, 3]
        _, d2 = target.coarse_tree.batch_nearest_neighbor_search(q, num_threads=c.threads)
        return float((np.asarray(d2) < c.coarse_max_corr ** 2).mean())

    def _refine_seeds(self, source: GeoCloud, target: GeoCloud, distinct: Sequence[_Seed],
                      memo: Dict[Tuple[str, int], Any], t0: float) -> RefineResult:
        """Overlap check, coarse, fine and verification of these distinct seeds -> result.

        ``memo`` keeps each seed's overlap and coarse result and each coarse result's fine
        one (by the seed's index), so a second call over more seeds repeats no alignment."""
        c = self.cfg
        ms = lambda: (time.perf_counter() - t0) * 1e3   # noqa: E731
        kept = [d for d in distinct if self._seed_overlap(source, target, d, memo)
                >= c.min_seed_overlap]
        if not kept:
            return RefineResult(np.eye(4), False, f"no overlap: under every seed fewer than "
                                f"{c.min_seed_overlap:.0%} of the points have a neighbour "
                                f"within {c.coarse_max_corr:g} m", None, None, ms(),
                                kind="diverged")
        coarse = self._coarse_stage(source, target, kept, memo)
        cands = self._fine_stage(source, target, coarse, memo)
        if not cands:
            return RefineResult(np.eye(4), False, "GICP diverged from every seed", None, None,
                                ms(), kind="diverged")
        # highest structure inlier fraction wins; seed order (stable sort) breaks exact ties
        cands.sort(key=lambda x: -x.structure_inliers)
        best = cands[0]
        reason, kind = self.reject_kind(best)
        if not reason and c.max_slide_gain < 1.0 and best.constraint_share < c.slide_check_share:
            best.slide_gain, off = self.slide_gain(source, target, best.transform,
                                                   best.weakest)
            if best.slide_gain > c.max_slide_gain:
                reason = (f"ambiguous along its weakest direction (slid {off:+.2f} m it scores "
                          f"{best.slide_gain:+.2f} higher)")
                kind = "ambiguous"
        return RefineResult(best.transform, not reason, reason,
                            None if reason else best.covariance, best, ms(), kind=kind)

    def _seed_overlap(self, source: GeoCloud, target: GeoCloud, seed: _Seed,
                      memo: Dict[Tuple[str, int], Any]) -> float:
        """Stage 0: the seed's overlap (``_overlap``), to drop hopeless seeds cheaply."""
        if ("overlap", seed.k) not in memo:
            memo[("overlap", seed.k)] = self._overlap(source, target, seed.T)
        return memo[("overlap", seed.k)]

    def _coarse_stage(self, source: GeoCloud, target: GeoCloud, kept: Sequence[_Seed],
                      memo: Dict[Tuple[str, int], Any]) -> List[_Coarse]:
        """Stage 1: coarse GICP from each kept seed; results that coincide are merged (the
        first seed's kept)."""
        c = self.cfg
        coarse: List[_Coarse] = []
        for d in kept:
            if ("coarse", d.k) not in memo:
                r = self._align(target.coarse, target.coarse_tree, source.coarse, d.T,
                                c.coarse_max_corr)
                memo[("coarse", d.k)] = (np.asarray(r.T_target_source),
                                         r.num_inliers / max(source.coarse.size(), 1))
            Tc, frac = memo[("coarse", d.k)]
            if np.isfinite(Tc).all() and not any(
                    _close(x.T, Tc, c.seed_merge_m, c.seed_merge_deg) for x in coarse):
                coarse.append(_Coarse(d, Tc, frac))
        return coarse

    def _fine_stage(self, source: GeoCloud, target: GeoCloud, coarse: Sequence[_Coarse],
                    memo: Dict[Tuple[str, int], Any]) -> List[Candidate]:
        """Stage 2: fine GICP (and the polish) from the best ``max_candidates`` distinct
        coarse results, in seed order; each scored and given its Hessian covariance; fine
        results that coincide are one candidate (the first seed's)."""
        c = self.cfg
        order = sorted(range(len(coarse)),
                       key=lambda j: -coarse[j].inlier_fraction)[: c.max_candidates]
        cands: List[Candidate] = []
        for j in sorted(order):
            x = coarse[j]
            k = x.seed.k
            if ("fine", k) not in memo:
                r = self._align(target.fine, target.fine_tree, source.fine, x.T,
                                c.fine_max_corr)
                if c.polish_max_corr > 0 and np.isfinite(r.T_target_source).all():
                    r = self._align(target.fine, target.fine_tree, source.fine,
                                    r.T_target_source, c.polish_max_corr)
                Tf = np.asarray(r.T_target_source)
                if np.isfinite(Tf).all():
                    cov = hessian_covariance(r.H, Tf, r.error, r.num_inliers,
                                             c.covariance_scale)
                    memo[("fine", k)] = (Tf, self.score(source, target, Tf),
                                         self._tilt_floor(cov, source, target))
                else:
                    memo[("fine", k)] = None
            if memo[("fine", k)] is None:
                continue
            Tf, sc, cov = memo[("fine", k)]
            if any(_close(y.transform, Tf, _SAME_SOLUTION_M, _SAME_SOLUTION_DEG) for y in cands):
                continue
            cands.append(Candidate.scored(sc, seed_name=x.seed.name, seed=x.seed.T,
                                          transform=Tf, covariance=cov))
        return cands

    def _tilt_floor(self, cov: Optional[np.ndarray], source: GeoCloud, target: GeoCloud
                    ) -> Optional[np.ndarray]:
        """(6, 6) covariance with its roll and pitch variances raised to
        (``tilt_floor_share`` x channel spacing)^2 (see :class:`RefineConfig`); None stays
        None."""
        sigma = self.cfg.tilt_floor_share * max(source.channel_spacing, target.channel_spacing)
        if cov is None or sigma <= 0:
            return cov
        return floor_covariance(cov, (0.0, 0.0, 0.0, sigma * sigma, sigma * sigma, 0.0))

    #: Offsets (metres) of the slide check, both ways along the weakest direction.
    SLIDE_OFFSETS = (0.75, 1.0, 1.5, 2.0, 2.5, 3.0, 4.0, 5.0)

    def slide_gain(self, source: GeoCloud, target: GeoCloud, T: np.ndarray,
                   weakest: Optional[np.ndarray]) -> Tuple[float, float]:
        """-> (gain, offset): the largest structure inlier fraction of T slid along
        ``weakest`` ((3,) source frame: ``Score.weakest``, the inliers' least constrained
        direction, rotated into the target frame) by +-SLIDE_OFFSETS, minus that of T itself
        (same points), and the offset (m) where it is reached."""
        c = self.cfg
        if weakest is None:
            return 0.0, 0.0
        p = source.fine_xyz @ T[:3, :3].T + T[:3, 3]
        inside = np.hypot(p[:, 0], p[:, 1]) < target.max_range - c.fine_max_corr
        idx = np.flatnonzero(inside & source.structure)
        if not len(idx):
            return 0.0, 0.0
        q = p[idx[:: max(1, len(idx) // 4000)]]

        def frac(x: np.ndarray) -> float:
            _, d2 = target.fine_tree.batch_nearest_neighbor_search(x, num_threads=c.threads)
            return float((np.asarray(d2).reshape(-1) < self._inlier_radius2(target, x)).mean())

        v = T[:3, :3] @ weakest
        base = frac(q)
        best, at = -1.0, 0.0
        for d in self.SLIDE_OFFSETS:
            for sgn in (1.0, -1.0):
                f = frac(q + sgn * d * v)
                if f > best:
                    best, at = f, sgn * d
        return best - base, at

    def verify_transform(self, source: GeoCloud, target: GeoCloud, T: np.ndarray) -> str:
        """Why T_ts (4, 4) fails the checks on the scans themselves ("" when it passes): the
        structure overlap and inlier fraction, free space and constraint of
        :meth:`reject_reason`. The covariance bound is left out: T did not come from this
        pair's GICP, so there is no Hessian."""
        return self.check(source, target, T)[0]

    def check(self, source: GeoCloud, target: GeoCloud, T: np.ndarray,
              covariance: Optional[np.ndarray] = None) -> Tuple[str, Candidate]:
        """-> (why T_ts (4, 4) is rejected, "" when it passes; the scored candidate): the
        checks of :meth:`verify_transform`, and the covariance bound too when T comes with
        its own ``covariance`` (6, 6, target frame: the tracking lane's map alignment)."""
        T = np.asarray(T, dtype=np.float64)
        sc = self.score(source, target, T)
        cand = Candidate.scored(sc, seed_name="check", seed=T, transform=T,
                                covariance=covariance)
        return self.reject_reason(cand, covariance=covariance is not None), cand

    def reject_reason(self, cand: Candidate, covariance: bool = True) -> str:
        """Why ``cand`` cannot be accepted ("" when it can); ``covariance`` False skips the
        covariance checks."""
        return self.reject_kind(cand, covariance)[0]

    def reject_kind(self, cand: Candidate, covariance: bool = True) -> Tuple[str, str]:
        """-> (why ``cand`` cannot be accepted, which of ``REFUSAL_KINDS`` that is); ("", "")
        when it can. ``covariance`` False skips the covariance checks."""
        c = self.cfg
        if cand.n_structure < c.min_structure_points:
            return (f"too little structure overlaps ({cand.n_structure} points < "
                    f"{c.min_structure_points})"), "overlap"
        if cand.structure_inliers < c.min_structure_inliers:
            return (f"structure inlier fraction {cand.structure_inliers:.2f} < "
                    f"{c.min_structure_inliers:.2f}"), "overlap"
        if cand.free_space > c.max_free_space:
            return (f"inconsistent with free space ({cand.free_space:.0%} of the structure "
                    f"lies where the other scan saw through > {c.max_free_space:.0%})"
                    ), "free_space"
        if cand.constraint < c.min_constraint and cand.constraint_share < c.area_waiver_share:
            return (f"degenerate alignment (only {cand.constraint:.1f} m^2 of surface constrain "
                    f"the weakest direction < {c.min_constraint:g}, "
                    f"{cand.constraint_share:.1%} of it < {c.area_waiver_share:.0%})"
                    ), "degenerate"
        if cand.constraint_share < c.min_constraint_share:
            return (f"degenerate alignment (only {cand.constraint_share:.1%} of the inlier "
                    f"surface faces the weakest direction < {c.min_constraint_share:.0%})"
                    ), "degenerate"
        if not covariance:
            return "", ""
        if cand.covariance is None:
            return "degenerate alignment (singular Hessian)", "degenerate"
        st, sr = largest_sigmas(cand.covariance)
        if st > c.max_sigma_m:
            return f"degenerate alignment (translation sigma {st:.2f} m)", "degenerate"
        if sr > c.max_sigma_deg:
            return f"degenerate alignment (rotation sigma {sr:.2f} deg)", "degenerate"
        return "", ""


@dataclass
class MapAlignment:
    """One scan aligned against the local map (``LocalMap.align``).

    Attributes:
        pose: (4, 4) the scan's odom pose after the alignment (the guess when ``outcome`` is
            not "aligned").
        outcome: "aligned", "empty" (no scan in the map yet) or "diverged" (non-finite).
        covariance: (6, 6) ROS-order covariance of ``pose`` as a perturbation in the odom frame
            (``hessian_covariance`` of the VGICP Hessian, times ``track_covariance_scale``);
            None when singular or not aligned.
        inliers: source points with a map voxel in the end.
        iterations: Gauss-Newton iterations used.
    """

    pose: np.ndarray
    outcome: str
    covariance: Optional[np.ndarray] = None
    inliers: int = 0
    iterations: int = 0


class LocalMap:
    """A local map of recent verified scans for scan-to-map tracking (as KISS-ICP keeps).

    small_gicp's incremental Gaussian voxel maps (VGICP) in the odom frame, at two
    resolutions: ``map_voxel`` (1 m: robust from a poor prediction, on sparse sensors too) and
    ``map_fine_voxel`` (0.5 m: the precision; 0 = none), which the alignment visits in turn.
    Each verified scan's fine cloud is inserted at its pose in both; voxels not seen by the
    last ``map_horizon`` inserted scans are dropped, so memory stays bounded on long drives.
    """

    def __init__(self, config: RefineConfig = RefineConfig()):
        _need_sg()
        self.cfg = config
        self.reset()

    def reset(self) -> None:
        """Forget every scan (start, reset, re-anchoring)."""
        sg = _need_sg()
        c = self.cfg
        self._maps = [sg.GaussianVoxelMap(v) for v in (c.map_voxel, c.map_fine_voxel) if v > 0]
        for m in self._maps:
            m.set_lru(horizon=c.map_horizon, clear_cycle=10)
        self.scans = 0

    def __len__(self) -> int:
        return self.scans

    def insert(self, geo: GeoCloud, pose: np.ndarray) -> None:
        """Add a scan's fine cloud at ``pose`` (4, 4) LiDAR pose in the odom frame."""
        pose = np.asarray(pose, dtype=np.float64)
        for m in self._maps:
            m.insert(geo.fine, pose)
        self.scans += 1

    def align(self, geo: GeoCloud, guess: np.ndarray) -> MapAlignment:
        """Align a scan's fine cloud against the map, starting at ``guess`` (4, 4, its odom
        pose predicted): the coarse map first, then the fine one from there."""
        c = self.cfg
        guess = np.asarray(guess, dtype=np.float64)
        if self.scans == 0:
            return MapAlignment(guess, "empty")
        sg = _need_sg()
        T, r, iterations = guess, None, 0
        for m in self._maps:
            r = sg.align(m, geo.fine, T, max_correspondence_distance=c.map_max_corr,
                         num_threads=c.threads, max_iterations=c.max_iterations)
            T = np.array(r.T_target_source, dtype=np.float64)
            iterations += int(r.iterations)
            if not np.isfinite(T).all():
                return MapAlignment(guess, "diverged")
        cov = hessian_covariance(r.H, T, r.error, r.num_inliers, c.track_covariance_scale)
        return MapAlignment(T, "aligned", cov, int(r.num_inliers), iterations)
