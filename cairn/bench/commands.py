"""``cairn bench BENCH``: the benchmarks' command lines. Importing this is light: each benchmark's
module loads only when its command runs."""
from __future__ import annotations

import argparse
import json
import tempfile
from pathlib import Path

from cairn.clients.cli import int_list, name_list, non_negative_int, parse_config, positive_int
from cairn.clients.replay import OdometrySource


def _bench_slam_command(args: argparse.Namespace) -> int:
    from cairn.bench.slam import bench_slam

    out = args.out or tempfile.mkdtemp(prefix="cairn-bench-slam-")
    print(f"logs and estimates: {out}", flush=True)
    report = bench_slam(shared=args.shared, buildings=args.buildings, levels=args.levels, seeds=args.seeds,
                        config=parse_config(args.config), via_http=args.via_http, out_dir=out,
                        jobs=args.jobs, max_scans=args.max_scans, consistency=args.consistency,
                        budget=args.budget, replicas=args.replicas, floor=args.floor,
                        odometry_source=args.odometry_source, emit=lambda line: print(line, flush=True))
    print(json.dumps(report))
    return 0


def _bench_pso_command(args: argparse.Namespace) -> int:
    from cairn.bench.pso import bench_pso, headline

    report = bench_pso(trials=args.trials, seed=args.seed, emit=lambda line: print(line, flush=True))
    print(json.dumps(headline(report)))
    return 0


def _bench_spots_command(args: argparse.Namespace) -> int:
    from cairn.bench.spots import bench_spots, headline, plot_spots

    report = bench_spots(runs=args.runs, seed=args.seed, emit=lambda line: print(line, flush=True))
    if args.plot:
        print(f"plot: {plot_spots(args.plot, report)}")
    print(json.dumps(headline(report)))
    return 0


def _bench_x1smsm_command(args: argparse.Namespace) -> int:
    from cairn.bench.x1smsm import bench_x1smsm, headline

    report = bench_x1smsm(shared=args.shared, environments=args.environments, repetitions=args.repetitions,
                          seed=args.seed, emit=lambda line: print(line, flush=True))
    print(json.dumps(headline(report)))
    return 0


def _bench_localise_command(args: argparse.Namespace) -> int:
    if args.worlds is not None:
        from cairn.bench.world_localise import bench_world_localise

        report = bench_world_localise(worlds=args.worlds or None, level=args.level, seeds=args.seeds,
                                      out_dir=Path(args.out or tempfile.mkdtemp(prefix="cairn-bench-localise-")),
                                      jobs=args.jobs, emit=lambda line: print(line, flush=True))
        print(json.dumps({"settings": report["settings"], "summary": report["summary"]}))
        return 0
    from cairn.bench.localise import bench_localise

    report = bench_localise(shared=args.shared, building=args.building, level=args.level, seed=args.seed,
                            out_dir=Path(args.out or tempfile.mkdtemp(prefix="cairn-bench-localise-")),
                            mapping_config=parse_config(args.mapping_config),
                            emit=lambda line: print(line, flush=True))
    print(json.dumps(report))
    return 0


def _bench_corridors_command(args: argparse.Namespace) -> int:
    from cairn.bench.corridors import DRIVES, bench_corridors

    drives = args.drives or list(DRIVES)
    unknown = [d for d in drives if d not in DRIVES]
    if unknown:
        raise SystemExit(f"--drives: {', '.join(unknown)} not one of {', '.join(DRIVES)}")
    report = bench_corridors(drives=drives, levels=args.levels, seeds=args.seeds,
                             config=parse_config(args.config), emit=lambda line: print(line, flush=True))
    print(json.dumps(report["summary"]))
    return 0


def _bench_worlds_command(args: argparse.Namespace) -> int:
    from cairn.bench.world_matrix import bench_worlds

    out = args.out or tempfile.mkdtemp(prefix="cairn-bench-worlds-")
    report = bench_worlds(worlds=args.worlds, levels=args.levels, seeds=args.seeds, config=parse_config(args.config),
                          out_dir=out, jobs=args.jobs, max_scans=args.max_scans, maps=args.maps,
                          emit=lambda line: print(line, flush=True))
    print(json.dumps(report))
    return 0


def _bench_load_command(args: argparse.Namespace) -> int:
    from cairn.bench.load import bench_load

    report = bench_load(robots=args.robots, scans=args.scans, url=args.url, per_batch=args.per_batch,
                        speedup=args.speedup, n_beams=args.beams, map_every=args.map_every, seed=args.seed,
                        api_key=args.api_key, server_pid=args.server_pid,
                        emit=lambda line: print(line, flush=True))
    print(json.dumps(report))
    return 0 if report["errors"] == 0 else 1


def _bench_memory_command(args: argparse.Namespace) -> int:
    from cairn.bench.memory import bench_memory, format_report

    report = bench_memory(Path(args.log), sessions=args.sessions)
    print(format_report(report))
    print(json.dumps(report))
    return 0


def _bench_scaling_command(args: argparse.Namespace) -> int:
    from cairn.bench.scaling import bench_scaling, format_report
    from cairn.graph.warmup import warm_up

    warm_up()
    report = bench_scaling(drives=tuple(args.drives), seed=args.seed, config=parse_config(args.config),
                           duration_scale=args.scale, progress=lambda line: print(line, flush=True))
    print(format_report(report.get("hour"), report.get("lidar")))
    print(json.dumps(report))
    return 0


class _OneLineEach(argparse.HelpFormatter):
    """Every benchmark's name and help on one line."""

    def add_argument(self, action):
        super().add_argument(action)
        self._action_max_length = max(self._action_max_length, 16)


def add_bench_commands(commands) -> None:
    """``cairn bench BENCH``: one subcommand per benchmark."""
    bench = commands.add_parser("bench", help="benchmarks: accuracy, speed, load (cairn bench --help lists them)",
                                description="Benchmarks. Each prints a table and, last, one JSON line.",
                                formatter_class=_OneLineEach)
    benches = bench.add_subparsers(dest="bench", required=True, metavar="BENCH")
    p = benches.add_parser(
        "slam", help="Intel and ACES with drifting odometry, scored by score.py",
        description="For each building, noise level and seed: make the noisy log and reference with "
                    "SHARED/bench/noisy_odometry.py (cached in --out), replay it through a fresh pipeline "
                    "in this process (or a running server with --via-http), score the estimate with "
                    "SHARED/bench/score.py, and print a row per run, a summary per building and level, "
                    "and last one JSON object with everything. Timing figures (wall s, scans/s, the "
                    "split) are only meaningful with --jobs 1.")
    p.add_argument("--shared", default=None, metavar="PATH",
                   help="the shared folder with bench/ and data/carmen/ (default: ../shared beside the checkout)")
    p.add_argument("--buildings", type=name_list, default=["intel", "aces"], metavar="B,B",
                   help="logs SHARED/data/carmen/{B}-corrected.log.gz (default intel,aces)")
    p.add_argument("--levels", type=name_list, default=["medium", "high"], metavar="L,L",
                   help="noisy_odometry.py --level values (default medium,high)")
    p.add_argument("--seeds", type=int_list, default=[1, 2, 3], metavar="S,S",
                   help="noisy_odometry.py --seed values (default 1,2,3)")
    p.add_argument("--config", default=None, metavar="JSON_OR_PATH",
                   help="session config, JSON or file (default: the defaults)")
    p.add_argument("--via-http", default=None, metavar="URL",
                   help="replay through the server at URL instead of in-process")
    p.add_argument("--out", default=None, metavar="DIR",
                   help="noisy logs, references and estimates go here; given, its logs are reused "
                        "(default: a new temporary folder)")
    p.add_argument("--jobs", type=positive_int, default=1, metavar="N",
                   help="runs in parallel processes (default 1); timings are only meaningful with 1")
    p.add_argument("--max-scans", type=positive_int, default=None, metavar="N",
                   help="replay only the first N scans of each log (scored on those; coverage says how many)")
    p.add_argument("--consistency", action="store_true",
                   help="also each estimate's and each reference's map consistency (needs no reference; "
                        "about a second per run)")
    p.add_argument("--budget", action="store_true",
                   help="also each run's error budget: its pose graph re-solved with loops, sequential edges "
                        "or one of their components taken from the reference, to show which measurements "
                        "hold the error (in-process only)")
    p.add_argument("--replicas", type=non_negative_int, default=0, metavar="K",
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
        "pso", help="line-map alignment: PSO vs a local optimiser (Luo & Lai)",
        description="Simulated scans along the L-shaped floor; per trial one perturbed guess of the true "
                    "pose (dx, dy ~ U(-0.4, 0.4) m, dtheta ~ U(-15, 15) deg) shared by every method and "
                    "segment count; success = pose error under 5 cm and 1 deg. Prints a table and last "
                    "one JSON object with success rate and mean time per segment count and method.")
    p.add_argument("--trials", type=positive_int, default=50, metavar="N", help="trials (default 50)")
    p.add_argument("--seed", type=int, default=0, metavar="S", help="random seed (default 0)")
    p.set_defaults(run=_bench_pso_command)
    p = benches.add_parser(
        "x1smsm", help="scan-to-map-scan matching: X1SMSM vs ICP (Filotheou et al.)",
        description="Environments from scans of SHARED/data/carmen/{intel,aces}-corrected.log.gz (each closed by an "
                    "arc, as in Filotheou et al. sec. 6.1); per sigma_R in {0.03, 0.05, 0.10, 0.20} m, sigma_M in {0, 0.05} m, "
                    "environment and repetition: a true pose inside, a 360-ray scan with range noise sigma_R, the "
                    "map with vertex noise sigma_M, a guess off by U(+-0.2 m) and U(+-pi/4). Prints a row per "
                    "sigma and method (share of cases whose pose error fell, mean errors, ms per pose) and last "
                    "one JSON object with those figures.")
    p.add_argument("--shared", default=None, metavar="PATH",
                   help="the shared folder with data/carmen/ (default: ../shared beside the checkout)")
    p.add_argument("--environments", type=positive_int, default=10, metavar="N",
                   help="environments per log (default 10)")
    p.add_argument("--repetitions", type=positive_int, default=3, metavar="E",
                   help="cases per environment and noise level (default 3)")
    p.add_argument("--seed", type=int, default=0, metavar="S", help="random seed (default 0)")
    p.set_defaults(run=_bench_x1smsm_command)
    p = benches.add_parser(
        "localise", help="map a shared log (or a world's drive), then localise in that map",
        description="Makes the noisy log with SHARED/bench/noisy_odometry.py, replays it through a mapping pipeline, "
                    "writes its map as PGM + YAML, replays the log again through a localisation pipeline in that "
                    "map (initial pose: the log's first odometry pose, the map's frame) and scores both "
                    "trajectories with score.py. Prints the figures and last one JSON object. With --worlds: "
                    "in each exact-truth world, map its revisiting drive, then localise its other drive (other "
                    "scans, furniture moved where the world has any) in that map against the truth, once told "
                    "its start pose (tracking) and once not (global localisation: the time to first fix); a row "
                    "per run, a summary per world, last one JSON object.")
    p.add_argument("--shared", default=None, metavar="PATH", help="the shared folder (default: ../shared)")
    p.add_argument("--building", default="intel", choices=("intel", "aces"))
    p.add_argument("--level", default="medium", choices=("low", "medium", "high"))
    p.add_argument("--seed", type=int, default=1)
    p.add_argument("--out", default=None, metavar="DIR",
                   help="logs, maps and TUM files (default: a new temporary folder)")
    p.add_argument("--mapping-config", default=None, metavar="JSON_OR_PATH",
                   help="the mapping session's config, JSON or file (default: the defaults)")
    p.add_argument("--worlds", type=name_list, nargs="?", const=[], default=None, metavar="W,W",
                   help="the exact-truth worlds instead of a shared log (no value: all six)")
    p.add_argument("--seeds", type=int_list, default=[1, 2, 3, 4, 5], metavar="S,S",
                   help="with --worlds (default 1,2,3,4,5)")
    p.add_argument("--jobs", type=positive_int, default=1, metavar="N",
                   help="with --worlds: runs in parallel processes (default 1); times to fix mean most with 1")
    p.set_defaults(run=_bench_localise_command)
    p = benches.add_parser(
        "corridors", help="bare simulated corridors: ATE against the truth",
        description="A building type the shared logs do not cover: plain corridor walls, door frames the only "
                    "features along them, a scan every 0.8 m. Drives (cairn/bench/corridors.py): 1.3 and 1.2 "
                    "laps of a 50 x 30 m ring (after 1.2 laps the robot is back in its first corridor and "
                    "reaches no corner again), 1.3 and 2.2 laps of a 50 x 8 m ring whose long corridors run "
                    "parallel 6 m apart, twice out and back along a 70 m dead-end corridor. Prints a row per run (ATE after and before settling, the odometry's, "
                    "loops accepted, wide searches in a bare corridor, wall time), a mean per drive and level, "
                    "and last one JSON object with those means.")
    p.add_argument("--drives", type=name_list, default=None, metavar="D,D",
                   help="1.3, 1.2, narrow-1.3, narrow-2.2, dead-end (default all)")
    p.add_argument("--levels", type=name_list, default=["medium", "high"], metavar="L,L",
                   help="odometry noise levels, as noisy_odometry.py's (default medium,high)")
    p.add_argument("--seeds", type=int_list, default=[1, 2, 3, 4], metavar="S,S", help="(default 1,2,3,4)")
    p.add_argument("--config", default=None, metavar="JSON_OR_PATH",
                   help="session config, JSON or file (default: the defaults)")
    p.set_defaults(run=_bench_corridors_command)
    p = benches.add_parser(
        "worlds", help="six exact-truth simulated worlds: ATE, wall error, NEES",
        description="Simulated drives through six worlds whose geometry is the truth (cairn/bench/worlds.py), each with "
                    "its own laser, odometry drifting as noisy_odometry.py's levels, a drive that revisits and one "
                    "that does not; every world x drive x level x seed replayed in-process and scored against the "
                    "truth. Prints a row per run (ATE, rpe1, final error, wall error and its floor, loops, the "
                    "odometry's ATE), a summary per cell against its target, the NEES of each edge kind, "
                    "and last one JSON object with everything.")
    p.add_argument("--worlds", type=name_list, default=None, metavar="W,W",
                   help="worlds, or world/drive (default: every world, every drive)")
    p.add_argument("--levels", type=name_list, default=["medium", "high"], metavar="L,L",
                   help="odometry noise levels: low, medium, high (default medium,high)")
    p.add_argument("--seeds", type=int_list, default=[1, 2, 3, 4, 5], metavar="S,S", help="(default 1,2,3,4,5)")
    p.add_argument("--config", default=None, metavar="JSON_OR_PATH",
                   help="session config, JSON or file (default: the defaults; the world's laser mounting unless "
                        "it gives base2laser)")
    p.add_argument("--jobs", type=positive_int, default=1, metavar="N",
                   help="runs in parallel processes (default 1); timings are only meaningful with 1")
    p.add_argument("--out", default=None, metavar="DIR",
                   help="truth and estimate TUM files and map PNGs (default: a new temporary folder)")
    p.add_argument("--max-scans", type=positive_int, default=None, metavar="N",
                   help="drive only the first N scans of each drive (quick looks)")
    p.add_argument("--maps", choices=("first", "all", "none"), default="first",
                   help="map PNGs of each cell's first seed, of every run, or none (default first)")
    p.set_defaults(run=_bench_worlds_command)
    p = benches.add_parser(
        "spots", help="camera spots: EKF and UKF vs the factor graph (Su, ch. 5)",
        description="Monte-Carlo runs of Su's 5 m x 5 m room simulation (Table 1, its Q and R, true and "
                    "initial state): the same spots for every method; RMSE of x, y, theta over time. Prints a "
                    "table of final and mean RMSE per method and axis and last one JSON object with them.")
    p.add_argument("--runs", type=positive_int, default=100, metavar="N", help="Monte-Carlo runs (default 100)")
    p.add_argument("--seed", type=int, default=0, metavar="S", help="random seed (default 0)")
    p.add_argument("--plot", default=None, metavar="OUT.png",
                   help="write RMSE-over-time and run-0 path figures here (needs matplotlib)")
    p.set_defaults(run=_bench_spots_command)
    p = benches.add_parser(
        "load", help="robots posting to one service at once: latency, memory",
        description="ROBOTS threads, each with its own session and simulated run, post one batch of PER_BATCH scans "
                    "every PER_BATCH x 0.2 s / SPEEDUP (real time at 1) and GET their map.png every MAP_EVERY "
                    "batches, then flush. Without --url a server is started on a free loopback port with a "
                    "throw-away data dir. Prints batch-POST and map-GET latencies (p50, p99, max), errors, "
                    "throughput and the server's peak RSS (VmHWM), and last one JSON object with them; exits 1 "
                    "if any request failed.")
    p.add_argument("--robots", type=positive_int, default=16, metavar="N", help="robots (default 16)")
    p.add_argument("--scans", type=positive_int, default=150, metavar="N", help="scans per robot (default 150)")
    p.add_argument("--url", default=None, metavar="URL",
                   help="a running service on this machine (default: start one on loopback)")
    p.add_argument("--server-pid", type=int, default=None, metavar="PID",
                   help="with --url: the server's pid, for the peak-memory figure")
    p.add_argument("--api-key", default=None, help="API key, if the service requires one")
    p.add_argument("--per-batch", type=positive_int, default=5, metavar="N", help="scans per batch (default 5)")
    p.add_argument("--speedup", type=float, default=1.0, metavar="X",
                   help="post X times faster than real time (default 1)")
    p.add_argument("--beams", type=positive_int, default=180, metavar="N", help="beams per scan (default 180)")
    p.add_argument("--map-every", type=int, default=5, metavar="K",
                   help="GET map.png after every K batches, 0 never (default 5)")
    p.add_argument("--seed", type=int, default=0, metavar="S", help="random seed of the runs (default 0)")
    p.set_defaults(run=_bench_load_command)
    p = benches.add_parser(
        "memory", help="what sessions add to an idle service's memory",
        description="Starts a server of its own on loopback, waits until it has warmed up, then replays LOG "
                    "into SESSIONS sessions at once (cairn replay, each its own process). Prints the idle "
                    "server's memory (PSS of the server and every process under it), the peak while the "
                    "replays ran, what they added and what that is a session, and last one JSON object.")
    p.add_argument("log", help="CARMEN log (e.g. one noisy_odometry.py made)")
    p.add_argument("--sessions", type=positive_int, default=1, metavar="N", help="sessions at once (default 1)")
    p.set_defaults(run=_bench_memory_command)
    p = benches.add_parser(
        "scaling", help="cost over an hour's drive, and of a 40 Hz lidar",
        description="Two simulated drives through an office floor with loops, streamed to one pipeline in this "
                    "process: an hour at 10 Hz with 720-beam scans (per-scan CPU time and memory of the first ten "
                    "minutes after the map stopped growing against the last ten), and six minutes of a 40 Hz "
                    "1,081-beam lidar (its share of one core after the first minute). Prints a row per window, "
                    "the verdicts, and last one JSON object.")
    p.add_argument("--drives", type=name_list, default=["hour", "lidar"], metavar="D,D",
                   help="hour, lidar (default both)")
    p.add_argument("--scale", type=float, default=1.0, metavar="X",
                   help="shorten the drives and their windows by this factor, for a quick look (default 1)")
    p.add_argument("--seed", type=int, default=0, metavar="S", help="random seed (default 0)")
    p.add_argument("--config", default=None, metavar="JSON_OR_PATH",
                   help="session config, JSON or file (default: the defaults)")
    p.set_defaults(run=_bench_scaling_command)
