"""GNC over the folded pose graph, and the vectorised SE(2) pieces it stands on."""
from __future__ import annotations

import gtsam
import numpy as np
from gtsam.symbol_shorthand import X

from cairn.frontends.pose2d import compose
from cairn.graph.loop_outliers import Constraint, between_chi2, fold_chain, loop_inliers, pose2_logmap


def test_logmap_is_gtsams():
    poses = np.random.default_rng(0).uniform(-3.0, 3.0, (200, 3))
    poses[:5, 2] = 0.0                       # the small-angle branch
    expected = np.array([gtsam.Pose2.Logmap(gtsam.Pose2(*p)) for p in poses])
    np.testing.assert_allclose(pose2_logmap(poses), expected, atol=1e-12)


def test_chi2_is_gtsams_between_factor_error():
    rng = np.random.default_rng(1)
    poses = rng.uniform(-5.0, 5.0, (10, 3))
    values = gtsam.Values()
    for k, p in enumerate(poses):
        values.insert(X(k), gtsam.Pose2(*p))
    i, j = rng.integers(0, 10, (2, 20))
    z = rng.uniform(-2.0, 2.0, (20, 3))
    a = rng.normal(0.0, 1.0, (20, 3, 3))
    info = a @ a.transpose(0, 2, 1) + np.eye(3)
    expected = []
    for k in range(20):
        f = gtsam.BetweenFactorPose2(X(i[k]), X(j[k]), gtsam.Pose2(*z[k]), gtsam.noiseModel.Gaussian.Information(info[k]))
        r = np.asarray(f.unwhitenedError(values))
        expected.append(r @ info[k] @ r)
    np.testing.assert_allclose(between_chi2(i, j, z, info, poses), expected, rtol=1e-9, atol=1e-9)


def test_a_folded_chain_carries_the_compounded_covariance():
    """Sampling the chain's errors and composing: the spread of the end pose is the folded covariance."""
    rng = np.random.default_rng(2)
    steps = np.column_stack([rng.uniform(0.3, 0.8, 6), rng.uniform(-0.2, 0.2, 6), rng.uniform(-0.5, 0.5, 6)])
    covs = np.array([m @ m.T + np.diag([1e-4, 1e-4, 1e-5]) for m in rng.normal(0.0, 0.02, (6, 3, 3))])
    total, cov = fold_chain(steps, covs)
    expected = gtsam.Pose2()
    for z in steps:
        expected = expected.compose(gtsam.Pose2(*z))
    np.testing.assert_allclose(total, [expected.x(), expected.y(), expected.theta()], atol=1e-12)
    # 8000 chains at once: each step, then its error drawn in the step's tangent space (Expmap)
    pose = np.zeros((8000, 3))
    for z, c in zip(steps, covs):
        errors = rng.multivariate_normal(np.zeros(3), c, size=len(pose))
        pose = compose(compose(pose, np.broadcast_to(z, pose.shape)), _expmap(errors))
    samples = [gtsam.Pose2.Logmap(expected.between(gtsam.Pose2(*p))) for p in pose]
    np.testing.assert_allclose(np.cov(np.array(samples).T), cov, atol=0.03 * np.abs(cov).max())


def _expmap(xi: np.ndarray) -> np.ndarray:
    """SE(2) exponential (k, 3) of tangent vectors (vx, vy, ω) (k, 3), as gtsam.Pose2.Expmap."""
    vx, vy, w = xi.T
    small = np.abs(w) < 1e-9
    ws = np.where(small, 1.0, w)
    a, b = np.where(small, 1.0, np.sin(ws) / ws), np.where(small, 0.0, (1.0 - np.cos(ws)) / ws)
    return np.column_stack([a * vx - b * vy, b * vx + a * vy, w])


def test_the_sampling_expmap_is_gtsams():
    xi = np.random.default_rng(3).normal(0.0, [0.3, 0.3, 1.0], (20, 3))
    xi[0, 2] = 0.0
    np.testing.assert_allclose(_expmap(xi), [[(p := gtsam.Pose2.Expmap(v)).x(), p.y(), p.theta()] for v in xi],
                               atol=1e-12)


def _square_run(laps: int = 2, side: int = 10):
    """A square of ``side`` m driven ``laps`` times, a keyframe per metre: its poses and sequential edges."""
    corners = np.array([[0.0, 0.0], [side, 0.0], [side, side], [0.0, side]])
    poses = np.array([[*(corners[s] + k * (corners[(s + 1) % 4] - corners[s]) / side), s * np.pi / 2]
                      for _ in range(laps) for s in range(4) for k in range(side)])
    poses[:, 2] = (poses[:, 2] + np.pi) % (2 * np.pi) - np.pi
    info = np.diag([1e4, 1e4, 1e5])
    chain = []
    for k in range(len(poses) - 1):
        c, s = np.cos(poses[k, 2]), np.sin(poses[k, 2])
        d = poses[k + 1, :2] - poses[k, :2]
        rel = np.array([c * d[0] + s * d[1], -s * d[0] + c * d[1],
                        (poses[k + 1, 2] - poses[k, 2] + np.pi) % (2 * np.pi) - np.pi])
        chain.append(Constraint(k, k + 1, rel, info))
    return poses, chain


def test_gnc_takes_out_the_loop_the_others_contradict():
    poses, chain = _square_run()
    n = len(poses)
    info = np.diag([400.0, 400.0, 4000.0])
    loops = [Constraint(k, k + n // 2, np.zeros(3), info) for k in range(0, n // 2, 3)]    # same place, next lap
    wrong = Constraint(5, 5 + n // 2, np.array([1.5, -0.8, 0.3]), info)                     # a look-alike place
    inlier, moved = loop_inliers(poses, (poses[0], np.array([1e-3, 1e-3, 1e-4])), chain, loops + [wrong], 16.3)
    assert inlier[:-1].all() and not inlier[-1]
    np.testing.assert_allclose(moved, poses, atol=1e-6)     # the right loops agree with the poses already
