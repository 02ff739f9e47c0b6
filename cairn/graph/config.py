"""Typed per-session configuration. SI units, radians; every field has a default.

Nested plain pydantic models under one root, :class:`SessionConfig`; unknown
fields are refused so a typo is an error, not a silently ignored option.
"""
from __future__ import annotations

from enum import Enum

from pydantic import BaseModel, ConfigDict, Field, model_validator

from cairn.frontends.fusion import CiCriterion
from cairn.frontends.spots import PinholeCamera, SpotError, SpotLaser, SpotRig


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid")


class Pose2DConfig(_Strict):
    x: float = Field(0.0, description="m")
    y: float = Field(0.0, description="m")
    theta: float = Field(0.0, description="rad, counter-clockwise")


class OdometryNoise(_Strict):
    """Motion-dependent increment noise (Probabilistic Robotics' alpha model).

    sigma_trans = alpha1*|d| + alpha2*|dθ| + floor_trans_m,
    sigma_rot   = alpha3*|dθ| + alpha4*|d| + floor_rot_rad.
    Used when an odometry message carries no covariance.
    """

    alpha1: float = Field(0.10, ge=0, description="m of translation sigma per m travelled")
    alpha2: float = Field(0.02, ge=0, description="m of translation sigma per rad turned")
    alpha3: float = Field(0.10, ge=0, description="rad of rotation sigma per rad turned")
    alpha4: float = Field(0.05, ge=0, description="rad of rotation sigma per m travelled")
    floor_trans_m: float = Field(0.005, ge=0)
    floor_rot_rad: float = Field(0.002, ge=0)


class WheelConfig(_Strict):
    """Differential-drive geometry and noise, for sessions that send raw wheel ticks (and IMU yaw rate)."""

    wheel_diameter_m: float = Field(0.2, gt=0)
    ticks_per_revolution: float = Field(1024.0, gt=0)
    track_width_m: float = Field(0.5, gt=0, description="distance between the wheels' contact points")
    sigma_wheel_frac: float = Field(
        0.05, ge=0, description="per-wheel distance noise: its sigma after 1 m, as a fraction of it; the variance grows "
                                "with the distance (a random walk), whatever the message rate")
    sigma_wheel_floor_m: float = Field(0.0005, ge=0, description="per-wheel distance noise floor per message")
    sigma_yaw_rate_rad_s: float = Field(0.005, ge=0, description="IMU yaw-rate white noise")
    sigma_slip_frac: float = Field(
        0.1, ge=0, description="sideways slip (not in the ideal model): its sigma after 1 m, as a fraction, a random walk")
    use_imu_yaw: bool = Field(True, description="take heading change from the IMU when its stream covers the interval")


class MotionLimits(_Strict):
    """How fast the robot can move: odometry that jumps further between two messages is a new start of
    its frame (reset, or the robot carried), not motion."""

    max_speed_mps: float = Field(10.0, gt=0, description="m/s")
    max_turn_rate_rad_s: float = Field(10.0, gt=0, description="rad/s")
    jump_slack_m: float = Field(0.5, ge=0, description="allowed beyond max_speed_mps between two messages")
    jump_slack_rad: float = Field(0.5, ge=0)
    jump_sigma_m: float = Field(1.0, gt=0, description="the motion across a jump: its sigma in position, m")
    jump_sigma_rad: float = Field(0.5, gt=0, description="and in heading, rad")


class FusionMode(str, Enum):
    """How the edge between consecutive keyframes is formed."""

    ci = "ci"              # Covariance Intersection of odometry and scan matching (seed 000)
    icp = "icp"            # scan matching only (odometry is the initial guess)
    odometry = "odometry"  # odometry only; scans are mapped but not matched (no loops, no line landmarks)


class ScanMatching(_Strict):
    max_range_m: float = Field(
        80.0, gt=0, description="beams beyond are ignored for matching; every return by default: in a long "
                                "corridor the far end wall is the only constraint along it")
    min_range_m: float = Field(0.1, ge=0)
    voxel_m: float = Field(0.05, gt=0, description="downsampling cell of the matched scan")
    max_iterations: int = Field(40, ge=1, le=500)
    max_correspondence_m: float = Field(0.5, gt=0, description="association gate of the first iterations")
    min_correspondence_m: float = Field(0.1, gt=0, description="association gate the schedule shrinks to")
    range_sigma_m: float = Field(0.02, gt=0, description="laser range noise, for the ICP covariance")
    submap_keyframes: int = Field(
        8, ge=1, le=200, description="recent keyframes in the local map")
    min_travel_m: float = Field(
        0.05, ge=0, description="a scan that moved less than this (and min_turn_rad) since the last matched one, "
                                "and makes no keyframe, is placed by odometry from it: a fast lidar's scans are "
                                "not all matched")
    min_turn_rad: float = Field(0.05, ge=0)
    min_inlier_ratio: float = Field(0.15, ge=0, le=1, description="below it a match is rejected")
    max_rmse_m: float = Field(0.08, gt=0, description="above it a match is rejected")
    basin_check_m: float = Field(0.1, gt=0, description="a match this far from the odometry guess is re-checked near it")
    basin_check_rad: float = Field(0.035, gt=0)
    warm_start_sigma_rad: float = Field(
        0.1, gt=0, description="odometry heading sigma above which a correlative warm start is tried too")
    warm_start_max_m: float = Field(1.0, gt=0, description="largest half-width of the warm-start search")
    warm_start_max_rad: float = Field(1.0, gt=0)
    warm_start_on_failure_m: float = Field(0.5, gt=0, description="smallest warm-start window once ICP has failed")
    warm_start_on_failure_rad: float = Field(1.0, gt=0)
    odometry_gate_chi2: float = Field(
        21.1, gt=0, description="a match whose increment is further from the odometry than this Mahalanobis "
                                "distance (odometry covariance, 3 dof, ~99.99 %) is refined near the guess or refused")
    recovery: bool = Field(
        False, description="Costa et al.'s recovery from local minima: a match whose quality index (mean squared "
                           "residual of its correspondences) exceeds recovery_quality_m2 is restarted from six "
                           "perturbed guesses and the best kept. Off by default: on the exact-truth worlds it "
                           "fires where far returns are noisy, not in wrong minima, and helps no world beyond "
                           "seed noise (docs/benchmarks.md)")
    recovery_quality_m2: float = Field(4e-4, gt=0, description="the paper's threshold on the quality index, m²")
    min_support: float = Field(
        10.0, ge=0, description="pairs needed along a direction before its information counts in full "
                                "(fewer: a corridor's few door frames; 0 = off)")
    covariance_inflation: float = Field(
        25.0, ge=1,
        description="variance factor on Censi's covariance: neighbouring beams' errors are correlated, "
                    "so the independent-noise closed form is optimistic",
    )


class Keyframes(_Strict):
    min_distance_m: float = Field(0.25, ge=0)
    min_rotation_rad: float = Field(0.25, ge=0)
    min_interval_s: float = Field(0.0, ge=0)
    reuse: bool = Field(
        True, description="in a place already mapped, with the estimate certain enough, scans hang off the old "
                          "keyframes instead of making new ones, so the map grows with the building, not with the "
                          "time driven (graph.revisit)")
    reuse_distance_m: float = Field(0.5, gt=0, description="an old keyframe this near a would-be keyframe is reused")
    reuse_rotation_rad: float = Field(0.5, gt=0, description="and turned by no more than this")
    reuse_map_radius_m: float = Field(4.0, gt=0, description="keyframes this near an old keyframe make its local map")
    reuse_map_keyframes: int = Field(12, ge=1, le=200, description="at most this many, the nearest")


class LoopClosure(_Strict):
    enabled: bool = True
    min_path_m: float = Field(6.0, gt=0, description="only keyframes at least this far back along the path")
    search_radius_m: float = Field(3.0, gt=0, description="candidate keyframes within this of the estimate")
    local_map_keyframes: int = Field(5, ge=0, description="keyframes each side of the candidate in its local map")
    wide_local_map_keyframes: int = Field(15, ge=0, description="the same, for searches wider than 1.5 m")
    min_inlier_ratio: float = Field(0.4, ge=0, le=1)
    max_rmse_m: float = Field(0.03, gt=0)
    oriented_matching: bool = Field(
        False, description="verification pairs a point only with map points that saw the same side of a surface: "
                           "the front of a rack or a thick wall never aligns with its back (on: racks and shelving; "
                           "off: a thin wall's two faces may close a loop through it)")
    min_window_m: float = Field(0.3, gt=0, description="smallest correlative search half-width")
    icp_basin_m: float = Field(0.4, gt=0, description="within this uncertainty ICP alone is trusted to converge")
    icp_basin_rad: float = Field(0.12, gt=0)
    icp_first_m: float = Field(1.0, gt=0, description="up to this uncertainty ICP from the estimate is tried first")
    icp_first_rad: float = Field(0.2, gt=0)
    skip_after_loop: int = Field(2, ge=1, description="keyframes to wait after an accepted loop before the next search")
    retry_after_failure: int = Field(2, ge=1, description="keyframes to wait after a failed verification")
    max_window_m: float = Field(10.0, gt=0)
    max_window_rad: float = Field(0.8, gt=0)
    chain_sigma_scale: float = Field(
        2.0, ge=1, description="drift along a chain is partly systematic (wheel scale): widen its random-walk sigma")
    min_conditioning: float = Field(
        0.1, ge=0, le=1, description="a wide search in a map less conditioned than this (a bare corridor) may "
                                     "slide along it, or across it into a parallel one: it closes in heading only")
    corridor_searches: bool = Field(
        True, description="wide searches in a bare corridor close the loop in heading only (with corridor_loops); "
                          "off: they are refused until a map constrains both axes")
    corridor_loops: bool = Field(
        True, description="a match that leaves the direction of a corridor free still closes the loop across it "
                          "and in heading (its along-track part dropped); off: such matches are refused")
    wide_search_every: int = Field(3, ge=1, description="keyframes between two wide (> 1.5 m) searches")
    confirm_m: float = Field(0.5, gt=0, description="a loop moving the estimate more than this waits for a second one, "
                                                    "as does every loop while the estimate's relative sigma exceeds it")
    confirm_rad: float = Field(0.09, gt=0)
    consistency_m: float = Field(0.3, gt=0, description="two loops agree when their cycle closes within this")
    consistency_rad: float = Field(0.08, gt=0)
    gate_chi2: float = Field(16.3, gt=0, description="Mahalanobis gate for a loop agreeing with the estimate")
    retract_outliers: bool = Field(
        True, description="when a loop's residual leaves the gate, find the loops the graph contradicts "
                          "(graduated non-convexity) and take them out")
    retract_every: int = Field(10, ge=1, description="keyframes between two such looks while mapping")
    cauchy_scale: float = Field(1.0, gt=0, description="robust kernel width, in sigmas")
    batch_after_m: float = Field(0.5, gt=0, description="a loop correcting more than this triggers a batch re-optimisation")
    batch_after_rad: float = Field(0.1, gt=0)


class MapConfig(_Strict):
    resolution_m: float = Field(0.05, gt=0.005, le=2.0)
    max_range_m: float = Field(80.0, gt=0, description="beams beyond are not traced (nor matched)")
    log_odds_hit: float = Field(0.9, gt=0)
    log_odds_miss: float = Field(0.4, gt=0)
    log_odds_min: float = Field(-4.0, lt=0)
    log_odds_max: float = Field(4.0, gt=0)


class LineLandmarks(_Strict):
    """Walls as (ρ, α) landmarks in the pose graph (graph.line_factors)."""

    enabled: bool = Field(True, description="extract segments per keyframe and add pose–line factors")
    floor_sigma_rho_m: float = Field(
        0.04, gt=0, description="added in quadrature to a segment's ρ sigma: what range noise does not model "
                                "(rough walls, furniture, the pose's error within the scan)")
    floor_sigma_alpha_rad: float = Field(0.035, gt=0, description="added in quadrature to a segment's α sigma")
    huber_scale: float = Field(1.345, gt=0, description="robust kernel width, in sigmas")
    min_length_m: float = Field(
        2.0, gt=0, description="shorter segments add no factor (they constrain little and each landmark "
                               "widens iSAM2's cliques)")
    min_sightings: int = Field(2, ge=1, description="a wall seen by fewer consecutive keyframes adds no landmark")
    max_span_keyframes: int = Field(
        10, ge=1, description="a landmark's sightings span at most this many keyframes, then the wall continues "
                              "as a new landmark (bounds iSAM2's cliques along corridors)")
    match_map: bool = Field(
        False, description="also match segments against every landmark (re-observed walls); quadratic in Python")


class MapRefinement(_Strict):
    """Matching every keyframe against the other passes near it when the session settles (graph.refinement).

    On by default: every third keyframe, about 3 ms each when the session settles (Intel's 900
    keyframes: 1 s). It runs whenever the session settles, over the keyframes since the last
    time, so the refined estimate depends on when the session went idle: a session rebuilt
    after a restart (which settles once) can differ slightly from one that settled several times.
    """

    enabled: bool = Field(True, description="refine the map each time the session settles (flush, idle)")
    radius_m: float = Field(3.0, gt=0, description="keyframes this close make a keyframe's local map")
    min_gap_keyframes: int = Field(10, ge=1, description="except those this close along the path")
    min_neighbours: int = Field(3, ge=1)
    every_keyframes: int = Field(3, ge=1, description="match every n-th keyframe (by index): neighbouring "
                                                      "keyframes see the same walls from nearly the same place")
    voxel_m: float = Field(0.05, gt=0)
    max_correction_m: float = Field(0.2, gt=0, description="larger corrections are loop closures' business")
    max_correction_rad: float = Field(0.05, gt=0)
    min_inlier_ratio: float = Field(0.5, ge=0, le=1)
    max_rmse_m: float = Field(0.05, gt=0)
    min_conditioning: float = Field(0.2, ge=0, le=1, description="smallest/largest eigenvalue of the match's "
                                                                 "position information: below it, a corridor")
    corridor_constraints: bool = Field(
        True, description="a corridor match still constrains cross-track position and heading (its along-track "
                          "part dropped, as corridor loops); off: corridor matches are skipped")


class CameraConfig(_Strict):
    """A pinhole camera on the base (seed 001 §2.5): intrinsics fx/fy/cx/cy in px, or a focal length and
    pixel pitch (square pixels, principal point at the image centre); its pose in the base frame."""

    width_px: int = Field(gt=0)
    height_px: int = Field(gt=0)
    fx_px: float | None = Field(None, gt=0)
    fy_px: float | None = Field(None, gt=0)
    cx_px: float | None = None
    cy_px: float | None = None
    focal_length_m: float | None = Field(None, gt=0, description="with pixel_pitch_m, instead of fx/fy/cx/cy")
    pixel_pitch_m: float | None = Field(None, gt=0)
    position_m: tuple[float, float, float] = Field((0.0, 0.0, 0.0), description="optical centre, base frame")
    yaw_rad: float = Field(0.0, description="optical axis azimuth, counter-clockwise from base x")
    pitch_rad: float = Field(0.0, description="optical axis tilt, down positive")

    def build(self) -> PinholeCamera:
        pose = {"position_m": self.position_m, "yaw_rad": self.yaw_rad, "pitch_rad": self.pitch_rad}
        intrinsics = (self.fx_px, self.fy_px, self.cx_px, self.cy_px)
        if self.focal_length_m is not None or self.pixel_pitch_m is not None:
            if self.focal_length_m is None or self.pixel_pitch_m is None or any(v is not None for v in intrinsics):
                raise SpotError("focal_length_m", "give focal_length_m and pixel_pitch_m together, "
                                                  "and then no fx_px/fy_px/cx_px/cy_px")
            return PinholeCamera.from_focal_length(self.focal_length_m, self.pixel_pitch_m, self.width_px,
                                                   self.height_px, **pose)
        for name, value in zip(("fx_px", "fy_px", "cx_px", "cy_px"), intrinsics):
            if value is None:
                raise SpotError(name, "is required (or give focal_length_m and pixel_pitch_m)")
        return PinholeCamera(*intrinsics, self.width_px, self.height_px, **pose)


class SpotLaserConfig(_Strict):
    """A spot laser's mounting on the base (seed 001 §2.7): where it sits and where its beam points."""

    position_m: tuple[float, float] = Field((0.0, 0.0), description="emitter in the base plane, m")
    elevation_m: float = Field(0.0, description="Z_L, emitter height above the base origin, m")
    phi_rad: float = Field(0.0, description="φ, beam azimuth counter-clockwise from base x")
    beta_rad: float = Field(0.0, description="β, beam tilt below horizontal")
    camera_id: str = Field("camera", description="the camera imaging this laser's spot")


class SpotConfig(_Strict):
    """Camera-spot measurements (seed 001): the rig, the noise defaults, and an optional known wall map.

    A spot becomes a factor when it can be put on a wall: a wall of ``walls`` (map-frame segments,
    for localisation in a known building) or, with lines enabled, a line landmark.
    """

    cameras: dict[str, CameraConfig] = Field(default_factory=dict)
    lasers: dict[str, SpotLaserConfig] = Field(default_factory=dict)
    walls: list[tuple[float, float, float, float]] = Field(
        default_factory=list, description="known walls (x0, y0, x1, y1), map frame, m")
    sigma_px: float = Field(1.0, gt=0, description="pixel noise when a spot gives none")
    sigma_range_m: float = Field(0.01, gt=0, description="range noise when a spot gives none")
    wall_gate_m: float = Field(0.3, gt=0, description="a spot further than this from every wall stays unassociated")
    huber_scale: float = Field(1.345, gt=0, description="robust kernel width, in sigmas")

    @model_validator(mode="after")
    def _rig_is_consistent(self) -> "SpotConfig":
        self.rig()
        return self

    def rig(self) -> SpotRig:
        """The frontends' rig; a bad value raises ValueError naming its field."""
        try:
            cameras = {}
            for cid, cam in self.cameras.items():
                try:
                    cameras[cid] = cam.build()
                except SpotError as exc:
                    raise SpotError(f"cameras.{cid}.{exc.field}", exc.reason) from None
            lasers = {}
            for lid, laser in self.lasers.items():
                try:
                    lasers[lid] = SpotLaser(laser.position_m, laser.elevation_m, laser.phi_rad, laser.beta_rad,
                                            laser.camera_id)
                except SpotError as exc:
                    raise SpotError(f"lasers.{lid}.{exc.field}", exc.reason) from None
            return SpotRig(cameras, lasers)
        except SpotError as exc:
            raise ValueError(str(exc)) from None


class LocalisationMatcher(str, Enum):
    """How a localisation session corrects a scan against its map."""

    auto = "auto"        # ICP, and X1SMSM for a panoramic scan ICP could not match
    x1smsm = "x1smsm"    # seed 004 (non-panoramic scans closed by an arc, §6.1)
    icp = "icp"          # point-to-line ICP against the map's occupied cells, Censi covariance


class LocalisationConfig(_Strict):
    """A session that tracks the robot in a stored map instead of building one (graph.localisation).

    Map frame = the stored map's frame. Set by the service from ``POST /v1/sessions``'s ``map``.
    """

    map_id: str | None = Field(None, description="the stored map (POST /v1/maps, or made from a session's map)")
    initial_pose: Pose2DConfig | None = Field(
        None, description="base pose in the map frame at the first scan; none: global localisation on it")
    initial_sigma_m: float = Field(0.2, gt=0, description="initial position uncertainty, per axis")
    initial_sigma_rad: float = Field(0.1, gt=0)
    matcher: LocalisationMatcher = LocalisationMatcher.auto
    occupied_threshold: float = Field(0.65, gt=0, lt=1, description="cells above this probability are walls")
    range_sigma_m: float = Field(0.02, gt=0, description="laser range noise, for the ICP covariance")
    covariance_inflation: float = Field(25.0, ge=1, description="variance factor on Censi's covariance")
    scan_to_scan: bool = Field(
        True, description="predict with the odometry fused (Covariance Intersection) with an ICP match of the scan "
                          "against the previous one, as mapping does; off: odometry alone")
    max_correspondence_m: float = Field(0.5, gt=0, description="ICP association gate of the first iterations")
    min_correspondence_m: float = Field(0.1, gt=0)
    min_inlier_ratio: float = Field(0.3, ge=0, le=1, description="below it a match is not used")
    max_rmse_m: float = Field(0.1, gt=0, description="above it a match is not used")
    gate_chi2: float = Field(
        21.1, gt=0, description="a match further from the prediction than this Mahalanobis distance is not used")
    x1smsm_sigma_m: float = Field(0.03, gt=0, description="X1SMSM has no covariance: its position sigma")
    x1smsm_sigma_rad: float = Field(0.01, gt=0)
    global_spacing_m: float = Field(0.5, gt=0, description="hypothesis grid of global localisation")
    global_headings: int = Field(8, ge=1, le=64, description="headings per hypothesis position")
    global_top: int = Field(5, ge=1, le=50, description="best-CAER hypotheses registered by X1SMSM")
    global_fix_inlier_ratio: float = Field(
        0.5, gt=0, le=1, description="a global localisation is a fix when ICP explains at least this share of the "
                                     "scan's returns at the pose found (X1SMSM alone: when it converged)")
    global_retry_scans: int = Field(
        5, ge=1, description="until a fix, global localisation is tried again every this many scans, the robot "
                             "meanwhile carried by odometry from the best guess")
    lost_after_scans: int = Field(
        10, ge=0, description="this many scans in a row without a usable map match and the robot is taken as "
                              "lost (a wrong global fix, a kidnapped robot): global localisation searches again "
                              "(0: never)")
    max_global_rays: float = Field(
        3e7, gt=0, description="budget of map-scan rays of one global localisation (about 0.25 s of a core per 1e6); "
                               "over it the hypothesis grid gets coarser")


class SessionConfig(_Strict):
    """Everything a session can be told; the defaults suit a 2D indoor robot."""

    base2laser: Pose2DConfig = Field(default_factory=Pose2DConfig, description="laser pose in the base frame")
    odometry_noise: OdometryNoise = Field(default_factory=OdometryNoise)
    motion: MotionLimits = Field(default_factory=MotionLimits)
    wheels: WheelConfig = Field(default_factory=WheelConfig)
    background: bool = Field(
        True, description="verify each keyframe's loop candidate in a thread of its own while the session goes on "
                          "(it lands at the next keyframe); off: in the session's thread. The map is the same either way")
    odometry_calibration: bool = Field(
        True, description="learn and remove systematic odometry error (scale, turn scale, drift) from scan matching")
    fusion: FusionMode = FusionMode.ci
    ci_criterion: CiCriterion = Field(CiCriterion.trace, description="what CI's weight minimises: trace or determinant")
    scan_matching: ScanMatching = Field(default_factory=ScanMatching)
    keyframes: Keyframes = Field(default_factory=Keyframes)
    loop_closure: LoopClosure = Field(default_factory=LoopClosure)
    map: MapConfig = Field(default_factory=MapConfig)
    lines: LineLandmarks = Field(default_factory=LineLandmarks)
    spots: SpotConfig = Field(default_factory=SpotConfig)
    refinement: MapRefinement = Field(default_factory=MapRefinement)
    localisation: LocalisationConfig | None = Field(
        None, description="present: localise in a stored map instead of mapping (see POST /v1/sessions `map`)")
    max_odometry_wait_s: float = Field(
        1.0, ge=0,
        description="a scan waits for odometry covering its stamp until a scan this much newer arrives",
    )
