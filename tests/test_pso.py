"""PSO alignment to a line map (seed 000 §3.3): fitness eq. 16, the swarm, the local comparison, the bench."""
from __future__ import annotations

import json
import math

import numpy as np
import pytest

from cairn.clients.cli import main
from cairn.frontends.line_association import LineMap
from cairn.frontends.lines import transform_segment
from cairn.frontends.pso import AlignmentProblem, LocalMethod, PsoParams, local_align, pso_align, pso_minimise
from cairn.frontends.pose2d import wrap_angle
from test_lines import ROOMS, polygon_walls, scan_segments

SUCCESS_M = 0.05
SUCCESS_RAD = math.radians(1.0)


def four_segment_case(rng: np.random.Generator):
    """A map of the rectangle's four walls from one pose, and a second scan's problem at another pose."""
    vertices, map_pose = ROOMS["rectangle"]
    walls = polygon_walls(vertices)
    line_map = LineMap()
    line_map.observe([transform_segment(s, map_pose) for s in scan_segments(walls, map_pose, rng)], None, map_pose)
    true_pose = np.array([3.4, 2.2, 1.2])
    segs = scan_segments(walls, true_pose, rng)
    # Associate at the true pose (as a converged tracker would), then forget the pose
    ids = line_map.observe([transform_segment(s, true_pose) for s in segs], None, true_pose)
    problem = AlignmentProblem.from_association(segs, line_map.landmarks, ids)
    assert len(problem) == 4
    return problem, true_pose


def pose_ok(pose, truth) -> bool:
    return (np.hypot(*(pose[:2] - truth[:2])) < SUCCESS_M
            and abs(float(wrap_angle(pose[2] - truth[2]))) < SUCCESS_RAD)


def test_fitness_is_eq16_smallest_at_the_true_pose_and_vectorised():
    problem, truth = four_segment_case(np.random.default_rng(0))
    at_truth = problem.fitness(truth)
    assert at_truth < 0.01 * 2 * len(problem)                        # within noise: < 1 cm per endpoint
    offsets = np.array([[0.1, 0, 0], [0, -0.1, 0], [0, 0, 0.05], [0.2, 0.1, -0.1]])
    values = problem.fitness(truth + offsets)
    assert np.all(values > at_truth)
    np.testing.assert_allclose(values, [problem.fitness(p) for p in truth + offsets])
    # A pure shift of 0.1 m along x moves every endpoint 0.1 |cos α| from its line
    expected = at_truth + 0.1 * 2 * np.abs(np.cos(problem.lines[:, 1])).sum()
    assert values[0] == pytest.approx(expected, abs=0.02)


def test_pso_finds_the_known_pose_from_a_perturbed_guess():
    problem, truth = four_segment_case(np.random.default_rng(1))
    guess = truth + np.array([0.35, -0.3, math.radians(12.0)])
    swarm = pso_align(problem, guess, np.random.default_rng(0))
    local = local_align(problem, guess, LocalMethod.nelder_mead)   # same guess, for the record
    assert pose_ok(swarm.pose, truth), swarm
    assert swarm.fitness <= problem.fitness(guess)
    assert local.evaluations > 0 and np.isfinite(local.fitness)


def test_pso_is_deterministic_for_a_seed():
    problem, truth = four_segment_case(np.random.default_rng(2))
    guess = truth + np.array([-0.2, 0.25, math.radians(-8.0)])
    a = pso_align(problem, guess, np.random.default_rng(42))
    b = pso_align(problem, guess, np.random.default_rng(42))
    c = pso_align(problem, guess, np.random.default_rng(43))
    np.testing.assert_array_equal(a.pose, b.pose)
    assert a.fitness == b.fitness and a.evaluations == b.evaluations
    assert not np.array_equal(a.pose, c.pose)


def test_the_swarm_searches_globally_where_nelder_mead_stops_in_a_local_minimum():
    def rastrigin(x):
        x = np.atleast_2d(x)
        return 10 * x.shape[1] + (x ** 2 - 10 * np.cos(2 * np.pi * x)).sum(axis=1)

    start = np.array([3.0, -3.0])
    best, value, _, _ = pso_minimise(rastrigin, start - 4.0, start + 4.0, np.random.default_rng(0),
                                     PsoParams(n_particles=40, max_iterations=200), seed_position=start)
    assert value < 1e-3 and np.all(np.abs(best) < 0.01)
    from scipy.optimize import minimize

    local = minimize(lambda x: float(rastrigin(x)[0]), start, method="Nelder-Mead")   # deterministic
    assert local.fun > 1.0


def test_inputs_are_checked():
    from cairn.frontends.errors import FrontendError

    with pytest.raises(FrontendError, match="endpoints must be"):
        AlignmentProblem(np.zeros((3, 2)), np.zeros((3, 2)))
    with pytest.raises(FrontendError, match="lines must be"):
        AlignmentProblem(np.zeros((3, 2, 2)), np.zeros((2, 2)))


def test_cairn_bench_pso_prints_a_table_and_ends_with_a_json_line(capsys):
    assert main(["bench", "pso", "--trials", "20", "--seed", "0"]) == 0
    lines = capsys.readouterr().out.strip().splitlines()
    assert any("Nelder-Mead" in line for line in lines[:-1])
    summary = json.loads(lines[-1])
    assert set(summary["success_rate"]) == {"2", "4", "7"}
    for k in ("2", "4", "7"):
        assert set(summary["success_rate"][k]) == {"pso", "Nelder-Mead"}
        assert all(0.0 <= v <= 1.0 for v in summary["success_rate"][k].values())
        assert all(v > 0.0 for v in summary["mean_time_ms"][k].values())
    assert summary["trials"] == 20
