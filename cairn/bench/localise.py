"""``cairn bench localise``: map a noisy shared log, then localise a replay of it in that map.

1. ``noisy_odometry.py`` makes the noisy log and the reference (as ``cairn bench slam``);
2. a mapping session (:class:`~graph.pipeline.SlamPipeline`, default config) replays the
   log; its final snapshot's occupancy grid is written as ROS map_server PGM + YAML and
   read back — the bytes a ``POST /v1/maps`` upload or a ``{"map": {"session_id"}}``
   session would store;
3. a localisation session (:class:`~graph.localisation.LocalisationPipeline`) in that
   map replays the same log; its initial pose is the log's first odometry pose, which
   is the mapping session's map frame (its first keyframe is that pose);
4. both trajectories are written as TUM and scored by ``score.py``.

What the score measures: ``ate_rmse`` after the least-squares SE(2) alignment of each
estimate to the reference, i.e. how well each trajectory's shape agrees with the
corrected log. The localisation estimate can be no truer than the map it is matched
against, and the map was built from the same noisy log, so this measures localisation
*plus* the map's own error, not localisation in a surveyed map.

With ``via_http`` both sessions run in a server: the mapping session by ``cairn replay``'s
code, the map taken with ``{"map": {"session_id": ...}}``, the localisation replay the same.
"""
from __future__ import annotations

import io
import json
import time
from pathlib import Path
from typing import Any, Callable

from cairn.bench.slam import check_shared_dir, feed_log, load_log, make_noisy_case, referee_scorer

DEFAULT_OUT = Path("/tmp/cairn-bench-localise")


def localise_in_process(carmen, map_pgm: bytes, map_yaml: str, est_path: Path,
                        config: dict[str, Any] | None = None) -> dict[str, Any]:
    """Replay ``carmen`` through a localisation pipeline in the given map; returns its status and wall time."""
    # Imported here: gtsam and the map modules load only for this command
    from cairn.graph.config import SessionConfig
    from cairn.graph.exports import write_tum_trajectory
    from cairn.graph.localisation import LocalisationPipeline
    from cairn.graph.localisation_map import LocalisationMap
    from cairn.graph.render import read_map_yaml

    first = carmen[0].odom
    loc = {"initial_pose": {"x": float(first[0]), "y": float(first[1]), "theta": float(first[2])},
           **(config or {}).get("localisation", {})}
    session_config = SessionConfig.model_validate({**(config or {}), "localisation": loc})
    grid = read_map_yaml(io.StringIO(map_yaml), map_pgm.encode() if isinstance(map_pgm, str) else map_pgm)
    lmap = LocalisationMap(grid, occupied_threshold=session_config.localisation.occupied_threshold)
    t0 = time.perf_counter()
    pipeline = LocalisationPipeline(session_config, lmap)
    feed_log(pipeline, carmen)
    snap = pipeline.snapshot()
    wall_s = time.perf_counter() - t0
    write_tum_trajectory(est_path, snap.stamps, snap.poses)
    return {"wall_s": wall_s, "scans": len(carmen), "status": pipeline.status()}


def map_of(est_status_snapshot) -> tuple[bytes, str]:
    """PGM bytes and YAML text of a snapshot's occupancy grid at the default map config."""
    from cairn.graph.config import MapConfig
    from cairn.graph.occupancy import occupancy_from_snapshot
    from cairn.graph.render import render_map_yaml, render_pgm

    cfg = MapConfig()
    grid = occupancy_from_snapshot(est_status_snapshot, cfg.resolution_m, cfg)
    return render_pgm(grid), render_map_yaml(grid, "map.pgm")


def bench_localise(shared: str | Path | None = None, building: str = "intel", level: str = "medium", seed: int = 1,
                   out_dir: Path = DEFAULT_OUT, max_scans: int | None = None,
                   mapping_config: dict[str, Any] | None = None,
                   emit: Callable[[str], None] = lambda line: None) -> dict[str, Any]:
    """Run the four steps; returns the figures of the mapping and the localisation estimates."""
    shared = check_shared_dir(shared)
    case = make_noisy_case(shared, building, level, seed, Path(out_dir))
    carmen = load_log(case.log_path, max_scans)
    score = referee_scorer(shared)
    out = Path(out_dir)
    mapping_tum, loc_tum = out / f"{case.name}-mapping.tum", out / f"{case.name}-localisation.tum"
    # 2. the mapping session
    snapshot = _mapping_snapshot(carmen, mapping_tum, mapping_config)
    pgm, yaml = map_of(snapshot)
    (out / f"{case.name}-map.pgm").write_bytes(pgm)
    (out / f"{case.name}-map.yaml").write_text(yaml.replace("image: map.pgm", f"image: {case.name}-map.pgm"))
    emit(f"map: {case.name}-map.pgm/.yaml in {out}")
    # 3. the localisation session
    run = localise_in_process(carmen, pgm, yaml, loc_tum)
    rows = {}
    for name, path in (("mapping", mapping_tum), ("localisation", loc_tum)):
        rows[name] = score(case.ref_path, path)
        emit(f"{name:<13} ate_rmse {rows[name]['ate_rmse']:.4f} m  rpe1_t {rows[name]['rpe1_t']:.4f} m  "
             f"coverage {rows[name]['coverage']:.3f}")
    emit(f"localisation: {run['scans']} scans in {run['wall_s']:.1f} s "
         f"({run['scans'] / max(run['wall_s'], 1e-9):.0f} scans/s); {json.dumps(run['status']['localisation'])}")
    return {"bench": "localise", "case": case.name, "reference": str(case.ref_path),
            "mapping_tum": str(mapping_tum), "localisation_tum": str(loc_tum),
            "mapping": rows["mapping"], "localisation": rows["localisation"],
            "localisation_wall_s": round(run["wall_s"], 2), "localisation_status": run["status"]["localisation"]}


def _mapping_snapshot(carmen, est_path: Path, config: dict[str, Any] | None = None):
    """Replay through a SlamPipeline like ``cairn bench slam``, settle it as a flush would, keep its snapshot."""
    from cairn.graph.config import SessionConfig
    from cairn.graph.exports import write_tum_trajectory
    from cairn.graph.pipeline import SlamPipeline

    pipeline = SlamPipeline(SessionConfig.model_validate(config or {}))
    feed_log(pipeline, carmen)
    pipeline.settle()
    snap = pipeline.snapshot()
    write_tum_trajectory(est_path, snap.stamps, snap.poses)
    return snap

