"""X1SMSM: correspondence-free scan-to-map-scan matching for panoramic 2D scans (seed 004 §5).

Given a real scan, a way to ray-cast map-scans from a stored map, and a pose guess,
X1SMSM corrects the guess with the first DFT coefficient of the range signals only:

* orientation (§5.1): θ' = θ + ∠R1 − ∠V1 (eq. 13), evaluated on 2^ν map-scans cast
  γ/2^ν apart (one oversampled cast, interleaved), the candidate kept by the least
  CAER (eq. 15) after one rehearsed position correction (Fig. 5);
* position (§5.2): the control law l[k+1] = l[k] + u[k] (eqs. 16-18), with u the
  first DFT coefficient X1 of the range difference turned into the map frame;
* the rehearsal (Fig. 5) reads the candidates' map-scans off the oversampled cast (they
  share its position; linear interpolation over beams γ/2^ν apart), so a one-step
  correction casts 1 + (2^ν + 1) + 1 scans, not 2^ν more;
* the joint loop (§5.3, Fig. 4): repeat until the pose stops moving, then raise ν;
  past ν_max stop if CAER/Ns is within a few range-noise sigmas, otherwise (and
  whenever the estimate leaves the map or wanders off) restart from a random pose
  around the guess (recovery);
* not in the seed: a short pattern search on CAER (eq. 15) from the answer
  (:func:`caer_descent`, ``descent_start_m = 0`` turns it off). Under map noise the
  position law's fixed point drifts where few rays constrain a direction (along a
  corridor); CAER still ranks the true pose lower. With it ``cairn bench x1smsm``
  reduces the error in >= 98 % of cases at every σR, σM (without: 96.7 % at σM 0.05 m,
  σR 0.03 m).

Frames and units: poses (x m, y m, θ rad) of the sensor in the map frame; beam
angles in the sensor frame, rad; ranges m. A map-scan function takes poses (k, 3)
and beam angles (n,) and returns ranges (k, n), ``max_range_m`` where nothing was met
(see :mod:`cairn.frontends.raycast`).

Non-panoramic scans (the 180° CARMEN scans): :func:`close_scan` lays them on the
panoramic beam grid and fills the unseen sector with an arc of the smaller of the
two extreme ranges, as seed 004 §6.1 closes its environments; every map-scan is
closed the same way, and the unseen rays are left out of the position law and of
CAER (they carry no information about the pose).
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable

import numpy as np

from cairn.frontends.errors import FrontendError
from cairn.frontends.pose2d import wrap_angle

MapScanFn = Callable[[np.ndarray, np.ndarray], np.ndarray]   # poses (k, 3), angles (n,) -> ranges (k, n), m
InsideFn = Callable[[np.ndarray], bool]                      # (3,) pose -> inside the mapped free space


@dataclass(frozen=True)
class X1smsmParams:
    """Tuning of X1SMSM; defaults are seed 004 §6.1's (ν from 2 to 4 as its authors' code, I = 2, εδp = 1e-5)."""

    max_range_m: float = 30.0            # sensor's maximum range; longer or missing ranges are "no return"
    nu_min: int = 2                      # 2^ν map-scans per orientation correction
    nu_max: int = 4
    position_iterations: int = 2         # I, position control steps per one-step pose correction
    rehearsal_iterations: int = 1        # position steps rehearsed per orientation candidate (Fig. 5)
    eps_pose: float = 1e-5               # εδp: a smaller pose change raises ν
    max_steps_per_level: int = 20        # one-step corrections at one ν at most
    xy_bound_m: float = 0.2              # expected |initial error| in x and y; recovery samples within it
    theta_bound_rad: float = math.pi / 4
    sigma_real_m: float = 0.05           # σ̂R, σ̂V: noise estimates for the terminal condition
    sigma_map_m: float = 0.0
    terminal_sigmas: float = 1.5         # terminal: CAER / Ns <= k * (σ̂R + σ̂V) + floor (§6.1)
    terminal_floor_m: float = 0.01
    max_recoveries: int = 6              # restarts before giving up (then: the least-CAER pose seen)
    inclusion_factor: float = 3.0        # position law uses rays with |ΔS| <= factor * median |ΔS| (0: all)
    inclusion_floor_m: float = 0.05      # ... but never a bound below this
    descent_start_m: float = 0.16        # CAER pattern search on the answer: first step (0: off, the bare seed)
    descent_stop_m: float = 0.01         # ... and the step it stops below
    descent_rad_per_m: float = 0.5       # heading step per position step of the search


@dataclass(frozen=True)
class X1smsmResult:
    """Outcome of one match.

    pose        (3,) corrected sensor pose, map frame (x m, y m, θ rad)
    caer_m      CAER (eq. 15) at ``pose``: Σ |S_R − S_V| over the rays used, m
    mean_abs_m  CAER per ray used, m (compare with the range noise)
    iterations  one-step pose corrections run (all restarts)
    map_scans   map-scans cast (an oversampled cast counts 2^ν)
    recoveries  restarts from a random pose around the guess
    converged   the terminal condition held at ``pose``
    """

    pose: np.ndarray
    caer_m: float
    mean_abs_m: float
    iterations: int
    map_scans: int
    recoveries: int
    converged: bool


def map_scan_function(raycaster, max_range_m: float) -> MapScanFn:
    """A map-scan function over anything with ``cast(poses, angles_rad, max_range_m)`` (frontends.raycast)."""
    return lambda poses, angles: raycaster.cast(poses, angles, max_range_m).ranges


# The finest panoramic grid a scan is laid on (the service's largest scan has 8,192 beams)
MAX_PANORAMIC_BEAMS = 8192


def close_scan(ranges, angle_min_rad: float, angle_increment_rad: float, max_range_m: float):
    """A partial scan laid on the panoramic beam grid, its unseen sector closed (seed 004 §6.1).

    ranges (m,) m, beam i at angle_min + i * increment, laser frame. Returns
    (ranges (N,), angles (N,) rad, seen (N,) bool) with N = round(2π / increment).
    """
    r = np.asarray(ranges, dtype=float).reshape(-1)
    if not abs(angle_increment_rad) >= 2 * math.pi / MAX_PANORAMIC_BEAMS:
        raise FrontendError(f"an angle increment of {angle_increment_rad} rad lays more than {MAX_PANORAMIC_BEAMS} "
                            "beams on the circle")
    n = int(round(2 * math.pi / angle_increment_rad))
    if r.size > n or abs(n * angle_increment_rad - 2 * math.pi) > 1e-6 * n:
        raise FrontendError(f"{r.size} beams {angle_increment_rad} rad apart do not lie on a panoramic grid")
    angles = angle_min_rad + angle_increment_rad * np.arange(n)
    seen = np.zeros(n, bool)
    seen[: r.size] = True
    full = np.full(n, max_range_m)
    full[: r.size] = np.where(np.isfinite(r) & (r > 0), np.minimum(r, max_range_m), max_range_m)
    return _close(full[None], seen)[0], angles, seen


def _close(scans: np.ndarray, seen: np.ndarray | None) -> np.ndarray:
    """Scans (k, n) with their unseen rays set to the smaller of the two extreme seen ranges (§6.1 arc)."""
    if seen is None:
        return scans
    idx = np.flatnonzero(seen)
    fill = np.minimum(scans[:, idx[0]], scans[:, idx[-1]])
    out = scans.copy()
    out[:, ~seen] = fill[:, None]
    return out


class _Problem:
    """The real scan and map of one match, with the DFT kernels and the map-scan counter."""

    def __init__(self, ranges, angles, map_scan_fn: MapScanFn, params: X1smsmParams, seen):
        a = np.asarray(angles, dtype=float).reshape(-1)
        n = a.size
        step = np.diff(a)
        if n < 8 or not np.allclose(step, 2 * math.pi / n, atol=1e-6):
            raise FrontendError(f"X1SMSM needs a panoramic scan with uniform beams (n beams 2π/n apart), "
                                f"got {n} beams spanning {a[-1] - a[0] if n else 0:.4f} rad; see close_scan")
        r = np.asarray(ranges, dtype=float).reshape(-1)
        if r.shape != (n,):
            raise FrontendError(f"ranges {r.shape} and angles ({n},) differ")
        self.n, self.angles, self.params, self.fn = n, a, params, map_scan_fn
        self.gamma = 2 * math.pi / n
        self.seen = None if seen is None else np.asarray(seen, bool).reshape(n)
        self.max_range = params.max_range_m
        self.valid_real = np.isfinite(r) & (r > 0) & (r < self.max_range)
        if self.seen is not None:
            self.valid_real &= self.seen
        self.real = np.where(self.valid_real, r, self.max_range)
        if self.seen is not None:
            self.real = _close(self.real[None], self.seen)[0]
        # e^{-i 2π n / Ns} as two real kernels: X1 = S·cos − i S·sin
        self.kernel = np.stack([np.cos(2 * math.pi * np.arange(n) / n), np.sin(2 * math.pi * np.arange(n) / n)], 1)
        self.r1_angle = float(self.first_coefficient_angle(self.real[None])[0])   # ∠R1, eq. (7)
        self._fine_angles: dict[int, np.ndarray] = {}
        self.scans_cast = 0

    def first_coefficient_angle(self, scans: np.ndarray) -> np.ndarray:
        """∠X1 (k,) of scans (k, n), X1 = Σ_n S[n] e^{-i 2πn/Ns}."""
        re_im = scans @ self.kernel
        return np.arctan2(-re_im[:, 1], re_im[:, 0])

    def cast(self, poses: np.ndarray, angles: np.ndarray | None = None) -> np.ndarray:
        angles = self.angles if angles is None else angles
        scans = np.asarray(self.fn(poses, angles), dtype=float).reshape(poses.shape[0], angles.size)
        self.scans_cast += poses.shape[0] * angles.size // self.n
        return np.minimum(np.where(np.isfinite(scans), scans, self.max_range), self.max_range)

    def usable(self, virtual: np.ndarray) -> np.ndarray:
        """Rays (k, n) both scans saw within range."""
        return self.valid_real[None] & (virtual < self.max_range)

    def caer(self, virtual: np.ndarray) -> np.ndarray:
        """CAER (k,), eq. (15): Σ_n |S_R[n] − S_V[n]| over rays both saw, ranges capped at max range (§7.2)."""
        diff = np.abs(self.real[None] - virtual)
        return np.where(self.seen[None], diff, 0.0).sum(axis=1) if self.seen is not None else diff.sum(axis=1)

    def position_step(self, poses: np.ndarray, virtual: np.ndarray) -> np.ndarray:
        """Poses (k, 3) moved by the control law, eqs. (16)-(18).

        X1 = Σ (S_R − S_V) e^{-i 2πn/Ns} (eq. 18) turned by the beam angles into the map
        frame; with the first beam at −π this is eq. (17)'s u = [cos θ, sin θ; sin θ, −cos θ]
        [X1r, X1i] / Ns. Written for any first-beam angle: u = −(1/Ns) Σ Δd_n (cos φ_n, sin φ_n),
        φ_n the world angle of beam n. Rays either scan missed contribute nothing.
        """
        usable = self.usable(virtual)
        diff = np.where(usable, self.real[None] - virtual, 0.0)
        if self.params.inclusion_factor > 0:
            # Rays across a depth discontinuity differ by metres and would swamp X1: like the
            # authors' code, leave out differences beyond an inclusion bound (here robust: a
            # multiple of the median absolute difference)
            med = np.nanmedian(np.where(usable, np.abs(diff), np.nan), axis=1) if not usable.all() \
                else np.median(np.abs(diff), axis=1)
            bound = np.maximum(self.params.inclusion_factor * np.nan_to_num(med), self.params.inclusion_floor_m)
            diff = np.where(np.abs(diff) <= bound[:, None], diff, 0.0)
        phi = poses[:, 2:3] + self.angles[None]
        out = poses.copy()
        out[:, 0] -= (diff * np.cos(phi)).sum(axis=1) / self.n
        out[:, 1] -= (diff * np.sin(phi)).sum(axis=1) / self.n
        return out

    def orientation_candidates(self, pose: np.ndarray, nu: int) -> tuple[np.ndarray, float, np.ndarray]:
        """2^ν orientation candidates (eq. 13 on each oversampled map-scan), the CAER at ``pose``, the fine scan.

        One cast of Ns·2^ν beams γ/2^ν apart; beams k, k + 2^ν, ... form the map-scan from
        θ + kγ/2^ν (§5.1), whose candidate is θ + kγ/2^ν + ∠R1 − ∠V1^k. The fine scan
        (Ns·2^ν,) is returned so the rehearsal can read map-scans at the candidates from it.
        """
        m = 2 ** nu
        fine_angles = self._fine_angles.get(m)
        if fine_angles is None:
            fine_angles = self._fine_angles[m] = self.angles[0] + (self.gamma / m) * np.arange(self.n * m)
        fine = self.cast(pose[None], fine_angles)[0]
        scans = _close(fine.reshape(self.n, m).T, self.seen)              # (m, n): row k from θ + kγ/m
        v1_angle = self.first_coefficient_angle(scans)
        thetas = pose[2] + (self.gamma / m) * np.arange(m) + self.r1_angle - v1_angle
        caer_here = float(self.caer(scans[:1])[0])                        # row 0 is the scan from pose itself
        cands = np.repeat(pose[None], m, axis=0)
        cands[:, 2] = wrap_angle(thetas)
        return cands, caer_here, fine

    def rotated_scans(self, fine: np.ndarray, theta0: float, thetas: np.ndarray) -> np.ndarray:
        """Map-scans (k, n) from the fine scan's position at headings ``thetas`` (k,), read off the fine scan.

        The fine scan was cast from heading θ0 with beams γ/2^ν apart; a map-scan from the same
        position at heading θ has beam i at world angle θ + a_i, i.e. fine-scan angle θ − θ0 + a_i:
        linear interpolation over the (periodic) fine beam grid, no further ray casting.
        """
        m = fine.size // self.n
        step = self.gamma / m
        pos = (wrap_angle(thetas - theta0)[:, None] / step + m * np.arange(self.n)[None]) % fine.size
        lo = np.floor(pos).astype(np.int64)
        frac = pos - lo
        a, b = fine[lo % fine.size], fine[(lo + 1) % fine.size]
        # Across a depth jump interpolation invents a wall in between: take the nearer fine beam there
        jump = np.abs(a - b) > self.params.inclusion_floor_m
        out = np.where(jump, np.where(frac < 0.5, a, b), a + frac * (b - a))
        return _close(out, self.seen)

    def correct_position(self, poses: np.ndarray, iterations: int, first_scans: np.ndarray | None = None) -> np.ndarray:
        """``iterations`` steps of eqs. (16)-(18); ``first_scans`` (k, n): the map-scans from ``poses`` if known."""
        for i in range(iterations):
            scans = first_scans if i == 0 and first_scans is not None else self._closed(self.cast(poses))
            poses = self.position_step(poses, scans)
        return poses

    def _closed(self, scans: np.ndarray) -> np.ndarray:
        return _close(scans, self.seen)

    def scans_and_caer(self, poses: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Closed map-scans (k, n) from poses (k, 3) and their CAER (k,)."""
        scans = self._closed(self.cast(poses))
        return scans, self.caer(scans)

    def caer_at(self, poses: np.ndarray) -> np.ndarray:
        return self.scans_and_caer(poses)[1]

    @property
    def rays_used(self) -> int:
        return int(self.seen.sum()) if self.seen is not None else self.n

    def terminal_bound_m(self) -> float:
        p = self.params
        return p.terminal_sigmas * (p.sigma_real_m + p.sigma_map_m) + p.terminal_floor_m


def one_step_pose_correction(problem: _Problem, pose: np.ndarray, nu: int, memory: np.ndarray | None):
    """Fig. 5: orientation candidates (+ the best pose so far), rehearsed position correction, least CAER wins.

    Returns (new pose, the winning candidate's rehearsed pose, its CAER, CAER at ``pose``).
    """
    # Orientation correction, eq. (13), on 2^ν map-scans
    cands, caer_here, fine = problem.orientation_candidates(pose, nu)
    # The candidates share pose's position: their map-scans come from the fine scan (cast once)
    scans = problem.rotated_scans(fine, pose[2], cands[:, 2])
    if memory is not None:
        cands = np.vstack([cands, memory[None]])
        scans = np.vstack([scans, problem._closed(problem.cast(memory[None]))])
    # Rehearse the position correction and rank by CAER, eq. (15)
    rehearsed = problem.correct_position(cands, problem.params.rehearsal_iterations, scans)
    rehearsed_scans, caers = problem.scans_and_caer(rehearsed)
    best = int(np.argmin(caers))
    # Position correction proper, eqs. (16)-(18), from the winner (its map-scan is already cast)
    new = problem.correct_position(rehearsed[best:best + 1], problem.params.position_iterations,
                                   rehearsed_scans[best:best + 1])[0]
    return new, rehearsed[best], float(caers[best]), caer_here


def x1smsm_match(ranges, angles_rad, map_scan_fn: MapScanFn, pose_guess, params: X1smsmParams = X1smsmParams(),
                 *, seen=None, inside_fn: InsideFn | None = None,
                 rng: np.random.Generator | None = None) -> X1smsmResult:
    """Correct ``pose_guess`` (3,) so that map-scans from it match the real scan (seed 004 §5.3, Fig. 4).

    ranges     (n,) real scan, m; beams at ``angles_rad`` (n,) = a0 + 2π i / n, sensor frame
    map_scan_fn(poses (k, 3), angles (n,)) -> ranges (k, n) m, ``max_range_m`` where nothing is met
    seen       (n,) bool, the beams the sensor really has (from :func:`close_scan`); None: all
    inside_fn  pose (3,) -> bool, whether it lies in the map's free space (recovery when not)
    rng        draws the recovery restarts (default: seeded, so a match is repeatable)
    """
    problem = _Problem(ranges, angles_rad, map_scan_fn, params, seen)
    rng = np.random.default_rng(0) if rng is None else rng
    guess = np.asarray(pose_guess, dtype=float).reshape(3)
    bound = problem.terminal_bound_m()
    pose, nu, steps, recoveries, iterations = guess.copy(), params.nu_min, 0, 0, 0
    memory, memory_caer = None, math.inf
    thetas_at_level: list[float] = []
    finals: list[tuple[float, np.ndarray]] = []
    while True:
        new, rehearsed, rehearsed_caer, caer_here = one_step_pose_correction(problem, pose, nu, memory)
        iterations += 1
        steps += 1
        # Keep the least-CAER pose seen as the memory candidate (Fig. 5, "in practice")
        if caer_here < memory_caer:
            memory, memory_caer = pose.copy(), caer_here
        if rehearsed_caer < memory_caer:
            memory, memory_caer = rehearsed.copy(), rehearsed_caer
        lost = _wandered_off(new, guess, params) or (inside_fn is not None and not inside_fn(new))
        if not lost:
            moved = float(np.linalg.norm([new[0] - pose[0], new[1] - pose[1], wrap_angle(new[2] - pose[2])]))
            # The orientation revisits an earlier value at this ν: a cycle, no more to gain here
            cycled = any(abs(wrap_angle(new[2] - t)) < 1e-5 for t in thetas_at_level[:-1])
            thetas_at_level.append(float(new[2]))
            pose = new
            if moved < params.eps_pose or cycled or steps >= params.max_steps_per_level:
                nu, steps, thetas_at_level = nu + 1, 0, []
            if nu <= params.nu_max:
                continue
            # Termination: CAER per ray within a few noise sigmas (§6.1)
            caer = float(problem.caer_at(pose[None])[0])
            finals.append((caer, pose.copy()))
            if caer / problem.rays_used <= bound:
                pose, caer = caer_descent(problem, pose, caer)
                return _result(problem, pose, caer, iterations, recoveries, True)
        if recoveries >= params.max_recoveries:
            break
        # Recovery: a new estimate around the supplied guess, sampling reset (Fig. 4)
        recoveries += 1
        pose = _sample_around(guess, params, rng, inside_fn)
        nu, steps, thetas_at_level = params.nu_min, 0, []
        memory, memory_caer = None, math.inf
    # Nothing met the terminal condition: the least-CAER pose tried, the guess included
    finals.append((float(problem.caer_at(guess[None])[0]), guess))
    caer, pose = min(finals, key=lambda f: f[0])
    pose, caer = caer_descent(problem, pose, caer)
    return _result(problem, pose, caer, iterations, recoveries, caer / problem.rays_used <= bound)


_COMPASS = np.array([[1, 0], [1, 1], [0, 1], [-1, 1], [-1, 0], [-1, -1], [0, -1], [1, -1]], float)


def caer_descent(problem: _Problem, pose: np.ndarray, caer: float) -> tuple[np.ndarray, float]:
    """Pattern search of the position on CAER (eq. 15) from X1SMSM's answer, step halving.

    The position law's fixed point drifts under map noise where few rays constrain a
    direction (the far ends of a corridor); CAER, the seed's own alignment measure, still
    ranks the true position lower there (§5.3). Eight compass neighbours per step.
    """
    p = problem.params
    if p.descent_start_m <= 0:
        return pose, caer
    step = p.descent_start_m
    pose = pose.copy()
    while step >= p.descent_stop_m:
        cands = np.repeat(pose[None], len(_COMPASS) + 2, axis=0)
        cands[:-2, :2] += step * _COMPASS / np.linalg.norm(_COMPASS, axis=1, keepdims=True)
        cands[-2:, 2] += np.array([step, -step]) * p.descent_rad_per_m
        caers = problem.caer_at(cands)
        best = int(np.argmin(caers))
        if caers[best] < caer:
            pose, caer = cands[best], float(caers[best])
        else:
            step /= 2
    return pose, caer


def _wandered_off(pose: np.ndarray, guess: np.ndarray, params: X1smsmParams) -> bool:
    """Farther from the guess than twice the expected initial error (the authors' divergence check)."""
    return bool(abs(pose[0] - guess[0]) > 2 * params.xy_bound_m or abs(pose[1] - guess[1]) > 2 * params.xy_bound_m
                or abs(wrap_angle(pose[2] - guess[2])) > 2 * params.theta_bound_rad)


def _sample_around(guess: np.ndarray, params: X1smsmParams, rng: np.random.Generator,
                   inside_fn: InsideFn | None, tries: int = 100) -> np.ndarray:
    half = np.array([params.xy_bound_m, params.xy_bound_m, params.theta_bound_rad])
    for _ in range(tries):
        pose = guess + rng.uniform(-half, half)
        pose[2] = wrap_angle(pose[2])
        if inside_fn is None or inside_fn(pose):
            return pose
    return guess.copy()


def _result(problem: _Problem, pose, caer: float, iterations: int, recoveries: int, converged: bool) -> X1smsmResult:
    pose = np.array([pose[0], pose[1], wrap_angle(pose[2])], dtype=float)
    return X1smsmResult(pose=pose, caer_m=caer, mean_abs_m=caer / problem.rays_used, iterations=iterations,
                        map_scans=problem.scans_cast, recoveries=recoveries, converged=bool(converged))


def rank_hypotheses(ranges, angles_rad, map_scan_fn: MapScanFn, hypotheses, max_range_m: float, *,
                    seen=None, align_orientation: bool = True, chunk: int = 256) -> tuple[np.ndarray, np.ndarray]:
    """Pose hypotheses (h, 3) ranked by CAER against the real scan, best first (seed 004 §8).

    With ``align_orientation`` each hypothesis first takes the orientation of eq. (13)
    (one extra map-scan each), so a right place with a wrong heading is not ranked last.
    Returns (hypotheses (h, 3) in rank order, their CAER (h,) m).
    """
    hyp = np.asarray(hypotheses, dtype=float).reshape(-1, 3).copy()
    problem = _Problem(ranges, angles_rad, map_scan_fn, X1smsmParams(max_range_m=max_range_m), seen)
    caers = np.empty(hyp.shape[0])
    for s in range(0, hyp.shape[0], chunk):
        block = hyp[s:s + chunk]
        scans = problem._closed(problem.cast(block))
        if align_orientation:
            block[:, 2] = wrap_angle(block[:, 2] + problem.r1_angle - problem.first_coefficient_angle(scans))
            scans = problem._closed(problem.cast(block))
        hyp[s:s + chunk] = block
        caers[s:s + chunk] = problem.caer(scans)
    order = np.argsort(caers, kind="stable")
    return hyp[order], caers[order]


def global_localise(ranges, angles_rad, map_scan_fn: MapScanFn, hypotheses, params: X1smsmParams = X1smsmParams(),
                    *, top: int = 5, seen=None, inside_fn: InsideFn | None = None) -> X1smsmResult:
    """Seed 004 §8: rank hypotheses by CAER, register the ``top`` best with X1SMSM, keep the least CAER."""
    return register_hypotheses(ranges, angles_rad, map_scan_fn, hypotheses, params, top=top, seen=seen,
                               inside_fn=inside_fn)[0]


def register_hypotheses(ranges, angles_rad, map_scan_fn: MapScanFn, hypotheses, params: X1smsmParams = X1smsmParams(),
                        *, top: int = 5, seen=None, inside_fn: InsideFn | None = None) -> list[X1smsmResult]:
    """The ``top`` hypotheses of least CAER, each registered by X1SMSM; least CAER first."""
    ranked, _ = rank_hypotheses(ranges, angles_rad, map_scan_fn, hypotheses, params.max_range_m, seen=seen)
    results = [x1smsm_match(ranges, angles_rad, map_scan_fn, h, params, seen=seen, inside_fn=inside_fn,
                            rng=np.random.default_rng(i)) for i, h in enumerate(ranked[:top])]
    return sorted(results, key=lambda r: r.caer_m)
