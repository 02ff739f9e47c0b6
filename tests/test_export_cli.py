"""``cairn export`` against the real server, and the g2o file re-solved as Cairn solved it."""
from __future__ import annotations

import io
import json

import gtsam
import numpy as np
import pytest
from conftest import LiveServer
from gtsam.symbol_shorthand import X
from PIL import Image

from cairn.clients.carmen import CarmenLog, CarmenScan
from cairn.clients.cli import main as cairn
from cairn.clients.client import CairnClient
from cairn.clients.replay import replay_log
from cairn.bench.sim import l_shaped_floor, simulate_run
from cairn.graph.exports import read_g2o, read_tum_trajectory

PRIOR_SIGMAS = np.array([1e-6, 1e-6, 1e-8])   # FIX 0: the gauge


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    s = LiveServer(tmp_path_factory.mktemp("export") / "cairn-data")
    s.start()
    yield s
    s.stop()


@pytest.fixture(scope="module")
def session(server):
    """A drive round the L-shaped floor with loops, lines off: the pose graph is the whole estimate."""
    run = simulate_run(l_shaped_floor(), 120, np.random.default_rng(0), "medium", scan_period_s=0.4, n_beams=180)
    carmen = CarmenLog(scans=[CarmenScan(stamp=float(t), ranges=s.ranges, odom=o, reference=r)
                              for t, s, o, r in zip(run.stamps, run.scans, run.odom_poses, run.true_poses)],
                       max_range_m=run.scans[0].range_max, range_min_m=run.scans[0].range_min)
    with CairnClient(server.url) as client:
        return replay_log(client, carmen, "export-me", config={"lines": {"enabled": False}}, progress=False)


def solve_g2o(text: str, robust: bool) -> tuple[np.ndarray, np.ndarray]:
    """(vertices as written, vertices re-solved from them) of a Cairn g2o file; its kernels if ``robust``."""
    poses, edges = read_g2o(io.StringIO(text))
    comments = [line.split()[1:] for line in text.splitlines() if line.startswith("# CAIRN_")]
    (kernel,) = [c for c in comments if c[0] == "CAIRN_KERNEL"]
    assert kernel[1] == "Cauchy"
    kinds = [c for c in comments if c[0] == "CAIRN_EDGE"]
    assert len(kinds) == len(edges)
    graph, initial = gtsam.NonlinearFactorGraph(), gtsam.Values()
    for i, p in sorted(poses.items()):
        initial.insert(X(i), gtsam.Pose2(*p))
    graph.add(gtsam.PriorFactorPose2(X(0), gtsam.Pose2(*poses[0]), gtsam.noiseModel.Diagonal.Sigmas(PRIOR_SIGMAS)))
    for e, (_, i, j, kind, is_robust) in zip(edges, kinds):
        assert (int(i), int(j)) == (e.i, e.j)
        noise = gtsam.noiseModel.Gaussian.Information(e.information)
        if robust and is_robust == "1":
            noise = gtsam.noiseModel.Robust.Create(gtsam.noiseModel.mEstimator.Cauchy.Create(float(kernel[2])), noise)
        graph.add(gtsam.BetweenFactorPose2(X(e.i), X(e.j), gtsam.Pose2(*e.measurement), noise))
    params = gtsam.LevenbergMarquardtParams()
    params.setRelativeErrorTol(1e-10)
    params.setMaxIterations(100)
    result = gtsam.LevenbergMarquardtOptimizer(graph, initial, params).optimize()
    before = np.array([poses[i] for i in sorted(poses)])
    after = np.array([[result.atPose2(X(i)).x(), result.atPose2(X(i)).y(), result.atPose2(X(i)).theta()]
                      for i in sorted(poses)])
    return before, after


def test_export_writes_every_product(server, session, tmp_path, capsys):
    out = {p: tmp_path / f"lab.{p}" for p in ("tum", "g2o", "pgm", "png", "geojson")}
    assert cairn(["export", "export-me", "--url", server.url, *[a for p, path in out.items()
                                                                for a in (f"--{p}", str(path))]]) == 0
    printed = capsys.readouterr().out
    assert all(f"{p}: {path}" in printed for p, path in out.items())
    stamps, poses = read_tum_trajectory(out["tum"])
    assert len(stamps) == session.scans_sent == 120
    assert out["pgm"].read_bytes().startswith(b"P5")
    yaml = (tmp_path / "lab.yaml").read_text()
    assert "image: lab.pgm" in yaml and "resolution: 0.05" in yaml
    assert Image.open(out["png"]).size == Image.open(out["pgm"]).size
    assert json.loads(out["geojson"].read_text())["type"] == "FeatureCollection"
    g2o = out["g2o"].read_text()
    vertices, _ = read_g2o(out["g2o"])
    stamp_lines = [line.split() for line in g2o.splitlines() if line.startswith("# CAIRN_STAMP")]
    assert len(stamp_lines) == len(vertices) and float(stamp_lines[0][3]) == pytest.approx(stamps[0])


def test_the_g2o_re_solved_with_its_kernels_is_cairns_estimate(server, session):
    with CairnClient(server.url) as client:
        text = client.graph_g2o(session.session_id)
    assert "# CAIRN_KERNEL Cauchy 1" in text and " loop 1\n" in text
    before, robust = solve_g2o(text, robust=True)
    _, plain = solve_g2o(text, robust=False)
    moved_robust = np.hypot(*(robust[:, :2] - before[:, :2]).T).max()
    moved_plain = np.hypot(*(plain[:, :2] - before[:, :2]).T).max()
    print(f"re-solved: with the kernels poses move at most {moved_robust * 1000:.2f} mm, "
          f"without {moved_plain * 1000:.2f} mm")
    assert moved_robust < 0.005


def test_an_unknown_session_lists_the_known_ones(server, session, tmp_path, capsys):
    assert cairn(["export", "nope", "--url", server.url, "--tum", str(tmp_path / "x.tum")]) == 1
    err = capsys.readouterr().err
    assert "no session with id or name 'nope'; sessions: " in err and f"{session.session_id} (export-me)" in err
