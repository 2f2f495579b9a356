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
from regformer_ros.geometry import (make_transform, pose_difference, rotation_angle_deg,
                                   yaw_transform)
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
    """Both lanes on the six real scans, every pair through the network lane: every tracked
    step and every published gap-1 pair within 0.05 m / 0.1 deg of the reference, with a
    usable covariance, the pair consistent with tracking."""
    from regformer_ros.odometry.lanes import NetworkLane

    seq = KittiSequence(REAL, "00")
    ref = read_reference_increments(REAL / "reference_increments.txt")
    odo, lane = Odometry(pipeline, gap=1), NetworkLane(pipeline)
    steps, pairs = [], []
    for i in range(len(seq)):
        s = odo.process(seq.scan(i), int(seq.times[i] * 1e9) + 1, "velodyne")
        steps.append(s)
        if s.job is not None:
            pairs.append(odo.apply(s.job, lane.register(s.job)))
    assert len(steps) == 6 and len(pairs) == 5
    for k in range(1, 6):
        T_ref = ref[(k - 1, k)]
        for T, cov, what in ((steps[k].relative_lidar, steps[k].relative_cov, "tracking"),
                             (pairs[k - 1].relative_lidar, pairs[k - 1].relative_cov, "pair")):
            dt = np.linalg.norm(T[:3, 3] - T_ref[:3, 3])
            dr = rotation_angle_deg(T[:3, :3] @ T_ref[:3, :3].T)
            assert dt < 0.05 and dr < 0.1, (what, k, dt, dr)
            # a usable covariance: symmetric positive definite, bounded
            assert np.linalg.eigvalsh(cov).min() > 0
            assert np.sqrt(np.diag(cov)[:3]).max() < 0.1
        assert steps[k].accepted, steps[k].reason
        p = pairs[k - 1]
        assert p.accepted and p.estimate.levels is not None and p.estimate.seed
        # gap 1: no scan between the two, so the chain (tracking's own registration of the
        # same scans) does not check it; the two lanes agree anyway
        assert np.isnan(p.chain_distance)
        d = pose_difference(p.relative_lidar, steps[k].relative_lidar)
        assert np.linalg.norm(d[:3]) < 0.02 and np.degrees(np.linalg.norm(d[3:])) < 0.05, d


def test_tracking_covariances_are_honest_on_a_simulated_drive(towns):
    """The tracking lane's step covariance (the VGICP Hessian's, floored) against exact
    truth: consistent or conservative on every axis (mean NEES <= 1.5), yet not so loose that
    it says nothing (translation sigma under 5 cm)."""
    sim = towns[1]
    odo = Odometry(RegistrationPipeline(None, seeds=("prior", "identity")), gap=1)
    e, var = [], []
    for i in range(30):
        s = odo.process(sim.scan(i), i * 100_000_000 + 1, "lidar")
        assert s.accepted or i == 0, s.reason
        if i:
            e.append(pose_difference(s.relative_lidar, sim.pair_gt(i - 1, i)))
            var.append(np.diag(s.relative_cov))
    e, var = np.array(e), np.array(var)
    nees = (e ** 2 / var).mean(axis=0)
    assert (nees <= 1.5).all(), nees
    assert np.sqrt(var[:, :3]).max() < 0.05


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
    """The calibration behind ``covariance_scale``: re-noised, thinned and grid-shifted
    inputs of three pairs (10 each). The factor is chosen so that the worst axis is covered:
    the largest per-axis NEES of the estimates' errors about the truth lies within 0.7-3
    (measured 1.71, along z). The covariance is linear in the factor, so a factor 3x off
    (NEES 5.1 or 0.57) leaves that band: this test fails then."""
    sim = towns[1]
    refiner = GeometricRefiner(RefineConfig())
    errs, variances = [], []
    for i in (50, 100, 150):
        rng = np.random.default_rng(7)
        a, b = clean_points(sim.scan(i)), clean_points(sim.scan(i + 1))
        gt = sim.pair_gt(i, i + 1)
        for _ in range(10):
            off = rng.uniform(-1, 1, 3)                    # shifts the voxel grid
            S = make_transform(None, off)

            def perturb(p):
                keep = rng.random(len(p)) > 0.1
                return p[keep] + rng.normal(0, 0.02, (int(keep.sum()), 3)) + off

            res = refiner.refine(refiner.preprocess(perturb(b)),
                                 refiner.preprocess(perturb(a)),
                                 [("seed", S @ gt @ np.linalg.inv(S))])
            assert res.accepted, res.reason
            T = np.linalg.inv(S) @ res.transform @ S
            errs.append(pose_difference(T, gt))
            variances.append(np.diag(res.covariance))
    nees = np.mean(np.square(errs) / np.array(variances), axis=0)
    worst = float(nees.max())
    assert 0.7 <= worst <= 3.0, nees
    # the same errors against a covariance 3x too small or too large leave the band
    for k in (1 / 3, 3.0):
        assert not 0.7 <= worst / k <= 3.0, (k, worst / k)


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


# ------------------------------------------------------------------------------ early exit
def _count_aligns(refiner):
    """Wrap the refiner's GICP call to count alignments (our own method, not a library)."""
    calls = []
    inner = refiner._align

    def counted(*a, **kw):
        calls.append(a[-1])
        return inner(*a, **kw)
    refiner._align = counted
    return calls


@needs_real
def test_early_exit_takes_the_first_clear_proposal_and_falls_back_to_the_full_search():
    """A real gap-1 pair: the first proposal verifies clearly, so only it is refined, and the
    result is the full search's. A first proposal 25 m off does not verify: the full search
    runs and gives exactly what it gives with the early exit off."""
    seq = KittiSequence(REAL, "00")
    ref = read_reference_increments(REAL / "reference_increments.txt")
    # one thread: small_gicp's parallel reductions are not bit-reproducible across runs
    on, off = GeometricRefiner(RefineConfig(threads=1)), GeometricRefiner(
        RefineConfig(threads=1, clear_structure_inliers=2.0))
    src, tgt = on.preprocess(seq.scan(2)), on.preprocess(seq.scan(1))
    T_ref = ref[(1, 2)]
    seeds = [("near", T_ref @ make_transform(np.eye(3), [0.4, -0.2, 0.0])),
             ("identity", np.eye(4)), ("other", make_transform(np.eye(3), [1.0, 0.5, 0.0]))]
    calls_on, calls_off = _count_aligns(on), _count_aligns(off)
    r_on, r_off = on.refine(src, tgt, seeds), off.refine(src, tgt, seeds)
    assert r_on.accepted and r_on.best.structure_inliers >= 0.6
    assert len(calls_on) == 3                        # coarse, fine, polish of one seed
    assert len(calls_off) > len(calls_on)
    assert np.linalg.norm(r_on.transform[:3, 3] - T_ref[:3, 3]) < 0.05
    assert np.linalg.norm(r_on.transform[:3, 3] - r_off.transform[:3, 3]) < 0.01

    flip = np.diag([-1.0, -1.0, 1.0])              # turned around and 25 m off: hopeless
    far = [("far", make_transform(flip, [25.0, 0.0, 0.0]))] + seeds
    calls_on.clear(), calls_off.clear()
    r_on, r_off = on.refine(src, tgt, far), off.refine(src, tgt, far)
    assert r_on.best.seed_name != "far"
    np.testing.assert_array_equal(r_on.transform, r_off.transform)
    assert r_on.accepted == r_off.accepted and r_on.best.seed_name == r_off.best.seed_name
    assert len(calls_on) == len(calls_off)          # the memo repeats no alignment


def test_clear_structure_inliers_is_validated():
    with pytest.raises(ValueError, match="clear_structure_inliers"):
        RefineConfig(clear_structure_inliers=0.2)    # below min_structure_inliers


# ------------------------------------------------------------------------------- free space

def _street(rng, n=40000):
    """A street along x: ground, two facades (y = +-10 m) and poles every 12 m on both kerbs."""
    k = n // 4
    ground = np.c_[rng.uniform(-60, 60, (k, 2)) * [1, 0.16], np.full(k, -1.7)]
    facades = np.c_[rng.uniform(-60, 60, k), rng.choice([-10.0, 10.0], k),
                    rng.uniform(-1.7, 6.0, k)]
    xs = np.arange(-60, 60, 12.0)
    m = 2 * k // len(xs)
    poles = np.concatenate([np.c_[np.full(m, x) + rng.normal(0, 0.1, m),
                                  rng.choice([-6.0, 6.0], m) + rng.normal(0, 0.1, m),
                                  rng.uniform(-1.7, 3.0, m)] for x in xs])
    return np.concatenate([ground, facades, poles]) + rng.normal(0, 0.01, (len(poles) + 2 * k,
                                                                         3))


def _seen_from(world, x):
    """The world's points visible from (x, 0, 0): the nearest return per 0.3 deg direction."""
    p = world - [x, 0.0, 0.0]
    r = np.linalg.norm(p, axis=1)
    az = np.floor(np.degrees(np.arctan2(p[:, 1], p[:, 0])) / 0.3).astype(int)
    el = np.floor(np.degrees(np.arcsin(p[:, 2] / r)) / 0.3).astype(int)
    key = az * 10000 + el
    order = np.lexsort((r, key))
    first = np.r_[True, key[order][1:] != key[order][:-1]]
    keep = order[first]
    return p[keep][(r[keep] > 2) & (r[keep] < 60)].astype(np.float32)


def test_free_space_rejects_a_slide_along_the_street_that_keeps_facades_on_facades():
    """Two scans 6 m apart in a street of facades and poles. Under the true motion almost
    nothing lies in the other scan's free space; slid 3-4 m along the street, the facades
    stay on the facades but the poles land in the road the other scan saw through, and the
    verifier says so."""
    from regformer_ros.registration.refine import free_space_fraction, free_space_image

    rng = np.random.default_rng(3)
    world = _street(rng)
    tgt, src = _seen_from(world, 0.0), _seen_from(world, 6.0)
    cfg = RefineConfig()
    img = free_space_image(tgt.astype(np.float64), cfg.free_space_cell_deg)
    assert np.isinf(img).any() and np.isfinite(img).any()

    def free(dx):
        T = make_transform(None, [6.0 + dx, 0.0, 0.0])
        p = src @ T[:3, :3].T + T[:3, 3]
        return free_space_fraction(img, p, cfg.free_space_cell_deg, cfg.free_space_margin_m,
                                   cfg.free_space_margin_frac)

    assert free(0.0) < 0.02
    for dx in (-4.0, -3.0, 3.0, 4.0):
        assert free(dx) > cfg.max_free_space, (dx, free(dx))
    # on the fine voxels the pipeline verifies with: thin poles are few voxels beside the
    # facades, so the fraction is smaller (0.05-0.07 here, 0.13-0.17 for the slides of the
    # simulated dev towns); the default rejects this slide for its lack of constraint, and a
    # threshold under it for the free space
    refiner = GeometricRefiner(cfg)
    s, t = refiner.preprocess(src), refiner.preprocess(tgt)
    truth = make_transform(None, [6.0, 0.0, 0.0])
    assert refiner.score(s, t, truth).free_space < 0.01
    assert not refiner.verify_transform(s, t, truth)
    slid = make_transform(None, [9.0, 0.0, 0.0])
    assert refiner.score(s, t, slid).free_space > 0.04
    assert refiner.verify_transform(s, t, slid)
    strict = GeometricRefiner(cfg.with_overrides(max_free_space=0.04))
    assert "free space" in strict.verify_transform(s, t, slid)
    # the kinds: the default's refusal says "the scans cannot tell" (odometry's chain may
    # settle its weak direction), the free-space one says "wrong" (never rescued)
    assert refiner.reject_kind(refiner.check(s, t, slid)[1], False)[1] == "degenerate"
    assert strict.reject_kind(strict.check(s, t, slid)[1], False)[1] == "free_space"
    assert not strict.verify_transform(s, t, truth)
    # off (max_free_space 1): the measure is not computed and nothing is rejected for it
    off = GeometricRefiner(cfg.with_overrides(max_free_space=1.0))
    assert np.isnan(off.score(s, t, slid).free_space)


SHARED = REPO.parent / "shared" / "data"


@pytest.mark.parametrize("name", ["kitti00_frames0-5", "hdl32e_frames0-7"])
def test_wrong_starts_on_real_pairs_are_rejected_or_brought_back_to_the_reference(name):
    """The benchmark's adversarial set on the real frames in ../shared/data (geometry only):
    from the true motion shifted along the travel by +-1..5 m, yawed by +-5..30 deg,
    mirrored and reversed, GICP either returns to the reference or the verifier rejects:
    no false accept (wrong = farther than protocol.WRONG_POSE_M / _DEG)."""
    from regformer_ros.metrics import adversarial_starts, is_wrong_pose
    root = SHARED / name
    if not (root / "sequences" / "00").is_dir():
        pytest.skip(f"{root} not found")
    seq = KittiSequence(root, "00")
    ref = read_reference_increments(root / "reference_increments.txt")
    refiner = GeometricRefiner(RefineConfig())
    geo = [refiner.preprocess(clean_points(seq.scan(i))) for i in range(len(seq))]
    wrong = accepted_right = 0
    for i in range(len(seq) - 1):
        gt = ref[(i, i + 1)]
        for what, T0 in adversarial_starts(gt):
            res = refiner.refine(geo[i + 1], geo[i], [(what, T0)])
            if is_wrong_pose(res.transform, gt):
                wrong += 1
                assert not res.accepted, (i, what, res.best.structure_inliers,
                                          res.best.free_space)
            else:
                accepted_right += res.accepted
    assert wrong >= 10 and accepted_right >= len(seq) - 1


# ------------------------------------------------------------------------------- local map

def test_the_map_survives_a_stamp_gap_and_rejected_scans_stay_out_of_it(towns):
    sim = towns[0]
    pts = [sim.scan(i) for i in range(8)]
    stamps = [k * 100_000_000 for k in range(4)] + [3_000_000_000 + k * 100_000_000
                                                    for k in range(4)]
    pipe = RegistrationPipeline(None, seeds=("identity", "prior"))
    odo = Odometry(pipe, gap=1, max_prior_gap_s=1.0)
    steps = [odo.process(p, s, "lidar") for p, s in zip(pts, stamps)]
    assert all(s.accepted for s in steps)
    assert len(odo.map) == 8 and odo.map.n_aligned == 7     # no restart at the gap
    # a garbage scan (random points) between good ones: rejected, kept out of the map, and
    # the next scan is tracked from the last verified one
    rng = np.random.default_rng(3)
    odo = Odometry(pipe, gap=1)
    sizes = []
    for k, p in enumerate(pts):
        if k == 4:
            p = rng.uniform(-30, 30, (20000, 3)).astype(np.float32)
        s = odo.process(p, k * 100_000_000, "lidar")
        assert s.accepted == (k != 4), (k, s.reason)
        sizes.append(len(odo.map))
    assert sizes == [1, 2, 3, 4, 4, 5, 6, 7]
    assert odo.last_step.target_index == 6 and odo.n_rejected == 1


def test_a_slide_along_a_street_canyon_is_rejected_as_ambiguous():
    """A 32-beam sensor in a simulated street canyon (dev town 7703, as ``regformer simulate
    --seed 7703 --scene canyon --sensor nuscenes --randomize --frames 80``), scans 40 and 45:
    GICP converges 1.76 m along the canyon from every start, the truth included, and that
    optimum passes the inlier, free-space and degeneracy checks. The slide check finds the
    better-supported pose along the weakest direction and rejects the pair; with the check
    off the wrong pose is accepted."""
    from regformer_ros.metrics import rte
    from regformer_ros.protocol import WRONG_POSE_M, sensor_preset

    sim = Simulator(SimConfig(seed=7703, frames=80, sensor=sensor_preset("nuscenes"),
                              scene="canyon", randomize=True))
    a, b = clean_points(sim.scan(40)), clean_points(sim.scan(45))
    gt = sim.pair_gt(40, 45)
    for cfg, accepted in ((RefineConfig(max_slide_gain=1.0), True), (RefineConfig(), False)):
        refiner = GeometricRefiner(cfg)
        res = refiner.refine(refiner.preprocess(b), refiner.preprocess(a),
                             [("truth", gt), ("identity", np.eye(4))])
        assert rte(res.transform, gt) > WRONG_POSE_M          # the objective's own optimum
        assert res.accepted is accepted, res.reason
    assert "ambiguous" in res.reason and res.best.slide_gain > 0.05
    assert res.kind == "ambiguous"            # odometry may settle it with the chain
    # a right pair of the same canyon (gap 10) passes the check
    c, d = clean_points(sim.scan(10)), clean_points(sim.scan(20))
    gt = sim.pair_gt(10, 20)
    res = refiner.refine(refiner.preprocess(d), refiner.preprocess(c), [("truth", gt)])
    assert res.accepted, res.reason
    assert rte(res.transform, gt) < 0.05


def test_a_sparse_sensor_s_right_gap_10_pairs_verify_at_the_truth_and_wrong_ones_do_not():
    """A VLP-16 in an open town (seed 8531, 15 m per 10 scans): the other scan's rings cross
    the walls at other heights, up to half a channel gap (2 deg) from any of its own. With a
    fixed 0.3 m inlier distance most true poses fail the inlier bound; with the distance
    widened to half the measured channel gap at each point's range all pass, while the truth
    yawed by 5 deg or shifted 2 m along the travel is still rejected."""
    import math

    from regformer_ros.protocol import sensor_preset

    sim = Simulator(SimConfig(seed=8531, frames=60, sensor=sensor_preset("vlp16"),
                              scene="open", randomize=True))
    widened, fixed = GeometricRefiner(RefineConfig()), GeometricRefiner(
        RefineConfig(inlier_ring_share=0.0))
    fixed_fails = 0
    for i in range(0, 50, 5):
        a = widened.preprocess(clean_points(sim.scan(i)))
        b = widened.preprocess(clean_points(sim.scan(i + 10)))
        assert math.degrees(a.channel_spacing) == pytest.approx(2.0, abs=0.1)
        gt = sim.pair_gt(i, i + 10)
        assert widened.verify_transform(b, a, gt) == "", i
        fixed_fails += "structure inlier fraction" in fixed.verify_transform(b, a, gt)
        travel = gt[:3, 3] / np.linalg.norm(gt[:3, 3])
        for wrong in (gt @ yaw_transform(5.0),
                      gt @ yaw_transform(-5.0), make_transform(np.eye(3), 2.0 * travel) @ gt,
                      make_transform(np.eye(3), -2.0 * travel) @ gt):
            assert widened.verify_transform(b, a, wrong) != "", i
    assert fixed_fails >= 5


@needs_real
def test_dense_sensors_keep_the_fixed_inlier_distance():
    """Real HDL-64E scans (0.35 deg between channels): half a channel gap stays under 0.3 m
    out to the 80 m crop, so the score is exactly that of a fixed inlier distance."""
    import math

    seq = KittiSequence(REAL, "00")
    ref = read_reference_increments(REAL / "reference_increments.txt")
    widened, fixed = GeometricRefiner(RefineConfig()), GeometricRefiner(
        RefineConfig(inlier_ring_share=0.0))
    a, b = widened.preprocess(seq.scan(0)), widened.preprocess(seq.scan(1))
    assert 0.25 < math.degrees(a.channel_spacing) < 0.45
    w, f = widened.score(b, a, ref[(0, 1)]), fixed.score(b, a, ref[(0, 1)])
    assert (w.structure_inliers, w.inliers, w.n_structure, w.constraint) == \
        (f.structure_inliers, f.inliers, f.n_structure, f.constraint)
    assert w.structure_inliers > 0.8


def test_a_sparse_sensor_s_roll_and_pitch_sigma_is_floored_by_its_channel_spacing():
    """The VLP-16 town of seed 8531: the Hessian alone gives roll / pitch sigmas far under
    the 0.1-0.2 deg that its gap-1 pitch errors reach on development towns; the published
    pair covariance floors them at tilt_floor_share x the channel spacing (0.05 x 2 deg)."""
    from regformer_ros.protocol import sensor_preset

    sim = Simulator(SimConfig(seed=8531, frames=12, sensor=sensor_preset("vlp16"),
                              scene="open", randomize=True))
    gt = sim.pair_gt(5, 6)
    for cfg, floored in ((RefineConfig(), True), (RefineConfig(tilt_floor_share=0.0), False)):
        refiner = GeometricRefiner(cfg)
        res = refiner.refine(refiner.preprocess(clean_points(sim.scan(6))),
                             refiner.preprocess(clean_points(sim.scan(5))), [("truth", gt)])
        assert res.accepted, res.reason
        sig = np.degrees(np.sqrt(np.diag(res.covariance)[3:]))
        if floored:
            assert sig[0] >= 0.0999 and sig[1] >= 0.0999, sig
            assert sig[2] < 0.0999      # yaw keeps the Hessian's own figure
        else:
            assert sig[0] < 0.0999 and sig[1] < 0.0999, sig
    with pytest.raises(ValueError, match="tilt_floor_share"):
        RefineConfig(tilt_floor_share=-1.0)


def test_the_degeneracy_area_bound_is_waived_from_area_waiver_share_on():
    """area_waiver_share (a live node parameter): a pair whose surface facing its weakest
    direction is under min_constraint m^2 is refused as degenerate unless that surface is at
    least area_waiver_share of the inlier surface. On a real scored pair of the VLP-16 town
    (the area bound raised above its own area so that the bound applies), a waiver just
    above its share refuses it and one just under accepts it."""
    from dataclasses import replace

    from regformer_ros.protocol import sensor_preset

    sim = Simulator(SimConfig(seed=8531, frames=12, sensor=sensor_preset("vlp16"),
                              scene="open", randomize=True))
    refiner = GeometricRefiner(RefineConfig())
    src, tgt = (refiner.preprocess(clean_points(sim.scan(k))) for k in (6, 5))
    reason, cand = refiner.check(src, tgt, sim.pair_gt(5, 6))
    assert reason == "" and cand.constraint_share > RefineConfig().min_constraint_share
    share = cand.constraint_share
    for waiver, refused in ((min(1.0, share * 1.05), True), (share * 0.95, False)):
        r = GeometricRefiner(replace(RefineConfig(), min_constraint=cand.constraint + 1.0,
                                     area_waiver_share=waiver))
        why = r.reject_reason(cand, covariance=False)
        assert bool(why) == refused and (not refused or "m^2 of surface" in why), why


def test_free_space_leaves_out_the_few_sectors_a_moving_car_fills():
    """The street of facades and poles, with a van (a 6 x 2 x 2.5 m box) that drove into
    the road between the two scans: under the true motion its returns lie where the other
    scan saw through, all within two azimuth sectors. The untrimmed fraction counts them;
    the default, trimming the 3 worst of 36 sectors, does not. A slide of the whole scene
    along the street stays in free space across many sectors, trimmed or not."""
    from regformer_ros.registration.refine import free_space_fraction, free_space_image

    rng = np.random.default_rng(3)
    world = _street(rng)
    car = np.c_[rng.uniform(10.0, 16.0, 8000), rng.uniform(-3.7, -1.7, 8000),
                rng.uniform(-1.7, 0.8, 8000)]
    tgt, src = _seen_from(world, 0.0), _seen_from(np.r_[world, car], 6.0)
    cfg = RefineConfig()
    img = free_space_image(tgt.astype(np.float64), cfg.free_space_cell_deg)

    def free(dx, trim):
        T = make_transform(None, [6.0 + dx, 0.0, 0.0])
        p = src @ T[:3, :3].T + T[:3, 3]
        return free_space_fraction(img, p, cfg.free_space_cell_deg, cfg.free_space_margin_m,
                                   cfg.free_space_margin_frac, trim)

    assert cfg.free_space_trim_sectors == 3
    assert free(0.0, 0) > cfg.max_free_space          # the van alone would reject the pair
    assert free(0.0, 3) < 0.02
    for dx in (-4.0, 4.0):
        assert free(dx, 3) > cfg.max_free_space, dx
    with pytest.raises(ValueError, match="free_space_trim_sectors"):
        RefineConfig(free_space_trim_sectors=36)
