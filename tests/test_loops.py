"""Loop closure: candidates along the path, verification by scan matching, gating of large corrections."""
from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np
import pytest

from cairn.bench.sim import drive_route, simulate_scan, square_room
from cairn.frontends.icp import IcpParams
from cairn.frontends.pose2d import between, compose, invert, wrap_angle
from cairn.frontends.submap import OrientedScan, orient_scan
from cairn.graph.config import LoopClosure
from cairn.graph.loops import CORRIDOR_ALONG_SIGMA_M, LoopCloser, LoopVerifier
from worlds import ROOM_LASER, ROOM_WALLS

LAP_M = 16.0                        # the square room's route: a 4 m square
KEYFRAME_PERIOD_S = 0.5             # 0.25 m or 0.5 rad between keyframes at the simulator's speeds
COVARIANCE_INFLATION = 25.0         # as ScanMatching's default

# Chain variance accumulated per metre driven (m^2/m, rad^2/m): a well-matched drive and a poor one
DRIFT_SMALL = np.array([1e-4, 1e-6])
DRIFT_LARGE = np.array([3e-3, 1e-4])
DRIFT_VAGUE = np.array([1e-2, 2e-4])      # a lap of it: a relative sigma of about 0.8 m

FAR_OFFSET_M, FAR_OFFSET_RAD = 0.8, np.radians(8.0)
NEAR_OFFSET = np.array([0.06, -0.05, np.radians(2.0)])


@dataclass(frozen=True)
class Keyframes:
    """Two laps of keyframes: true poses (n, 3) map frame, path (n,) m, scans in the base frame."""

    poses: np.ndarray
    path_m: np.ndarray
    scans: list[OrientedScan]

    def at_path(self, path_m: float) -> int:
        """The first keyframe at least ``path_m`` along the path."""
        return int(np.searchsorted(self.path_m, path_m))

    def drift_var(self, rate) -> np.ndarray:
        """(n, 2) chain variance growing linearly along the path."""
        return self.path_m[:, None] * np.asarray(rate)[None, :]


def oriented(points_laser: np.ndarray, angle_increment_rad: float) -> OrientedScan:
    """Matching points with normals, as the pipeline keeps them (laser at the base origin)."""
    return orient_scan(points_laser, angle_increment_rad, np.zeros(3), voxel_m=0.05)


@pytest.fixture(scope="module")
def laps() -> Keyframes:
    plan = square_room()
    poses = drive_route(plan.route, plan.closed, 200, KEYFRAME_PERIOD_S)
    rng = np.random.default_rng(0)
    scans = []
    for i, pose in enumerate(poses):
        scan = simulate_scan(plan.walls, pose, KEYFRAME_PERIOD_S * i, rng)
        scans.append(oriented(scan.points(), scan.angle_increment))
    steps = np.hypot(*np.diff(poses[:, :2], axis=0).T)
    path_m = np.concatenate([[0.0], np.cumsum(steps)])
    assert path_m[-1] > 2 * LAP_M
    return Keyframes(poses, path_m, scans)


def closer(**loop_options) -> LoopCloser:
    return LoopCloser(LoopClosure(**loop_options), IcpParams(), COVARIANCE_INFLATION)


def displaced(pose, direction_rad: float) -> np.ndarray:
    """``pose`` moved FAR_OFFSET_M towards ``direction_rad`` (its own frame) and turned FAR_OFFSET_RAD."""
    off = np.array([FAR_OFFSET_M * np.cos(direction_rad), FAR_OFFSET_M * np.sin(direction_rad), FAR_OFFSET_RAD])
    return compose(pose, off)


def shift_tail(poses: np.ndarray, start: int, at: int, at_estimate) -> np.ndarray:
    """Estimate whose keyframes from ``start`` on are moved rigidly so keyframe ``at`` sits at ``at_estimate``.

    Relative poses within the tail stay true: drift accumulated before the revisit.
    """
    correction = compose(np.asarray(at_estimate, float), invert(poses[at]))      # map frame
    est = poses.copy()
    est[start:] = compose(np.broadcast_to(correction, est[start:].shape), poses[start:])
    return est


def loop_error(m, laps: Keyframes) -> tuple[float, float]:
    """(position m, heading deg) error of a loop's measurement against the true relative pose."""
    e = m.measurement - between(laps.poses[m.j], laps.poses[m.k])
    return float(np.hypot(e[0], e[1])), float(np.degrees(abs(wrap_angle(e[2]))))


# Proposals

def test_propose_needs_distance_along_the_path(laps):
    drift = laps.drift_var(DRIFT_SMALL)
    lc = closer()
    min_path = lc.cfg.min_path_m
    # On the first side, every keyframe is nearby but recent
    assert lc.propose(laps.at_path(min_path - 1.0), laps.poses, laps.path_m, drift) is None
    # Across the room after 10 m: old enough keyframes exist, but none is near
    assert lc.propose(laps.at_path(10.0), laps.poses, laps.path_m, drift) is None
    assert lc.counters.candidates == 0

    # Back at the start on the second lap: the nearest old keyframe
    k = laps.at_path(LAP_M + 2.0)
    j = lc.propose(k, laps.poses, laps.path_m, drift)
    assert j is not None
    assert laps.path_m[j] <= laps.path_m[k] - min_path
    gap = np.hypot(*(laps.poses[:, :2] - laps.poses[k, :2]).T)
    eligible = laps.path_m <= laps.path_m[k] - min_path
    assert gap[j] == pytest.approx(gap[eligible].min()) and gap[j] < 0.2
    assert lc.counters.candidates == 1

    # The same revisit when the loop is shorter than min_path_m
    assert closer(min_path_m=LAP_M + 5.0).propose(k, laps.poses, laps.path_m, drift) is None


def test_uncertainty_widens_the_candidate_search(laps):
    # After 10 m the robot is 4 m from the first side: beyond the 3 m radius unless drift could explain it
    k = laps.at_path(10.0)
    assert closer().propose(k, laps.poses, laps.path_m, laps.drift_var(DRIFT_SMALL)) is None
    j = closer().propose(k, laps.poses, laps.path_m, laps.drift_var(4 * DRIFT_LARGE))
    assert j is not None and laps.path_m[j] <= laps.path_m[k] - LoopClosure().min_path_m


# Verification

@pytest.mark.parametrize("direction_deg", [0, 90, 180, 270])
def test_verify_recovers_a_revisit_from_a_far_guess_when_drift_is_large(laps, direction_deg):
    drift = laps.drift_var(DRIFT_LARGE)
    k = laps.at_path(LAP_M + 3.0)
    est = laps.poses.copy()
    est[k] = displaced(laps.poses[k], np.radians(direction_deg))
    lc = closer()
    j = lc.propose(k, est, laps.path_m, drift)
    assert j is not None
    m = lc.verify(j, k, est, laps.poses, drift, laps.scans, laps.scans[k])
    assert m is not None, lc.last_reason
    assert (m.j, m.k) == (j, k)
    np.testing.assert_allclose(m.guess, between(est[j], est[k]))
    dist_m, angle_deg = loop_error(m, laps)
    assert dist_m < 0.03 and angle_deg < 1.0, f"off by {dist_m:.3f} m, {angle_deg:.2f} deg"
    assert m.covariance.shape == (3, 3) and np.all(np.linalg.eigvalsh(m.covariance) > 0)
    assert lc.counters.verified == 1 and lc.counters.rejected == 0


def test_verify_refines_a_near_guess_when_drift_is_small(laps):
    drift = laps.drift_var(DRIFT_SMALL)
    k = laps.at_path(LAP_M + 3.0)
    est = laps.poses.copy()
    est[k] = compose(laps.poses[k], NEAR_OFFSET)
    lc = closer()
    j = lc.propose(k, est, laps.path_m, drift)
    m = lc.verify(j, k, est, laps.poses, drift, laps.scans, laps.scans[k])
    assert m is not None, lc.last_reason
    dist_m, angle_deg = loop_error(m, laps)
    assert dist_m < 0.03 and angle_deg < 1.0, f"off by {dist_m:.3f} m, {angle_deg:.2f} deg"
    assert lc.counters.verified == 1


def test_a_local_map_the_verifier_dropped_is_made_again_the_same(laps):
    """The verifier keeps only a few local maps (a session's child process holds it for as long
    as it runs); one it dropped gives the same match, to the last digit, when made again."""
    drift = laps.drift_var(DRIFT_LARGE)
    k = laps.at_path(LAP_M + 3.0)
    est = laps.poses.copy()
    est[k] = displaced(laps.poses[k], 0.0)
    lc = closer()
    j = lc.propose(k, est, laps.path_m, drift)
    job = lc.prepare(j, k, est, laps.poses, drift, laps.scans, laps.scans[k])
    first = lc.verifier.run(job)
    assert first.match is not None, first.reason

    others = [int(o) for o in np.linspace(1, k - 20, LoopVerifier.MAX_CACHED_MAPS + 2).astype(int) if o != j]
    assert len(set(others)) > LoopVerifier.MAX_CACHED_MAPS
    for o in others:
        lc.verifier.run(lc.prepare(o, k, est, laps.poses, drift, laps.scans, laps.scans[k]))
        assert lc.verifier.cached_maps <= LoopVerifier.MAX_CACHED_MAPS

    again = lc.verifier.run(job)
    assert again.match is not None, again.reason
    np.testing.assert_array_equal(again.match.measurement, first.match.measurement)
    np.testing.assert_array_equal(again.match.covariance, first.match.covariance)


def test_a_scan_from_another_building_is_rejected_and_paces_retries(laps):
    drift = laps.drift_var(DRIFT_SMALL)
    k = laps.at_path(LAP_M + 3.0)
    lc = closer()
    j = lc.propose(k, laps.poses, laps.path_m, drift)
    rng = np.random.default_rng(0)
    elsewhere = simulate_scan(ROOM_WALLS, ROOM_LASER, 0.0, rng)
    source = oriented(elsewhere.points(), elsewhere.angle_increment)
    assert lc.verify(j, k, laps.poses, laps.poses, drift, laps.scans, source) is None
    assert lc.counters.rejected == 1 and lc.counters.verified == 0
    # After a failure the next keyframe is not searched again, the one after is
    assert lc.propose(k + 1, laps.poses, laps.path_m, drift) is None
    assert lc.propose(k + lc.cfg.retry_after_failure, laps.poses, laps.path_m, drift) is not None


# Gating

def verified_loop(lc: LoopCloser, k: int, est: np.ndarray, drift: np.ndarray, laps: Keyframes):
    j = lc.propose(k, est, laps.path_m, drift)
    assert j is not None, f"no candidate for keyframe {k}"
    m = lc.verify(j, k, est, laps.poses, drift, laps.scans, laps.scans[k])
    assert m is not None, lc.last_reason
    return m


def near_revisit(laps: Keyframes) -> tuple[int, np.ndarray]:
    """A keyframe 3 m into lap 2 and an estimate whose lap 2 sits NEAR_OFFSET off there."""
    k = laps.at_path(LAP_M + 3.0)
    return k, shift_tail(laps.poses, laps.at_path(LAP_M), k, compose(laps.poses[k], NEAR_OFFSET))


def test_a_loop_that_agrees_with_the_estimate_is_accepted_at_once(laps):
    drift = laps.drift_var(DRIFT_SMALL)
    k, est = near_revisit(laps)
    lc = closer()
    m = verified_loop(lc, k, est, drift, laps)
    assert lc.gate(m, est, drift) == [m]
    c = lc.counters
    assert (c.candidates, c.verified, c.accepted, c.pending, c.rejected) == (1, 1, 1, 0, 0)
    # Right after a loop the next few keyframes are not searched
    for later in range(k + 1, k + lc.cfg.skip_after_loop):
        assert lc.propose(later, est, laps.path_m, drift) is None
    assert lc.propose(k + lc.cfg.skip_after_loop, est, laps.path_m, drift) is not None


def test_a_small_correction_of_a_vague_estimate_waits_for_a_second_loop(laps):
    # The estimate happens to be close (NEAR_OFFSET), but after a poorly matched drive it is too
    # uncertain to tell this match from a look-alike a few metres off: it vouches for nothing
    drift = laps.drift_var(DRIFT_VAGUE)
    k1, est = near_revisit(laps)
    lc = closer()
    m1 = verified_loop(lc, k1, est, drift, laps)
    correction = m1.measurement - m1.guess
    assert np.hypot(*correction[:2]) < lc.cfg.confirm_m and abs(correction[2]) < lc.cfg.confirm_rad
    assert lc.gate(m1, est, drift) == []
    assert (lc.counters.accepted, lc.counters.pending) == (0, 1)
    # A second loop whose cycle with the first closes: both go in
    m2 = verified_loop(lc, k1 + 6, est, drift, laps)
    assert [(m.j, m.k) for m in lc.gate(m2, est, drift)] == [(m1.j, k1), (m2.j, k1 + 6)]


def test_a_large_correction_waits_for_a_second_loop_that_closes_the_cycle(laps):
    drift = laps.drift_var(DRIFT_LARGE)
    k1 = laps.at_path(LAP_M + 3.0)
    k2 = k1 + 6                                           # 1.5 m further on
    # Drift since the start of lap 2 has moved the estimate 0.8 m and 8 degrees off
    est = shift_tail(laps.poses, laps.at_path(LAP_M), k1, displaced(laps.poses[k1], np.radians(45.0)))
    lc = closer()
    m1 = verified_loop(lc, k1, est, drift, laps)
    correction = m1.measurement - m1.guess
    assert np.hypot(*correction[:2]) > lc.cfg.confirm_m
    assert lc.gate(m1, est, drift) == []
    assert (lc.counters.accepted, lc.counters.pending) == (0, 1)

    m2 = verified_loop(lc, k2, est, drift, laps)
    assert m2.j != m1.j
    accepted = lc.gate(m2, est, drift)
    assert [(m.j, m.k) for m in accepted] == [(m1.j, k1), (m2.j, k2)]
    for m in accepted:
        dist_m, angle_deg = loop_error(m, laps)
        assert dist_m < 0.03 and angle_deg < 1.0
    assert (lc.counters.accepted, lc.counters.pending, lc.counters.verified) == (2, 0, 2)


def test_loops_that_disagree_are_not_accepted(laps):
    drift = laps.drift_var(DRIFT_LARGE)
    k1 = laps.at_path(LAP_M + 3.0)
    k2, k3 = k1 + 6, k1 + 12
    est = shift_tail(laps.poses, laps.at_path(LAP_M), k1, displaced(laps.poses[k1], np.radians(45.0)))
    lc = closer()
    m1 = verified_loop(lc, k1, est, drift, laps)
    assert lc.gate(m1, est, drift) == []
    # A second match aliased 0.6 m sideways (more than consistency_m): the cycle through both stays open
    m2 = verified_loop(lc, k2, est, drift, laps)
    wrong = replace(m2, measurement=m2.measurement + np.array([0.0, 0.6, 0.0]))
    assert lc.gate(wrong, est, drift) == []
    assert (lc.counters.accepted, lc.counters.pending) == (0, 2)

    # A third, correct loop confirms the first; the aliased one stays out
    m3 = verified_loop(lc, k3, est, drift, laps)
    accepted = lc.gate(m3, est, drift)
    assert [(m.j, m.k) for m in accepted] == [(m1.j, k1), (m3.j, k3)]
    assert (lc.counters.accepted, lc.counters.pending) == (2, 1)


# Corridors

CORRIDOR_WALLS = np.array([[-40.0, -1.0, 40.0, -1.0], [-40.0, 1.0, 40.0, 1.0]])   # 2 m wide, ends out of range
DRIFT_CORRIDOR = np.array([2e-5, 1e-7])   # the estimate is trusted to a few decimetres: ICP from it


@pytest.fixture(scope="module")
def corridor() -> Keyframes:
    """Two passes east along a bare corridor, 30 m of path between them (driven elsewhere)."""
    one = np.column_stack([np.arange(-8.0, 8.0, 0.25), np.zeros(64), np.zeros(64)])
    poses = np.vstack([one, one])
    path_m = np.concatenate([0.25 * np.arange(64), 46.0 + 0.25 * np.arange(64)])
    rng = np.random.default_rng(1)
    scans = []
    for pose in poses:
        scan = simulate_scan(CORRIDOR_WALLS, pose, 0.0, rng, max_range_m=8.0)
        scans.append(oriented(scan.points(), scan.angle_increment))
    return Keyframes(poses, path_m, scans)


def corridor_loop(corridor: Keyframes, offset=(0.2, 0.1, np.radians(1.5)), drift_rate=DRIFT_CORRIDOR,
                  **loop_options):
    """Verify the second pass's keyframe at x = 0 from an estimate ``offset`` off (along, across, heading;
    by default 0.2 m, 0.1 m and 1.5°), the estimate's uncertainty growing at ``drift_rate``."""
    k = 64 + 32
    est = corridor.poses.copy()
    est[k] = compose(corridor.poses[k], np.asarray(offset, float))
    drift = corridor.drift_var(drift_rate)
    lc = closer(**loop_options)
    j = lc.propose(k, est, corridor.path_m, drift)
    assert j is not None and j < 64
    return lc, lc.verify(j, k, est, corridor.poses, drift, corridor.scans, corridor.scans[k])


def test_a_corridor_loop_corrects_across_and_in_heading_but_not_along(corridor):
    lc, m = corridor_loop(corridor)
    assert m is not None and m.corridor, lc.last_reason
    assert lc.counters.corridor == 1
    truth = between(corridor.poses[m.j], corridor.poses[m.k])
    # Across (y) and in heading the match found the truth; along (x) it kept the estimate's guess
    assert abs(m.measurement[1] - truth[1]) < 0.02
    assert abs(np.degrees(wrap_angle(m.measurement[2] - truth[2]))) < 0.3
    assert m.measurement[0] == pytest.approx(m.guess[0], abs=0.005)
    assert abs(m.guess[0] - truth[0]) > 0.15
    # ... and says so: no information along the corridor, centimetres across it
    evals, evecs = np.linalg.eigh(m.covariance)
    assert np.sqrt(evals[-1]) > CORRIDOR_ALONG_SIGMA_M and abs(evecs[0, -1]) > 0.999   # along x
    cross_sigma = np.sqrt(m.covariance[1, 1] - m.covariance[0, 1] ** 2 / m.covariance[0, 0])  # y, x given
    assert cross_sigma < 0.05 and np.sqrt(evals[1]) < 0.05
    # The gate judges it on what it measured: the 0.2 m along-track offset is not a "large correction"
    assert lc.gate(m, corridor.poses, corridor.drift_var(DRIFT_CORRIDOR)) == [m]


def corridor_search(corridor: Keyframes, **loop_options):
    """A wide search: the estimate vague, and 2 m along, 0.5 m across and 5° off."""
    return corridor_loop(corridor, (2.0, 0.5, np.radians(5.0)), DRIFT_VAGUE, **loop_options)


def test_a_wide_search_in_a_bare_corridor_closes_the_loop_in_heading_only(corridor):
    """A wide search could slide anywhere along the corridor, and across it into a parallel one: the
    loop corrects the heading and keeps the estimate's translation, with no information on it."""
    lc, m = corridor_search(corridor)
    assert m is not None and m.corridor, lc.last_reason
    assert lc.counters.ill_conditioned == 1
    truth = between(corridor.poses[m.j], corridor.poses[m.k])
    assert abs(np.degrees(wrap_angle(m.measurement[2] - truth[2]))) < 0.5
    assert abs(np.degrees(wrap_angle(m.guess[2] - truth[2]))) > 4.0
    np.testing.assert_allclose(m.measurement[:2], m.guess[:2])
    assert np.sqrt(np.linalg.eigvalsh(m.covariance[:2, :2])[0]) > CORRIDOR_ALONG_SIGMA_M
    assert np.degrees(np.sqrt(m.covariance[2, 2])) < 1.0


def test_wide_corridor_searches_can_be_switched_off(corridor):
    lc, m = corridor_search(corridor, corridor_searches=False)
    assert m is None and "conditioning" in lc.last_reason
    assert (lc.counters.ill_conditioned, lc.counters.corridor) == (1, 0)


def test_corridor_loops_can_be_switched_off(corridor):
    lc, m = corridor_loop(corridor, corridor_loops=False)
    assert m is None and "cond" in lc.last_reason
    assert (lc.counters.rejected, lc.counters.corridor) == (1, 0)


def test_a_corridor_loop_leaves_the_drift_along_the_corridor_as_it_was(corridor):
    # After a drive long enough for the estimate to be vague, a loop that pins both axes makes the
    # next ones certain (their uncertainty runs from it); a corridor loop pins nothing along the
    # corridor, so the next loop still has to wait for confirmation
    lc, m = corridor_loop(corridor)
    vague = corridor.drift_var(DRIFT_VAGUE)
    later = replace(m, j=m.j + 8, k=m.k + 8, measurement=m.guess.copy(), corridor=False)
    assert lc.gate(m, corridor.poses, corridor.drift_var(DRIFT_CORRIDOR)) == [m]
    assert lc.gate(later, corridor.poses, vague) == []
    assert lc.counters.pending == 1

    lc = closer()
    pinned = replace(m, corridor=False)
    assert lc.gate(pinned, corridor.poses, corridor.drift_var(DRIFT_CORRIDOR)) == [pinned]
    assert lc.gate(later, corridor.poses, vague) == [later]


def test_a_rack_seen_from_the_next_aisle_does_not_close_a_loop_onto_its_far_face():
    """A back-to-back rack (12 m by 1.2 m) between two aisles: keyframes in the south aisle map its
    south face; a keyframe in the north aisle sees its north face. With the estimate 1.2 m south of
    the truth (the rack's depth), that face lands exactly on the mapped one: nearest neighbours
    align the two, and only their normals -- each towards the laser that saw it -- tell them apart."""
    depth = 1.2
    rack = np.array([[0, 0, 12, 0], [12, 0, 12, depth], [12, depth, 0, depth], [0, depth, 0, 0]], float)
    south = np.column_stack([np.arange(2.0, 10.01, 0.25), np.full(33, -1.5), np.full(33, np.pi / 2)])
    north = np.array([[6.0, depth + 1.5, -np.pi / 2]])
    poses = np.vstack([south, north])
    rng = np.random.default_rng(5)
    scans = [oriented(s.points(), s.angle_increment)
             for s in (simulate_scan(rack, p, 0.0, rng, max_range_m=8.0) for p in poses)]
    k, j = len(poses) - 1, 16                              # j: the south keyframe across from k
    estimate = poses.copy()
    estimate[k, 1] -= depth
    drift = np.zeros((len(poses), 2))
    drift[k] = [0.003, 1e-5]                               # a window of 0.3 m: ICP from the estimate
    aliased = closer(oriented_matching=False).verify(j, k, estimate, poses, drift, scans, scans[k])
    assert aliased is not None                             # the north face on the south one, 1.2 m off
    np.testing.assert_allclose(compose(poses[j], aliased.measurement)[:2], estimate[k, :2], atol=0.02)
    assert closer(oriented_matching=True).verify(j, k, estimate, poses, drift, scans, scans[k]) is None
