"""The ``cairn`` command: ``cairn serve``, ``cairn replay``, ``cairn export``, ``cairn evaluate``, ``cairn bench ...``.

Each subcommand is a pure function (``serve``, ``replay``, ``evaluate``,
:func:`clients.bench_slam.bench_slam`, :func:`clients.bench_pso.bench_pso`) plus a thin
adapter that turns parsed flags into its arguments and prints the outcome.
"""
from __future__ import annotations

import argparse
import json
import sys
from dataclasses import replace
from pathlib import Path
from typing import TYPE_CHECKING, Any, Callable, Sequence

from clients.carmen import read_carmen_log
from clients.client import CairnClient
from clients.replay import DEFAULT_FLUSH_TIMEOUT_S, OdometrySource, ReplayResult, replay_log
from frontends.errors import CairnError

if TYPE_CHECKING:
    from clients.evaluate import Comparison, TrajectoryEvaluation


class UsageError(CairnError):
    """A command-line value cannot be used as given."""


# -- commands ------------------------------------------------------------------

def serve(host: str | None = None, port: int | None = None, data_dir: str | Path | None = None,
          log_level: str | None = None) -> None:
    """Run the HTTP service until interrupted; values left None come from ``CAIRN_*`` settings."""
    # Imported here so the client side never pulls in the server at import time
    from server.main import serve as run_server

    run_server(host=host, port=port, data_dir=data_dir, log_level=log_level)


def replay(log_path: str | Path, url: str, session: str | None = None,
           tum_path: str | Path | None = None, map_path: str | Path | None = None,
           max_range_m: float | None = None, batch_size: int = 20,
           config: dict[str, Any] | None = None, quiet: bool = False,
           api_key: str | None = None, flush_timeout_s: float = DEFAULT_FLUSH_TIMEOUT_S,
           resume_session_id: str | None = None,
           odometry_source: OdometrySource | str = OdometrySource.poses,
           warn: Callable[[str], None] = lambda msg: None, ros: dict[str, Any] | None = None) -> ReplayResult:
    """Replay a CARMEN log or a ROS bag into a new session at ``url``; write TUM / PNG when paths are given.

    ``resume_session_id`` re-sends the log into an existing session instead (same ``session``
    name as the first run): batches the server already holds are acknowledged, not applied again.
    ``odometry_source="wheels"`` sends encoder ticks and IMU yaw rates synthesised from the
    log's poses, with the config's wheel geometry (see :mod:`clients.wheel_synth`).
    A ROS 1 bag, ROS 2 bag or MCAP file (:func:`clients.rosbag.is_ros_bag`) is read with
    :func:`clients.rosbag.read_ros_bag`, ``ros`` its options (topics, frames).
    """
    from clients.rosbag import is_ros_bag

    if is_ros_bag(log_path):
        from clients.ros_replay import replay_drive
        from clients.rosbag import read_ros_bag

        drive = read_ros_bag(log_path, **(ros or {}))
        with CairnClient(url, api_key=api_key) as client:
            return replay_drive(client, drive, session or default_session_name(log_path), config=config,
                                odometry_source=odometry_source, warn=warn, batch_size=batch_size,
                                progress=not quiet, tum_path=tum_path, map_path=map_path,
                                flush_timeout_s=flush_timeout_s, session_id=resume_session_id)
    carmen = read_log(log_path, warn, max_range_m=max_range_m)
    with CairnClient(url, api_key=api_key) as client:
        return replay_log(client, carmen, session or default_session_name(log_path), config=config,
                          batch_size=batch_size, progress=not quiet, tum_path=tum_path,
                          map_path=map_path, flush_timeout_s=flush_timeout_s,
                          session_id=resume_session_id, odometry_source=odometry_source)


def read_log(log_path: str | Path, warn: Callable[[str], None], max_range_m: float | None = None):
    """A CARMEN log with at least one scan, on a steady clock if its stamps repeat or step back."""
    carmen = read_carmen_log(log_path, max_range_m=max_range_m)
    if not len(carmen):
        raise UsageError(f"{log_path}: no FLASER scans in the log")
    if not carmen.stamps_increasing:
        # Same rewrite as ../shared/bench/noisy_odometry.py, so its reference TUM still lines up
        warn(f"{log_path}: stamps are not strictly increasing; reading them as t0 + i s")
        carmen = carmen.with_steady_clock()
    return carmen


def evaluate(ref_path: str | Path, est_paths: Sequence[str | Path], align: bool = True,
             plot_path: str | Path | None = None, scans_path: str | Path | None = None,
             warn: Callable[[str], None] = lambda msg: None) -> tuple[dict[str, Any], str]:
    """Score one or two TUM estimates against a TUM reference; returns (JSON object, table text).

    With two estimates, their APE and AAE distributions are compared by the KS two-sample test.
    ``align=False`` anchors each estimate at its first pose instead of the best SE(2) fit.
    ``scans_path``: the CARMEN log the trajectories are of; adds each trajectory's map
    consistency, reference included (:mod:`clients.consistency`: no ground truth needed).
    """
    # Imported here: scipy and the evaluation code load only for this command
    from clients import evaluate as ev

    if not 1 <= len(est_paths) <= 2:
        raise UsageError(f"one or two estimates, got {len(est_paths)}")
    ref_stamps, ref_poses = ev.read_trajectory(ref_path)
    alignment = ev.Alignment.SE2 if align else ev.Alignment.FIRST_POSE
    evaluations: list[TrajectoryEvaluation] = []
    for path in est_paths:
        est_stamps, est_poses = ev.read_trajectory(path)
        evaluations.append(ev.evaluate_trajectory(ref_stamps, ref_poses, est_stamps, est_poses,
                                                  alignment=alignment, name=Path(path).name))
    if len(evaluations) == 2 and evaluations[0].name == evaluations[1].name:
        evaluations = [replace(e, name=f"{e.name} ({i + 1})") for i, e in enumerate(evaluations)]
    comparison: Comparison | None = ev.compare(*evaluations) if len(evaluations) == 2 else None
    if plot_path is not None:
        from clients.evaluate_plot import plot_evaluation

        plot_evaluation(plot_path, ref_poses, evaluations, t0_s=float(ref_stamps[0]),
                        title=f"reference {Path(ref_path).name}")
    ref_name = str(ref_path)
    report = ev.report_dict(ref_name, len(ref_stamps), evaluations, comparison)
    table = ev.format_report(ref_name, len(ref_stamps), evaluations, comparison)
    if scans_path is not None:
        named = [(Path(ref_path).name + " (reference)", ref_path), *zip([e.name for e in evaluations], est_paths)]
        rows = consistency_of(scans_path, named, warn)
        report["consistency"] = {"scans": str(scans_path), "trajectories": rows}
        table += "\n\n" + format_consistency(scans_path, rows)
    return report, table


def consistency_of(scans_path: str | Path, named_paths, warn: Callable[[str], None]) -> list[dict[str, Any]]:
    """Map consistency of each (name, TUM path) trajectory of the log's scans."""
    from clients import evaluate as ev
    from clients.consistency import trajectory_consistency

    carmen = read_log(scans_path, warn)
    rows = []
    for name, path in named_paths:
        stamps, poses = ev.read_trajectory(path)
        rows.append({"name": name, **trajectory_consistency(stamps, poses, carmen).as_dict()})
    return rows


def format_consistency(scans_path: str | Path, rows: Sequence[dict[str, Any]]) -> str:
    """The consistency rows as a table, distances in cm."""
    def cm(v):
        return "-" if v is None else f"{100 * v:.2f}"

    from clients.consistency import MIN_PATH_M, RADIUS_M

    name_w = max(len("trajectory"), *(len(r["name"]) for r in rows))
    lines = [f"map consistency: each return of {Path(scans_path).name} against the nearest return of another "
             f"pass (> {MIN_PATH_M:g} m along the path, within {RADIUS_M:g} m); smaller is more consistent",
             f"{'trajectory'.ljust(name_w)}  {'scans':>5}  {'compared':>15}  {'mean cm':>7}  {'median cm':>9}  "
             f"{'p90 cm':>6}"]
    for r in rows:
        share = f"{r['compared']}/{r['returns']}"
        lines.append(f"{r['name'].ljust(name_w)}  {r['scans']:>5}  {share:>15}  {cm(r['mean_m']):>7}  "
                     f"{cm(r['median_m']):>9}  {cm(r['p90_m']):>6}")
    return "\n".join(lines)


def default_session_name(log_path: str | Path) -> str:
    """``intel-corrected`` for ``.../intel-corrected.log.gz``."""
    name = Path(log_path).name
    for suffix in (".gz", ".log", ".clf", ".txt", ".bag", ".mcap", ".db3"):
        name = name.removesuffix(suffix)
    return name or "replay"


def parse_config(text: str | None) -> dict[str, Any] | None:
    """A session config from inline JSON (``{"fusion": "icp"}``) or a path to a JSON file."""
    if text is None:
        return None
    source = "--config"
    if not text.lstrip().startswith("{"):
        path = Path(text)
        if not path.is_file():
            raise UsageError(f"--config: neither inline JSON nor a readable file: {text!r}")
        text, source = path.read_text(), str(path)
    try:
        config = json.loads(text)
    except json.JSONDecodeError as e:
        raise UsageError(f"{source}: not valid JSON ({e})") from None
    if not isinstance(config, dict):
        raise UsageError(f"{source}: a session config is a JSON object, got {type(config).__name__}")
    return config


# -- adapters ------------------------------------------------------------------

def _serve_command(args: argparse.Namespace) -> int:
    serve(host=args.host, port=args.port, data_dir=args.data_dir, log_level=args.log_level)
    return 0


def _replay_command(args: argparse.Namespace) -> int:
    def warn(msg: str) -> None:
        print(f"cairn replay: {msg}", file=sys.stderr)

    result = replay(args.log, args.url, session=args.session, tum_path=args.tum, map_path=args.map,
                    max_range_m=args.max_range, batch_size=args.batch_size,
                    config=parse_config(args.config), quiet=args.quiet, api_key=args.api_key,
                    flush_timeout_s=args.flush_timeout, resume_session_id=args.resume,
                    odometry_source=args.odometry_source, warn=warn,
                    ros={"scan_topic": args.scan_topic, "odom_topic": args.odom_topic, "imu_topic": args.imu_topic,
                         "base_frame": args.base_frame, "odom_frame": args.odom_frame,
                         "odom_covariance": args.odom_covariance})
    print(result.summary())
    return 0


def _export_command(args: argparse.Namespace) -> int:
    from clients.export import Product, export_session

    paths = {p: getattr(args, p.value) for p in Product if getattr(args, p.value) is not None}
    with CairnClient(args.url, api_key=args.api_key) as client:
        for item in export_session(client, args.session, paths, resolution_m=args.resolution):
            print(f"{item.product.value}: {item.path} ({item.size_bytes} bytes)")
    return 0


def _evaluate_command(args: argparse.Namespace) -> int:
    def warn(msg: str) -> None:
        print(f"cairn evaluate: {msg}", file=sys.stderr)

    report, table = evaluate(args.reference, args.estimates, align=not args.no_align, plot_path=args.plot,
                             scans_path=args.scans, warn=warn)
    print(json.dumps(report) if args.json else table)
    if args.plot and not args.json:
        print(f"\nplot: {args.plot}")
    return 0


def _bench_slam_command(args: argparse.Namespace) -> int:
    # Imported here: the bench code loads only for this command
    from clients.bench_slam import bench_slam

    report = bench_slam(shared=args.shared, buildings=args.buildings, levels=args.levels, seeds=args.seeds,
                        config=parse_config(args.config), via_http=args.via_http, out_dir=args.out,
                        jobs=args.jobs, max_scans=args.max_scans, consistency=args.consistency,
                        budget=args.budget, replicas=args.replicas, floor=args.floor,
                        odometry_source=args.odometry_source, emit=lambda line: print(line, flush=True))
    print(json.dumps(report))
    return 0


def _bench_pso_command(args: argparse.Namespace) -> int:
    # Imported here: the bench code loads only for this command
    from clients.bench_pso import bench_pso, headline

    report = bench_pso(trials=args.trials, seed=args.seed, emit=lambda line: print(line, flush=True))
    print(json.dumps(headline(report)))
    return 0


def _bench_spots_command(args: argparse.Namespace) -> int:
    # Imported here: the bench code loads only for this command
    from clients.bench_spots import bench_spots, headline, plot_spots

    report = bench_spots(runs=args.runs, seed=args.seed, emit=lambda line: print(line, flush=True))
    if args.plot:
        print(f"plot: {plot_spots(args.plot, report)}")
    print(json.dumps(headline(report)))
    return 0


def _bench_x1smsm_command(args: argparse.Namespace) -> int:
    # Imported here: the bench code loads only for this command
    from clients.bench_x1smsm import bench_x1smsm, headline

    report = bench_x1smsm(shared=args.shared, environments=args.environments, repetitions=args.repetitions,
                          seed=args.seed, emit=lambda line: print(line, flush=True))
    print(json.dumps(headline(report)))
    return 0


def _bench_localise_command(args: argparse.Namespace) -> int:
    # Imported here: the bench code loads only for this command
    from clients.bench_localise import bench_localise

    report = bench_localise(shared=args.shared, building=args.building, level=args.level, seed=args.seed,
                            out_dir=Path(args.out), mapping_config=parse_config(args.mapping_config),
                            emit=lambda line: print(line, flush=True))
    print(json.dumps(report))
    return 0


def _bench_corridors_command(args: argparse.Namespace) -> int:
    # Imported here: the bench code loads only for this command
    from clients.bench_corridors import DRIVES, bench_corridors

    drives = args.drives or list(DRIVES)
    unknown = [d for d in drives if d not in DRIVES]
    if unknown:
        raise SystemExit(f"--drives: {', '.join(unknown)} not one of {', '.join(DRIVES)}")
    report = bench_corridors(drives=drives, levels=args.levels, seeds=args.seeds,
                             config=parse_config(args.config), emit=lambda line: print(line, flush=True))
    print(json.dumps(report["summary"]))
    return 0


def _bench_worlds_command(args: argparse.Namespace) -> int:
    # Imported here: the bench code loads only for this command
    import tempfile

    from clients.bench_worlds import bench_worlds

    out = args.out or tempfile.mkdtemp(prefix="cairn-bench-worlds-")
    report = bench_worlds(worlds=args.worlds, levels=args.levels, seeds=args.seeds, config=parse_config(args.config),
                          out_dir=out, jobs=args.jobs, max_scans=args.max_scans, maps=args.maps,
                          emit=lambda line: print(line, flush=True))
    print(json.dumps(report))
    return 0


def _bench_load_command(args: argparse.Namespace) -> int:
    # Imported here: the bench code loads only for this command
    from clients.loadgen import bench_load

    report = bench_load(robots=args.robots, scans=args.scans, url=args.url, per_batch=args.per_batch,
                        speedup=args.speedup, n_beams=args.beams, map_every=args.map_every, seed=args.seed,
                        api_key=args.api_key, server_pid=args.server_pid,
                        emit=lambda line: print(line, flush=True))
    print(json.dumps(report))
    return 0 if report["errors"] == 0 else 1


def _add_bench_commands(commands) -> None:
    """``cairn bench slam`` and ``cairn bench pso``."""
    bench = commands.add_parser("bench", help="benchmarks (slam: the shared logs; pso: line-map alignment)")
    benches = bench.add_subparsers(dest="bench", required=True, metavar="BENCH")
    p = benches.add_parser(
        "slam", help="replay noisy shared logs through the pipeline and score them with score.py",
        description="For each building, noise level and seed: make the noisy log and reference with "
                    "SHARED/bench/noisy_odometry.py (cached in --out), replay it through a fresh pipeline "
                    "in this process (or a running server with --via-http), score the estimate with "
                    "SHARED/bench/score.py, and print a row per run, a summary per building and level, "
                    "and last one JSON object with everything. Timing figures (wall s, scans/s, the "
                    "split) are only meaningful with --jobs 1.")
    p.add_argument("--shared", default=None, metavar="PATH",
                   help="the shared folder with bench/ and data/carmen/ (default: ../shared beside the checkout)")
    p.add_argument("--buildings", type=_name_list, default=["intel", "aces"], metavar="B,B",
                   help="logs SHARED/data/carmen/{B}-corrected.log.gz (default intel,aces)")
    p.add_argument("--levels", type=_name_list, default=["medium", "high"], metavar="L,L",
                   help="noisy_odometry.py --level values (default medium,high)")
    p.add_argument("--seeds", type=_int_list, default=[1, 2, 3], metavar="S,S",
                   help="noisy_odometry.py --seed values (default 1,2,3)")
    p.add_argument("--config", default=None, metavar="JSON_OR_PATH",
                   help="session config, JSON or file (default: the defaults)")
    p.add_argument("--via-http", default=None, metavar="URL",
                   help="replay through the server at URL instead of in-process")
    p.add_argument("--out", default="bench-out", metavar="DIR",
                   help="noisy logs, references and estimates go here (default ./bench-out)")
    p.add_argument("--jobs", type=_positive_int, default=1, metavar="N",
                   help="runs in parallel processes (default 1); timings are only meaningful with 1")
    p.add_argument("--max-scans", type=_positive_int, default=None, metavar="N",
                   help="replay only the first N scans of each log (scored on those; coverage says how many)")
    p.add_argument("--consistency", action="store_true",
                   help="also each estimate's and each reference's map consistency (needs no reference; "
                        "about a second per run)")
    p.add_argument("--budget", action="store_true",
                   help="also each run's error budget: its pose graph re-solved with loops, sequential edges "
                        "or one of their components taken from the reference, to show which measurements "
                        "hold the error (in-process only)")
    p.add_argument("--replicas", type=_non_negative_int, default=0, metavar="K",
                   help="also replay each log K more times, its odometry perturbed by 1e-6 m / rad (the "
                        "log's last digit), and print how far the ATE moves: differences between "
                        "configurations smaller than that spread are noise (default 0)")
    p.add_argument("--floor", action="store_true",
                   help="also each building's scan floor: its reference re-solved with its own scans' "
                        "pairwise alignments and ideal odometry, to show how far the scans disagree with it "
                        "(about 5-10 s per building)")
    p.add_argument("--odometry-source", choices=[s.value for s in OdometrySource], default="poses",
                   help="poses: each log's odometry poses; wheels: encoder ticks and IMU yaw rates synthesised "
                        "from them, as cairn replay --odometry-source wheels sends them (default poses)")
    p.set_defaults(run=_bench_slam_command)
    p = benches.add_parser(
        "pso", help="seed 000 Fig. 6: PSO vs a local optimiser aligning 2, 4 and 7 segments to a line map",
        description="Simulated scans along the L-shaped floor; per trial one perturbed guess of the true "
                    "pose (dx, dy ~ U(-0.4, 0.4) m, dtheta ~ U(-15, 15) deg) shared by every method and "
                    "segment count; success = pose error under 5 cm and 1 deg. Prints a table and last "
                    "one JSON object with success rate and mean time per segment count and method.")
    p.add_argument("--trials", type=_positive_int, default=50, metavar="N", help="trials (default 50)")
    p.add_argument("--seed", type=int, default=0, metavar="S", help="random seed (default 0)")
    p.set_defaults(run=_bench_pso_command)
    p = benches.add_parser(
        "x1smsm", help="seed 004 §6.1: X1SMSM vs ICP, scan-to-map-scan matching in environments from the shared logs",
        description="Environments from scans of SHARED/data/carmen/{intel,aces}-corrected.log.gz (each closed by an "
                    "arc, seed 004 §6.1); per sigma_R in {0.03, 0.05, 0.10, 0.20} m, sigma_M in {0, 0.05} m, "
                    "environment and repetition: a true pose inside, a 360-ray scan with range noise sigma_R, the "
                    "map with vertex noise sigma_M, a guess off by U(+-0.2 m) and U(+-pi/4). Prints a row per "
                    "sigma and method (share of cases whose pose error fell, mean errors, ms per pose) and last "
                    "one JSON object with those figures.")
    p.add_argument("--shared", default=None, metavar="PATH",
                   help="the shared folder with data/carmen/ (default: ../shared beside the checkout)")
    p.add_argument("--environments", type=_positive_int, default=10, metavar="N",
                   help="environments per log (default 10)")
    p.add_argument("--repetitions", type=_positive_int, default=3, metavar="E",
                   help="cases per environment and noise level (default 3)")
    p.add_argument("--seed", type=int, default=0, metavar="S", help="random seed (default 0)")
    p.set_defaults(run=_bench_x1smsm_command)
    p = benches.add_parser(
        "localise", help="map a noisy shared log, then localise a replay of it in that map; score both",
        description="Makes the noisy log with SHARED/bench/noisy_odometry.py, replays it through a mapping pipeline, "
                    "writes its map as PGM + YAML, replays the log again through a localisation pipeline in that "
                    "map (initial pose: the log's first odometry pose, the map's frame) and scores both "
                    "trajectories with score.py. Prints the figures and last one JSON object.")
    p.add_argument("--shared", default=None, metavar="PATH", help="the shared folder (default: ../shared)")
    p.add_argument("--building", default="intel", choices=("intel", "aces"))
    p.add_argument("--level", default="medium", choices=("low", "medium", "high"))
    p.add_argument("--seed", type=int, default=1)
    p.add_argument("--out", default="/tmp/cairn-bench-localise", metavar="DIR", help="logs, maps and TUM files")
    p.add_argument("--mapping-config", default=None, metavar="JSON_OR_PATH",
                   help="the mapping session's config, JSON or file (default: the defaults)")
    p.set_defaults(run=_bench_localise_command)
    p = benches.add_parser(
        "corridors", help="drives round the simulator's bare corridors: ATE against its truth",
        description="A building type the shared logs do not cover: plain corridor walls, door frames the only "
                    "features along them, a scan every 0.8 m. Drives (clients/bench_corridors.py): 1.3 and 1.2 "
                    "laps of a 50 x 30 m ring (after 1.2 laps the robot is back in its first corridor and "
                    "reaches no corner again), 1.3 and 2.2 laps of a 50 x 8 m ring whose long corridors run "
                    "parallel 6 m apart, twice out and back along a 70 m dead-end corridor. Prints a row per run (ATE after and before settling, the odometry's, "
                    "loops accepted, wide searches in a bare corridor, wall time), a mean per drive and level, "
                    "and last one JSON object with those means.")
    p.add_argument("--drives", type=_name_list, default=None, metavar="D,D",
                   help="1.3, 1.2, narrow-1.3, narrow-2.2, dead-end (default all)")
    p.add_argument("--levels", type=_name_list, default=["medium", "high"], metavar="L,L",
                   help="odometry noise levels, as noisy_odometry.py's (default medium,high)")
    p.add_argument("--seeds", type=_int_list, default=[1, 2, 3, 4], metavar="S,S", help="(default 1,2,3,4)")
    p.add_argument("--config", default=None, metavar="JSON_OR_PATH",
                   help="session config, JSON or file (default: the defaults)")
    p.set_defaults(run=_bench_corridors_command)
    p = benches.add_parser(
        "worlds", help="exact-truth worlds (office, hall, corridor, campus, warehouse, home): accuracy, wall error, NEES",
        description="Simulated drives through six worlds whose geometry is the truth (clients/worlds.py), each with "
                    "its own laser, odometry drifting as noisy_odometry.py's levels, a drive that revisits and one "
                    "that does not; every world x drive x level x seed replayed in-process and scored against the "
                    "truth. Prints a row per run (ATE, rpe1, final error, wall error and its floor, loops, the "
                    "odometry's ATE), a summary per cell with issue 25's targets, the NEES of each edge kind, "
                    "and last one JSON object with everything.")
    p.add_argument("--worlds", type=_name_list, default=None, metavar="W,W",
                   help="worlds, or world/drive (default: every world, every drive)")
    p.add_argument("--levels", type=_name_list, default=["medium", "high"], metavar="L,L",
                   help="odometry noise levels: low, medium, high (default medium,high)")
    p.add_argument("--seeds", type=_int_list, default=[1, 2, 3, 4, 5], metavar="S,S", help="(default 1,2,3,4,5)")
    p.add_argument("--config", default=None, metavar="JSON_OR_PATH",
                   help="session config, JSON or file (default: the defaults; the world's laser mounting unless "
                        "it gives base2laser)")
    p.add_argument("--jobs", type=_positive_int, default=1, metavar="N",
                   help="runs in parallel processes (default 1); timings are only meaningful with 1")
    p.add_argument("--out", default=None, metavar="DIR",
                   help="truth and estimate TUM files and map PNGs (default: a new temporary folder)")
    p.add_argument("--max-scans", type=_positive_int, default=None, metavar="N",
                   help="drive only the first N scans of each drive (quick looks)")
    p.add_argument("--maps", choices=("first", "all", "none"), default="first",
                   help="map PNGs of each cell's first seed, of every run, or none (default first)")
    p.set_defaults(run=_bench_worlds_command)
    p = benches.add_parser(
        "spots", help="seed 001 ch. 5: the seed's EKF and UKF vs Cairn's factor graph on camera-spot measurements",
        description="Monte-Carlo runs of the seed's 5 m x 5 m room simulation (Table 1, its Q and R, true and "
                    "initial state): the same spots for every method; RMSE of x, y, theta over time. Prints a "
                    "table of final and mean RMSE per method and axis and last one JSON object with them.")
    p.add_argument("--runs", type=_positive_int, default=100, metavar="N", help="Monte-Carlo runs (default 100)")
    p.add_argument("--seed", type=int, default=0, metavar="S", help="random seed (default 0)")
    p.add_argument("--plot", default=None, metavar="OUT.png",
                   help="write RMSE-over-time and run-0 path figures here (needs matplotlib)")
    p.set_defaults(run=_bench_spots_command)
    p = benches.add_parser(
        "load", help="simulated robots replaying concurrently against one service: latency, errors, memory",
        description="ROBOTS threads, each with its own session and simulated run, post one batch of PER_BATCH scans "
                    "every PER_BATCH x 0.2 s / SPEEDUP (real time at 1) and GET their map.png every MAP_EVERY "
                    "batches, then flush. Without --url a server is started on a free loopback port with a "
                    "throw-away data dir. Prints batch-POST and map-GET latencies (p50, p99, max), errors, "
                    "throughput and the server's peak RSS (VmHWM), and last one JSON object with them; exits 1 "
                    "if any request failed.")
    p.add_argument("--robots", type=_positive_int, default=16, metavar="N", help="robots (default 16)")
    p.add_argument("--scans", type=_positive_int, default=150, metavar="N", help="scans per robot (default 150)")
    p.add_argument("--url", default=None, metavar="URL",
                   help="a running service on this machine (default: start one on loopback)")
    p.add_argument("--server-pid", type=int, default=None, metavar="PID",
                   help="with --url: the server's pid, for the peak-memory figure")
    p.add_argument("--api-key", default=None, help="API key, if the service requires one")
    p.add_argument("--per-batch", type=_positive_int, default=5, metavar="N", help="scans per batch (default 5)")
    p.add_argument("--speedup", type=float, default=1.0, metavar="X",
                   help="post X times faster than real time (default 1)")
    p.add_argument("--beams", type=_positive_int, default=180, metavar="N", help="beams per scan (default 180)")
    p.add_argument("--map-every", type=int, default=5, metavar="K",
                   help="GET map.png after every K batches, 0 never (default 5)")
    p.add_argument("--seed", type=int, default=0, metavar="S", help="random seed of the runs (default 0)")
    p.set_defaults(run=_bench_load_command)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="cairn", description="Factor-graph 2D laser SLAM served over HTTP.")
    commands = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    p = commands.add_parser("serve", help="run the HTTP service (defaults from CAIRN_* variables)")
    p.add_argument("--host", default=None, help="interface to listen on (default 127.0.0.1)")
    p.add_argument("--port", type=int, default=None, help="TCP port (default 8000)")
    p.add_argument("--data-dir", default=None, help="where the SQLite store lives (default ./cairn-data)")
    p.add_argument("--log-level", default=None, help="debug | info | warning | error (default info)")
    p.set_defaults(run=_serve_command)

    p = commands.add_parser("replay", help="replay a CARMEN log or a ROS bag through a running service")
    p.add_argument("log", help="CARMEN log, plain or .gz (FLASER lines); or a ROS 1 .bag, a ROS 2 bag directory "
                               "(sqlite3 or mcap storage) or an .mcap file")
    p.add_argument("--url", required=True, help="service base URL, e.g. http://127.0.0.1:8000")
    p.add_argument("--session", default=None, help="session name (default: the log's file name)")
    p.add_argument("--tum", default=None, metavar="OUT.tum", help="write the trajectory here (TUM)")
    p.add_argument("--map", default=None, metavar="OUT.png", help="write the occupancy map here (PNG)")
    p.add_argument("--max-range", type=float, default=None, metavar="M",
                   help="ranges at or above it are 'no return', m (default: the log's largest)")
    p.add_argument("--batch-size", type=_positive_int, default=20, metavar="N", help="scans per batch")
    p.add_argument("--config", default=None, metavar="JSON_OR_PATH", help="session config, JSON or file")
    p.add_argument("--api-key", default=None, help="API key, if the service requires one")
    p.add_argument("--flush-timeout", type=float, default=DEFAULT_FLUSH_TIMEOUT_S, metavar="S",
                   help="longest wait for processing after the last batch, s")
    p.add_argument("--resume", default=None, metavar="SESSION_ID",
                   help="re-send into this existing session (after an interrupted replay; same --session)")
    p.add_argument("--odometry-source", choices=[s.value for s in OdometrySource], default="poses",
                   help="poses: the log's odometry poses; wheels: encoder ticks (40 Hz) and IMU yaw rates "
                        "(100 Hz) synthesised from them with the config's wheel geometry (default poses)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    ros = p.add_argument_group("ROS bags", "topics are found by type unless named")
    ros.add_argument("--scan-topic", default=None, metavar="TOPIC", help="sensor_msgs/LaserScan topic")
    ros.add_argument("--odom-topic", default=None, metavar="TOPIC",
                     help="nav_msgs/Odometry topic (default: the only one; none: odom -> base from /tf)")
    ros.add_argument("--imu-topic", default=None, metavar="TOPIC",
                     help="sensor_msgs/Imu topic (sent with --odometry-source wheels)")
    ros.add_argument("--base-frame", default=None, metavar="FRAME",
                     help="the robot's base frame (default: the odometry's child frame)")
    ros.add_argument("--odom-frame", default="odom", metavar="FRAME", help="the odometry frame in /tf (default odom)")
    ros.add_argument("--odom-covariance", action="store_true",
                     help="send the Odometry messages' pose covariance (default: the session's odometry noise "
                          "model; many drivers publish a placeholder there)")
    p.set_defaults(run=_replay_command)

    p = commands.add_parser("export", help="write a session's trajectory, pose graph, maps or line landmarks",
                            description="Write the products of a session (its id, or its name) on a running "
                                        "service: TUM trajectory, g2o pose graph (stamps, edge kinds and robust "
                                        "kernels in '# CAIRN_*' comment lines), ROS map_server PGM (+ YAML beside "
                                        "it), PNG map, line landmarks as GeoJSON.")
    p.add_argument("session", metavar="SESSION", help="session id or name")
    p.add_argument("--url", required=True, help="service base URL, e.g. http://127.0.0.1:8000")
    p.add_argument("--api-key", default=None, help="API key, if the service requires one")
    p.add_argument("--tum", default=None, metavar="OUT.tum", help="the optimised trajectory, TUM")
    p.add_argument("--g2o", default=None, metavar="OUT.g2o", help="the keyframe pose graph, g2o")
    p.add_argument("--pgm", default=None, metavar="OUT.pgm", help="the occupancy map for map_server (and OUT.yaml)")
    p.add_argument("--png", default=None, metavar="OUT.png", help="the occupancy map, PNG")
    p.add_argument("--geojson", default=None, metavar="OUT.geojson", help="the line landmarks, GeoJSON")
    p.add_argument("--resolution", type=float, default=None, metavar="M",
                   help="map cell size, m (default: the session's map.resolution_m)")
    p.set_defaults(run=_export_command)

    p = commands.add_parser("evaluate", help="score TUM trajectories against a reference (APE, AAE, RPE, KS)",
                            description="Pair poses by stamp (nearest within 5 ms), align each estimate to the "
                                        "reference by the best SE(2) fit, and report APE / AAE per pose "
                                        "(mean, std, rmse, max, final) and RPE over 1, 10, 100 poses; with two "
                                        "estimates, the Kolmogorov-Smirnov two-sample test of their errors.")
    p.add_argument("reference", metavar="REF.tum", help="reference trajectory (TUM, or 't x y theta')")
    p.add_argument("estimates", metavar="EST.tum", nargs="+", help="one or two estimated trajectories")
    p.add_argument("--no-align", action="store_true",
                   help="anchor each estimate at its first pose instead of the best SE(2) alignment")
    p.add_argument("--plot", default=None, metavar="OUT.png",
                   help="draw trajectories, APE and AAE over time (needs the 'plot' extra: matplotlib)")
    p.add_argument("--scans", default=None, metavar="LOG",
                   help="the CARMEN log the trajectories are of: also report each one's map consistency "
                        "(walls seen on different passes, how far apart; needs no reference)")
    p.add_argument("--json", action="store_true", help="print one JSON object instead of the table")
    p.set_defaults(run=_evaluate_command)

    _add_bench_commands(commands)
    return parser


def _positive_int(text: str) -> int:
    value = int(text)
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be at least 1, got {value}")
    return value


def _non_negative_int(text: str) -> int:
    value = int(text)
    if value < 0:
        raise argparse.ArgumentTypeError(f"must be 0 or more, got {value}")
    return value


def _name_list(text: str) -> list[str]:
    names = [t.strip() for t in text.split(",") if t.strip()]
    if not names:
        raise argparse.ArgumentTypeError(f"a comma-separated list, got {text!r}")
    return names


def _int_list(text: str) -> list[int]:
    try:
        return [int(t) for t in _name_list(text)]
    except ValueError:
        raise argparse.ArgumentTypeError(f"comma-separated integers, got {text!r}") from None


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return args.run(args)
    except (CairnError, OSError) as e:
        command = " ".join(filter(None, [args.command, getattr(args, "bench", None)]))
        print(f"cairn {command}: error: {e}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    sys.exit(main())
