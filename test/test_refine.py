"""The registration pipeline's geometric half: refinement, verification, covariance.

Real data: the six real KITTI HDL-64E scans in ``../shared/data/kitti00_frames0-5`` (skipped
where that folder is absent). Simulated data: towns of seeds never used for training, tuning
or the held-out figures (training 1000-1017 / 2000-2001, tuning 6000-6001, held-out 7000-7002).
"""
from pathlib import Path

import numpy as np
import pytest

from regformer_ros.data.kitti import KittiSequence, read_reference_increments
from regformer_ros.data.simulate import SimConfig, Simulator
from regformer_ros.geometry import make_transform, rotation_angle_deg
from regformer_ros.geometry import pose_difference
from regformer_ros.odometry.odometry import Odometry
from regformer_ros.registration.pipeline import (InsufficientPointsError, PairEstimate,
                                                 RegistrationPipeline, clean_points)
from regformer_ros.registration.refine import GeometricRefiner, RefineConfig

REPO = Path(__file__).resolve().parents[1]
REAL = REPO.parent / "shared" / "data" / "kitti00_frames0-5"
needs_real = pytest.mark.skipif(not (REAL / "sequences" / "00").is_dir(),
                                reason=f"real KITTI scans not found at {REAL}")


@pytest.fixture(scope="module")
def pipeline():
    import torch

    from regformer_ros.registration.registrar import Registrar
    torch.set_num_threads(2)
    return RegistrationPipeline(Registrar.load("default"))


@pytest.fixture(scope="module")
def towns():
    """Two simulated towns (seeds 5301, 5302), 180 frames each (only some scans are cast)."""
    return [Simulator(SimConfig(seed=s, frames=180)) for s in (5301, 5302)]


# ------------------------------------------------------------------------------- real scans

@needs_real
def test_real_kitti_pairs_match_the_reference(pipeline):
    """Every gap-1 pair of the six real scans within 0.05 m / 0.1 deg of the reference."""
    seq = KittiSequence(REAL, "00")
    ref = read_reference_increments(REAL / "reference_increments.txt")
    odo = Odometry(pipeline, gap=1)
    steps = [odo.process(seq.scan(i), int(seq.times[i] * 1e9) + 1, "velodyne")
             for i in range(len(seq))]
    assert len(steps) == 6
    for k in range(1, 6):
        s = steps[k]
        assert s.accepted, s.reason
        T_ref = ref[(k - 1, k)]
        dt = np.linalg.norm(s.relative_lidar[:3, 3] - T_ref[:3, 3])
        dr = rotation_angle_deg(s.relative_lidar[:3, :3] @ T_ref[:3, :3].T)
        assert dt < 0.05 and dr < 0.1, (k, dt, dr)
        # a usable covariance: symmetric positive definite, bounded
        assert np.linalg.eigvalsh(s.relative_cov).min() > 0
        assert np.sqrt(np.diag(s.relative_cov)[:3]).max() < 0.1
        assert s.estimate.levels is not None and s.estimate.seed


# --------------------------------------------------------------------------- unrelated pairs

def test_unrelated_pairs_are_never_accepted_true_pairs_are(pipeline, towns):
    a, b = towns
    unrelated = []
    for i in (0, 40, 80, 120):                       # two different towns
        unrelated.append((a.scan(i), b.scan(i)))
    for i in (0, 20, 40):                             # one town, > 100 m apart
        unrelated.append((a.scan(i + 130), a.scan(i)))
        unrelated.append((b.scan(i + 130), b.scan(i)))
    if (REAL / "sequences" / "00").is_dir():          # a real street vs a simulated one
        real = KittiSequence(REAL, "00")
        for i in range(6):
            unrelated.append((real.scan(i), (a if i % 2 else b).scan(10 * i)))
    while len(unrelated) < 20:                        # without the real scans: more town pairs
        k = len(unrelated)
        unrelated.append((b.scan(5 * k + 3), a.scan(5 * k)))
    verdicts = [pipeline.register(src, tgt) for src, tgt in unrelated]
    accepted = [k for k, e in enumerate(verdicts) if e.accepted]
    assert len(verdicts) >= 20 and accepted == [], [(k, verdicts[k].score) for k in accepted]
    assert all(e.reason for e in verdicts)
    # the same pipeline accepts true pairs of the same towns, gap 1 and gap 10
    for sim, i, gap in ((a, 30, 1), (b, 60, 10), (a, 100, 10)):
        e = pipeline.register(sim.scan(i + gap), sim.scan(i))
        gt = sim.pair_gt(i, i + gap)
        assert e.accepted, e.reason
        assert np.linalg.norm(e.transform[:3, 3] - gt[:3, 3]) < 0.05
        assert rotation_angle_deg(e.transform[:3, :3] @ gt[:3, :3].T) < 0.1


def test_a_degenerate_corridor_is_rejected_as_unverifiable():
    """Ground and two long parallel walls: motion along the corridor is unobservable."""
    rng = np.random.default_rng(0)
    n = 60000
    x = rng.uniform(-60, 60, n)
    side = rng.choice([-4.0, 4.0], n)
    wall = rng.random(n) < 0.5
    pts = np.c_[x, np.where(wall, side, rng.uniform(-4, 4, n)),
                np.where(wall, rng.uniform(-1.7, 3.0, n), -1.7)] + rng.normal(0, 0.01, (n, 3))
    src = pts - [1.0, 0.0, 0.0]                       # moved 1 m along the corridor
    pipe = RegistrationPipeline(None, seeds=("identity",))
    est = pipe.register(src.astype(np.float32), pts.astype(np.float32))
    assert not est.accepted and "degenerate" in est.reason
    assert est.covariance is None


# ------------------------------------------------------------------------------- covariance

def test_covariance_matches_the_spread_under_perturbed_inputs(towns):
    """Re-noised, thinned and grid-shifted inputs: the estimates' spread lies within the
    reported covariance's range (per axis, predicted sigma 0.5x - 10x the empirical one)."""
    sim = towns[1]
    refiner = GeometricRefiner(RefineConfig())
    rng = np.random.default_rng(7)
    i = 50
    a, b = clean_points(sim.scan(i)), clean_points(sim.scan(i + 1))
    gt = sim.pair_gt(i, i + 1)
    deltas, sigmas = [], []
    for _ in range(10):
        off = rng.uniform(-1, 1, 3)                    # shifts the voxel grid
        S = make_transform(None, off)

        def perturb(p):
            keep = rng.random(len(p)) > 0.1
            return p[keep] + rng.normal(0, 0.02, (int(keep.sum()), 3)) + off

        res = refiner.refine(refiner.preprocess(perturb(b)), refiner.preprocess(perturb(a)),
                             [("seed", S @ gt @ np.linalg.inv(S))])
        assert res.accepted, res.reason
        T = np.linalg.inv(S) @ res.transform @ S
        deltas.append(pose_difference(T, gt))
        sigmas.append(np.sqrt(np.diag(res.covariance)))
    emp = np.sqrt(np.mean(np.square(deltas), axis=0))   # RMS error about the truth
    pred = np.mean(sigmas, axis=0)
    ratio = pred / np.maximum(emp, 1e-9)
    assert (ratio > 0.5).all() and (ratio < 10).all(), (pred, emp)


# ------------------------------------------------------------------------------- bad inputs

def test_too_few_points_for_refinement_is_a_clear_error():
    pipe = RegistrationPipeline(None, seeds=("identity",))
    few = np.random.default_rng(0).normal(size=(150, 3)).astype(np.float32) * 0.3
    with pytest.raises(InsufficientPointsError, match="too few"):
        pipe.register(few, few)
    with pytest.raises(InsufficientPointsError, match="1000 m"):
        clean_points(np.full((500, 3), 1e30), min_points=100)


@pytest.mark.parametrize("kw, words", [
    (dict(fine_voxel=0.0), "fine_voxel must be a positive"),
    (dict(fine_voxel=2.0), "must not exceed coarse_voxel"),
    (dict(min_structure_inliers=1.5), "min_structure_inliers"),
    (dict(threads=0), "threads must be an integer"),
    (dict(min_range=90.0), "min_range < max_range"),
    (dict(polish_max_corr=-1.0), "polish_max_corr"),
])
def test_refine_config_is_validated(kw, words):
    with pytest.raises(ValueError, match=words):
        RefineConfig(**kw)


def test_pipeline_arguments_are_validated():
    with pytest.raises(ValueError, match="refine must be one of"):
        RegistrationPipeline(None, refine="icp")
    with pytest.raises(ValueError, match="seeds"):
        RegistrationPipeline(None, seeds=("magic",))
    with pytest.raises(ValueError, match="without a network"):
        RegistrationPipeline(None, refine="none")


def test_the_refine_none_result_is_the_network_level_0(pipeline, towns):
    none = RegistrationPipeline(pipeline.registrar, refine="none")
    sim = towns[0]
    src, tgt = none.admit(sim.scan(11)), none.admit(sim.scan(10))
    e = none.register(src, tgt)
    assert isinstance(e, PairEstimate) and e.accepted and e.covariance is None
    np.testing.assert_allclose(e.transform, e.levels[-1])
    # the encodings live on the Scan objects: a second call reuses them
    enc = (src.encoding, tgt.encoding)
    assert enc[0] is not None and enc[1] is not None
    np.testing.assert_allclose(none.register(src, tgt).transform, e.transform, atol=1e-9)
    assert (src.encoding, tgt.encoding) == enc
