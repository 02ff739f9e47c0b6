"""The pose-graph backend: iSAM2 on a square loop, batch re-optimisation, marginals."""
from __future__ import annotations

import gtsam
import numpy as np
import pytest
from gtsam.symbol_shorthand import X

from cairn.frontends.pose2d import between, compose
from cairn.graph.backend import PoseGraph, gauss_newton
from cairn.graph.errors import GraphError

SIGMAS = np.array([0.05, 0.05, np.radians(2.0)])   # x m, y m, theta rad per step
STEP_INFO = np.diag(1.0 / SIGMAS ** 2)
LOOP_INFO = np.diag(1.0 / np.array([0.01, 0.01, np.radians(0.5)]) ** 2)


def square_loop(side_steps: int = 4) -> np.ndarray:
    """True poses of a 4 m square driven in 1 m steps, turning left at each corner; back at the start."""
    steps = [np.array([1.0, 0.0, 0.0])] * (side_steps - 1) + [np.array([1.0, 0.0, np.pi / 2])]
    poses = [np.zeros(3)]
    for _ in range(4):
        for s in steps:
            poses.append(compose(poses[-1], s))
    return np.array(poses)


def noisy_odometry(truth: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Measured increments (n-1, 3): the true ones plus SIGMAS noise and a turning bias."""
    inc = between(truth[:-1], truth[1:])
    return inc + rng.normal(0.0, 1.0, inc.shape) * SIGMAS + np.array([0.0, 0.0, 0.02])


def chain_graph(increments: np.ndarray, step_info: np.ndarray = STEP_INFO) -> tuple[PoseGraph, np.ndarray]:
    """Graph of dead-reckoned keyframes joined by the increments; returns it and the dead reckoning."""
    graph = PoseGraph()
    dead = [np.zeros(3)]
    graph.add_first(dead[0])
    for inc in increments:
        dead.append(compose(dead[-1], inc))
        j = graph.add_next(dead[-1])
        graph.add_between(j - 1, j, inc, step_info, "odometry")
        graph.update()
    return graph, np.array(dead)


@pytest.fixture
def closed_square():
    rng = np.random.default_rng(0)
    truth = square_loop()
    increments = noisy_odometry(truth, rng)
    graph, dead = chain_graph(increments)
    loop = np.zeros(3)                      # the last pose is the first again
    graph.add_between(0, truth.shape[0] - 1, loop, LOOP_INFO, "loop")
    graph.update(extra_iterations=2)
    return graph, truth, dead, increments, loop


def test_isam2_closes_the_loop(closed_square):
    graph, truth, dead, _, loop = closed_square
    est = graph.poses()
    assert est.shape == truth.shape
    end_gap_dead = np.hypot(*(dead[-1, :2] - dead[0, :2]))
    end_gap = np.hypot(*(est[-1, :2] - est[0, :2]))
    assert end_gap_dead > 0.5                       # the odometry alone does not close
    assert end_gap < 0.05
    err_dead = np.hypot(*(dead[:, :2] - truth[:, :2]).T).max()
    err = np.hypot(*(est[:, :2] - truth[:, :2]).T).max()
    assert err < 0.3 * err_dead
    np.testing.assert_allclose(graph.pose(5), est[5])


def fresh_levenberg_marquardt(increments, loop, prior_sigmas=(1e-3, 1e-3, 1e-4)) -> np.ndarray:
    """The same problem built directly in GTSAM and solved by LM from the dead reckoning."""
    g = gtsam.NonlinearFactorGraph()
    init = gtsam.Values()
    g.add(gtsam.PriorFactorPose2(X(0), gtsam.Pose2(0, 0, 0), gtsam.noiseModel.Diagonal.Sigmas(np.array(prior_sigmas))))
    pose = np.zeros(3)
    init.insert(X(0), gtsam.Pose2(*pose))
    step = gtsam.noiseModel.Gaussian.Information(STEP_INFO)
    for i, inc in enumerate(increments):
        g.add(gtsam.BetweenFactorPose2(X(i), X(i + 1), gtsam.Pose2(*inc), step))
        pose = compose(pose, inc)
        init.insert(X(i + 1), gtsam.Pose2(*pose))
    g.add(gtsam.BetweenFactorPose2(X(0), X(len(increments)), gtsam.Pose2(*loop),
                                   gtsam.noiseModel.Gaussian.Information(LOOP_INFO)))
    params = gtsam.LevenbergMarquardtParams()
    params.setRelativeErrorTol(1e-12)
    params.setAbsoluteErrorTol(1e-12)
    result = gtsam.LevenbergMarquardtOptimizer(g, init, params).optimize()
    return np.array([[result.atPose2(X(i)).x(), result.atPose2(X(i)).y(), result.atPose2(X(i)).theta()]
                     for i in range(len(increments) + 1)])


def test_batch_reoptimisation_matches_a_fresh_solver(closed_square):
    graph, _, _, increments, loop = closed_square
    graph.reoptimise_batch()
    expected = fresh_levenberg_marquardt(increments, loop)
    np.testing.assert_allclose(graph.poses(), expected, atol=1e-5)
    assert graph.batch_optimisations == 1
    # and iSAM2 keeps working after the restart
    j = graph.add_next(compose(graph.pose(graph.size - 1), [1.0, 0.0, 0.0]))
    graph.add_between(j - 1, j, [1.0, 0.0, 0.0], STEP_INFO, "odometry")
    graph.update()
    np.testing.assert_allclose(between(graph.pose(j - 1), graph.pose(j)), [1.0, 0.0, 0.0], atol=1e-6)


def test_incremental_estimate_is_near_the_batch_optimum(closed_square):
    graph, _, _, increments, loop = closed_square
    expected = fresh_levenberg_marquardt(increments, loop)
    np.testing.assert_allclose(graph.poses()[:, :2], expected[:, :2], atol=0.01)


def test_marginal_covariances_grow_along_an_open_chain():
    rng = np.random.default_rng(0)
    truth = square_loop()[:9]
    graph, _ = chain_graph(noisy_odometry(truth, rng))
    covs = graph.marginal_covariances()
    assert covs.shape == (9, 3, 3)
    pos_var = covs[:, 0, 0] + covs[:, 1, 1]
    heading_var = covs[:, 2, 2]
    assert np.all(np.diff(pos_var) > 0) and np.all(np.diff(heading_var) > 0)
    for c in covs:
        assert np.all(np.linalg.eigvalsh(c) > 0)
    # heading variance adds up step by step (prior is tiny)
    assert heading_var[-1] == pytest.approx(8 * SIGMAS[2] ** 2, rel=0.05)
    np.testing.assert_allclose(graph.marginal_covariance(8), covs[8], rtol=1e-6)


def test_loop_closure_shrinks_the_far_end_uncertainty(closed_square):
    graph, truth, _, increments, _ = closed_square
    open_graph, _ = chain_graph(increments)
    far = truth.shape[0] // 2 + 2
    closed_var = np.trace(graph.marginal_covariances()[far][:2, :2])
    open_var = np.trace(open_graph.marginal_covariances()[far][:2, :2])
    assert closed_var < 0.7 * open_var
    end = truth.shape[0] - 1
    assert np.trace(graph.marginal_covariances()[end]) < 0.1 * np.trace(open_graph.marginal_covariances()[end])


def test_records_and_first_pose_rules():
    graph = PoseGraph()
    assert graph.poses().shape == (0, 3) and graph.marginal_covariances().shape == (0, 3, 3)
    graph.add_first([1.0, 2.0, 0.5])
    with pytest.raises(GraphError):
        graph.add_first([0.0, 0.0, 0.0])
    j = graph.add_next([2.0, 2.0, 0.5])
    graph.add_between(0, j, [1.0, 0.0, 0.0], STEP_INFO, "odometry", robust=True)
    graph.update()
    assert graph.size == 2
    (rec,) = graph.records
    assert (rec.i, rec.j, rec.kind, rec.robust) == (0, 1, "odometry", True)
    np.testing.assert_allclose(graph.pose(0), [1.0, 2.0, 0.5], atol=1e-6)
    np.testing.assert_allclose(graph.pose(1), compose([1.0, 2.0, 0.5], [1.0, 0.0, 0.0]), atol=1e-6)


def test_gauss_newton_reaches_levenberg_marquardts_optimum_with_python_factors(closed_square):
    _, _, _, increments, loop = closed_square
    expected = fresh_levenberg_marquardt(increments, loop)
    # The same problem, its loop as a Python CustomFactor (the batch's path for line and spot factors)
    g, init = gtsam.NonlinearFactorGraph(), gtsam.Values()
    g.add(gtsam.PriorFactorPose2(X(0), gtsam.Pose2(), gtsam.noiseModel.Diagonal.Sigmas([1e-3, 1e-3, 1e-4])))
    init.insert(X(0), gtsam.Pose2())
    pose = np.zeros(3)
    step = gtsam.noiseModel.Gaussian.Information(STEP_INFO)
    for i, inc in enumerate(increments):
        g.add(gtsam.BetweenFactorPose2(X(i), X(i + 1), gtsam.Pose2(*inc), step))
        pose = compose(pose, inc)
        init.insert(X(i + 1), gtsam.Pose2(*pose))
    measured, n = gtsam.Pose2(*loop), len(increments)

    def loop_error(this, values, jacobians):
        a, b = values.atPose2(this.keys()[0]), values.atPose2(this.keys()[1])
        h_a, h_b = np.zeros((3, 3), order="F"), np.zeros((3, 3), order="F")
        rel = a.between(b, h_a, h_b)
        error = gtsam.Pose2.Logmap(measured.between(rel))
        if jacobians is not None:    # first order near the optimum: Logmap's Jacobian ~ identity
            jacobians[0], jacobians[1] = h_a, h_b
        return error

    g.add(gtsam.CustomFactor(gtsam.noiseModel.Gaussian.Information(LOOP_INFO), [X(0), X(n)], loop_error))
    result = gauss_newton(g, init)
    got = np.array([[result.atPose2(X(i)).x(), result.atPose2(X(i)).y(), result.atPose2(X(i)).theta()]
                    for i in range(n + 1)])
    np.testing.assert_allclose(got, expected, atol=1e-4)
    assert g.error(result) < 1e-3 * g.error(init)


def two_laps_with_loops(rng: np.random.Generator, wrong_first: int, right: int):
    """Two laps of the square; lap 2's poses 1.. loop back to lap 1's. The first ``wrong_first``
    loops are look-alikes 0.6 m off along the side; the next ``right`` ones are true. After each
    loop the graph is asked which loops it contradicts (as the pipeline does). Returns the graph,
    the truth, and the (i, j) of the wrong and of the right loops."""
    lap = square_loop()
    truth = np.concatenate([lap, lap[1:]])
    # scan-matched steps: 2 cm and 0.3 degrees
    sigmas = np.array([0.02, 0.02, np.radians(0.3)])
    inc = between(truth[:-1], truth[1:])
    graph, _ = chain_graph(inc + rng.normal(0.0, 1.0, inc.shape) * sigmas, np.diag(1.0 / sigmas ** 2))
    n = lap.shape[0] - 1                                  # poses per lap
    wrong, right_loops = [], []
    for k in range(1, 1 + wrong_first + right):
        i, j = k, n + k
        measured = between(truth[i], truth[j])
        if k <= wrong_first:
            measured = measured + np.array([0.6, 0.0, 0.0])
            wrong.append((i, j))
        else:
            right_loops.append((i, j))
        graph.add_between(i, j, measured, LOOP_INFO, "loop", robust=True)
        graph.update(extra_iterations=2)
        graph.retract_outlier_loops(inlier_chi2=16.3)
    return graph, truth, wrong, right_loops


def test_look_alike_loops_that_bent_the_map_are_retracted_once_right_ones_outnumber_them():
    graph, truth, wrong, right = two_laps_with_loops(np.random.default_rng(1), wrong_first=2, right=6)
    in_graph = {(r.i, r.j) for r in graph.records if r.kind == "loop"}
    assert in_graph == set(right)          # the wrong ones are out; right ones retracted early are back
    assert sorted(graph.retracted_loops()) == wrong
    errors = np.hypot(*(graph.poses()[:, :2] - truth[:, :2]).T)
    assert errors.max() < 0.15            # the chain noise of 2 cm a step over the unlooped part


def test_without_contradiction_every_loop_stays():
    graph, _, _, right = two_laps_with_loops(np.random.default_rng(1), wrong_first=0, right=6)
    assert {(r.i, r.j) for r in graph.records if r.kind == "loop"} == set(right)
    assert graph.retracted_loops() == []
