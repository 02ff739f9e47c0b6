"""The ``cairn`` command: ``cairn serve``, ``cairn replay``, ``cairn export``, ``cairn evaluate``, ``cairn bench ...``.

Each subcommand is a pure function (``serve``, ``replay``, ``evaluate``,
:func:`cairn.bench.slam.bench_slam`, :func:`cairn.bench.pso.bench_pso`) plus a thin
adapter that turns parsed flags into its arguments and prints the outcome.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
from dataclasses import replace
from pathlib import Path
from typing import TYPE_CHECKING, Any, Callable, Sequence

from cairn.clients.carmen import read_carmen_log
from cairn.clients.client import CairnClient
from cairn.clients.replay import DEFAULT_FLUSH_TIMEOUT_S, OdometrySource, ReplayResult, replay_log
from cairn.frontends.errors import CairnError

if TYPE_CHECKING:
    from cairn.clients.evaluate import Comparison, TrajectoryEvaluation


class UsageError(CairnError):
    """A command-line value cannot be used as given."""


# -- commands ------------------------------------------------------------------

def serve(host: str | None = None, port: int | None = None, data_dir: str | Path | None = None,
          log_level: str | None = None) -> None:
    """Run the HTTP service until interrupted; values left None come from ``CAIRN_*`` settings."""
    # Imported here so the client side never pulls in the server at import time
    from cairn.server.main import serve as run_server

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
    log's poses, with the config's wheel geometry (see :mod:`cairn.clients.wheel_synth`).
    A ROS 1 bag, ROS 2 bag or MCAP file (:func:`cairn.clients.rosbag.is_ros_bag`) is read with
    :func:`cairn.clients.rosbag.read_ros_bag`, ``ros`` its options (topics, frames).
    """
    from cairn.clients.rosbag import is_ros_bag

    if is_ros_bag(log_path):
        from cairn.clients.ros_replay import replay_drive
        from cairn.clients.rosbag import read_ros_bag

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
    consistency, reference included (:mod:`cairn.clients.consistency`: no ground truth needed).
    """
    # Imported here: scipy and the evaluation code load only for this command
    from cairn.clients import evaluate as ev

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
        from cairn.clients.evaluate_plot import plot_evaluation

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
    from cairn.clients import evaluate as ev
    from cairn.clients.consistency import trajectory_consistency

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

    from cairn.clients.consistency import MIN_PATH_M, RADIUS_M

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


DEFAULT_URL = "http://127.0.0.1:8000"   # where `make run` and `cairn serve` listen


def default_url() -> str:
    """The service's URL: ``CAIRN_URL`` if set, else ``DEFAULT_URL``."""
    return os.environ.get("CAIRN_URL") or DEFAULT_URL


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
    from cairn.clients.export import Product, export_session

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
    p.add_argument("--url", default=default_url(), help=f"service base URL (default $CAIRN_URL or {DEFAULT_URL})")
    p.add_argument("--session", default=None, help="session name (default: the log's file name)")
    p.add_argument("--tum", default=None, metavar="OUT.tum", help="write the trajectory here (TUM)")
    p.add_argument("--map", default=None, metavar="OUT.png", help="write the occupancy map here (PNG)")
    p.add_argument("--max-range", type=float, default=None, metavar="M",
                   help="ranges at or above it are 'no return', m (default: the log's largest)")
    p.add_argument("--batch-size", type=positive_int, default=20, metavar="N", help="scans per batch")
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
    p.add_argument("--url", default=default_url(), help=f"service base URL (default $CAIRN_URL or {DEFAULT_URL})")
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

    from cairn.bench.commands import add_bench_commands   # light: each benchmark loads when it runs
    add_bench_commands(commands)
    return parser


def positive_int(text: str) -> int:
    value = int(text)
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be at least 1, got {value}")
    return value


def non_negative_int(text: str) -> int:
    value = int(text)
    if value < 0:
        raise argparse.ArgumentTypeError(f"must be 0 or more, got {value}")
    return value


def name_list(text: str) -> list[str]:
    names = [t.strip() for t in text.split(",") if t.strip()]
    if not names:
        raise argparse.ArgumentTypeError(f"a comma-separated list, got {text!r}")
    return names


def int_list(text: str) -> list[int]:
    try:
        return [int(t) for t in name_list(text)]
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
