"""cairn evaluate: APE / AAE / RPE on synthetic trajectories with known errors, the KS test,
the CLI through files, the plot, and agreement with the shared scorer."""
from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from cairn.clients.cli import main
from cairn.clients.evaluate import (Alignment, EvaluationError, associate, evaluate_trajectory,
                              ks_two_sample, relative_errors)
from cairn.frontends.pose2d import compose, wrap_angle
from cairn.graph.exports import write_tum_trajectory

SCORE_PY = Path(__file__).resolve().parents[2] / "shared" / "bench" / "score.py"


def loop_trajectory(n: int = 400, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """A robot driving a wobbly loop: stamps (n,) s at 10 Hz, poses (n, 3) map frame."""
    rng = np.random.default_rng(seed)
    steps = np.column_stack([np.full(n, 0.2), np.zeros(n), 0.03 + 0.02 * rng.standard_normal(n)])
    poses = [np.array([1.0, -2.0, 0.3])]
    for step in steps[1:]:
        poses.append(compose(poses[-1], step))
    return 100.0 + 0.1 * np.arange(n), np.array(poses)


def moved(a2b, poses) -> np.ndarray:
    """The whole trajectory expressed through one rigid transform a2b."""
    return compose(np.broadcast_to(a2b, poses.shape), poses)


# -- figures on known errors ---------------------------------------------------

def test_a_rigidly_moved_copy_has_no_error_after_alignment():
    stamps, ref = loop_trajectory()
    est = moved(np.array([5.0, -3.0, 1.2]), ref)
    result = evaluate_trajectory(stamps, ref, stamps, est)
    assert result.ape.rmse < 1e-9 and result.ape.max < 1e-9
    assert result.aae.max < 1e-7
    for k in (1, 10, 100):
        assert result.rpe[k].translation_m.mean < 1e-9 and result.rpe[k].rotation_deg.mean < 1e-7
    assert result.association.coverage == 1.0


def test_without_alignment_a_constant_offset_is_the_error():
    stamps, ref = loop_trajectory()
    est = ref + np.array([0.3, -0.4, 0.0])   # translated 0.5 m in the map frame
    aligned = evaluate_trajectory(stamps, ref, stamps, est)
    assert aligned.ape.rmse < 1e-9
    # Anchoring at the first pose: the offset is removed there too (the first poses coincide)...
    anchored = evaluate_trajectory(stamps, ref, stamps, est, alignment=Alignment.FIRST_POSE)
    assert anchored.ape.max < 1e-9
    # ...but a heading error in the first pose alone swings everything after it about that pose
    est_first_off = ref.copy()
    est_first_off[0, 2] += math.radians(5.0)
    anchored = evaluate_trajectory(stamps, ref, stamps, est_first_off, alignment=Alignment.FIRST_POSE)
    assert anchored.aae.final == pytest.approx(5.0, abs=1e-9)
    radius_m = np.hypot(*(ref[:, :2] - ref[0, :2]).T)
    np.testing.assert_allclose(anchored.ape_m, 2 * radius_m * math.sin(math.radians(2.5)), atol=1e-9)
    # The SE(2) fit uses every position, so it is not thrown by one pose
    assert evaluate_trajectory(stamps, ref, stamps, est_first_off).ape.max < 1e-9


def test_a_heading_bias_shows_as_aae_and_in_rotational_rpe_not_translational():
    stamps, ref = loop_trajectory()
    est = ref.copy()
    est[:, 2] = wrap_angle(est[:, 2] + math.radians(2.0))   # positions exact, heading off by 2°
    result = evaluate_trajectory(stamps, ref, stamps, est)
    assert result.ape.max < 1e-9
    assert result.aae.mean == pytest.approx(2.0, abs=1e-9) and result.aae.std < 1e-9
    assert result.aae.final == pytest.approx(2.0, abs=1e-9)
    # A constant heading offset cancels in relative rotations but rotates relative translations
    assert result.rpe[1].rotation_deg.mean < 1e-9
    assert result.rpe[1].translation_m.mean == pytest.approx(2 * 0.2 * math.sin(math.radians(1.0)), rel=1e-3)


def test_position_noise_of_known_sigma():
    stamps, ref = loop_trajectory(n=4000)
    sigma_m = 0.05
    rng = np.random.default_rng(1)
    est = ref.copy()
    est[:, :2] += sigma_m * rng.standard_normal((len(ref), 2))
    result = evaluate_trajectory(stamps, ref, stamps, est)
    # Isotropic 2D Gaussian noise: APE is Rayleigh, rmse = sigma·√2, mean = sigma·√(π/2)
    assert result.ape.rmse == pytest.approx(sigma_m * math.sqrt(2), rel=0.03)
    assert result.ape.mean == pytest.approx(sigma_m * math.sqrt(math.pi / 2), rel=0.03)
    assert result.ape.rmse ** 2 == pytest.approx(result.ape.mean ** 2 + result.ape.std ** 2, rel=1e-9)
    # Relative translation over any separation differences two independent errors: rmse = 2·sigma
    assert result.rpe[10].translation_m.rmse == pytest.approx(2 * sigma_m, rel=0.05)


def test_heading_noise_of_known_sigma():
    stamps, ref = loop_trajectory(n=4000)
    sigma_deg = 1.5
    est = ref.copy()
    est[:, 2] += np.radians(sigma_deg) * np.random.default_rng(2).standard_normal(len(ref))
    result = evaluate_trajectory(stamps, ref, stamps, est, alignment=Alignment.FIRST_POSE)
    # |N(0, σ²)| has mean σ·√(2/π); rotational RPE differences two: rmse σ·√2
    assert result.aae.mean == pytest.approx(sigma_deg * math.sqrt(2 / math.pi), rel=0.04)
    assert result.rpe[1].rotation_deg.rmse == pytest.approx(sigma_deg * math.sqrt(2), rel=0.04)


def test_rpe_over_k_poses_sees_a_single_jump_k_times():
    stamps, ref = loop_trajectory(n=300)
    est = ref.copy()
    est[150:, :2] = ref[150:, :2] + np.array([0.1, 0.0])   # a 10 cm jump between poses 149 and 150
    t1, _ = relative_errors(ref, est, 1)
    assert np.count_nonzero(t1 > 1e-9) == 1 and t1.max() == pytest.approx(0.1)
    t10, _ = relative_errors(ref, est, 10)
    assert np.count_nonzero(t10 > 1e-9) == 10
    assert relative_errors(ref, est, 300)[0].size == 0


# -- association -----------------------------------------------------------------

def test_association_takes_the_nearest_stamp_within_5_ms():
    ref_stamps = np.array([0.0, 1.0, 2.0, 3.0])
    ref = np.zeros((4, 3))
    est_stamps = np.array([0.004, 0.9, 1.003, 2.006, 2.9981])
    est = np.arange(15, dtype=float).reshape(5, 3)
    pairs = associate(ref_stamps, ref, est_stamps, est)
    np.testing.assert_array_equal(pairs.stamps, [0.0, 1.0, 3.0])    # 2.006 is 6 ms off
    np.testing.assert_array_equal(pairs.est_poses[:, 0], [0.0, 6.0, 12.0])
    assert pairs.coverage == 0.75


def test_too_few_pairs_is_an_error():
    stamps, ref = loop_trajectory(n=10)
    with pytest.raises(EvaluationError, match="only 0 of 10"):
        evaluate_trajectory(stamps, ref, stamps + 1.0, ref)


# -- Kolmogorov–Smirnov --------------------------------------------------------------

def test_ks_tells_different_error_distributions_apart_and_not_equal_ones():
    rng = np.random.default_rng(0)
    small = np.abs(rng.normal(0.0, 0.05, 500))
    large = np.abs(rng.normal(0.0, 0.20, 500))
    same = np.abs(rng.normal(0.0, 0.05, 500))
    assert ks_two_sample(small, large).differ
    assert ks_two_sample(small, large).p_value < 1e-10
    assert not ks_two_sample(small, same).differ
    assert ks_two_sample(small, same).statistic < 0.1


# -- the command ------------------------------------------------------------------

def write_case(tmp_path: Path) -> tuple[Path, Path, Path]:
    """Reference, a good estimate (2 cm noise) and a poor one (20 cm noise, 3° heading bias)."""
    stamps, ref = loop_trajectory()
    rng = np.random.default_rng(3)
    good = moved(np.array([2.0, 1.0, 0.5]), ref + np.column_stack([0.02 * rng.standard_normal((len(ref), 2)),
                                                                     np.zeros(len(ref))]))
    poor = ref + np.column_stack([0.2 * rng.standard_normal((len(ref), 2)), np.full(len(ref), math.radians(3))])
    paths = tmp_path / "ref.tum", tmp_path / "good.tum", tmp_path / "poor.tum"
    for path, poses in zip(paths, (ref, good, poor)):
        write_tum_trajectory(path, stamps, poses)
    return paths


def test_cli_json_round_trip_with_two_estimates(tmp_path, capsys):
    ref, good, poor = write_case(tmp_path)
    assert main(["evaluate", str(ref), str(good), str(poor), "--json"]) == 0
    report = json.loads(capsys.readouterr().out)
    first, second = report["estimates"]
    assert (first["name"], second["name"]) == ("good.tum", "poor.tum")
    assert first["coverage"] == 1.0 and first["matched"] == 400
    assert first["ape_m"]["rmse"] == pytest.approx(0.02 * math.sqrt(2), rel=0.15)
    assert first["alignment"]["theta_deg"] == pytest.approx(-math.degrees(0.5), abs=0.1)
    assert second["aae_deg"]["mean"] == pytest.approx(3.0, abs=0.2)   # 3° bias, plus the fit's own tilt
    assert set(first["rpe"]) == {"1", "10", "100"}
    assert report["ks"]["ape"]["differ"] and report["ks"]["aae"]["differ"]
    assert report["ks"]["ape"]["p_value"] < 1e-6


def test_cli_table_and_no_align(tmp_path, capsys):
    ref, good, _ = write_case(tmp_path)
    assert main(["evaluate", str(ref), str(good)]) == 0
    table = capsys.readouterr().out
    assert "APE rmse (m)" in table and "RPE100 t mean (m)" in table and "Kolmogorov" not in table
    assert main(["evaluate", str(ref), str(good), "--no-align", "--json"]) == 0
    report = json.loads(capsys.readouterr().out)
    # good.tum sits 2 m away and turned: anchoring at the first pose leaves only noise-driven error
    assert report["estimates"][0]["alignment"]["method"] == "first-pose"
    assert report["estimates"][0]["ape_m"]["mean"] < 1.0


def test_cli_errors_without_a_traceback(tmp_path, capsys):
    ref, good, poor = write_case(tmp_path)
    assert main(["evaluate", str(ref), str(tmp_path / "absent.tum")]) == 1
    assert "no such trajectory file" in capsys.readouterr().err
    assert main(["evaluate", str(ref), str(good), str(poor), str(good)]) == 1
    assert "one or two estimates" in capsys.readouterr().err
    (tmp_path / "bad.tum").write_text("1.0 2.0\n")
    assert main(["evaluate", str(ref), str(tmp_path / "bad.tum")]) == 1
    assert "columns" in capsys.readouterr().err


def test_plot_is_a_png(tmp_path, capsys):
    pytest.importorskip("matplotlib")
    from PIL import Image

    ref, good, poor = write_case(tmp_path)
    out = tmp_path / "eval.png"
    assert main(["evaluate", str(ref), str(good), str(poor), "--plot", str(out)]) == 0
    with Image.open(out) as image:
        assert image.format == "PNG"
        assert image.size[0] > 800 and image.size[1] > 400


def test_matplotlib_is_imported_only_for_a_plot(tmp_path):
    ref, good, _ = write_case(tmp_path)
    code = ("import sys; from cairn.clients.cli import main; "
            f"assert main(['evaluate', {str(ref)!r}, {str(good)!r}]) == 0; "
            "assert 'matplotlib' not in sys.modules")
    subprocess.run([sys.executable, "-c", code], cwd=Path(__file__).resolve().parents[1], check=True,
                   capture_output=True)


# -- agreement with the shared scorer ------------------------------------------------------

@pytest.mark.skipif(not SCORE_PY.is_file(), reason=f"{SCORE_PY} is absent (../shared not beside the checkout)")
def test_figures_agree_with_the_shared_scorer(tmp_path, capsys):
    stamps, ref = loop_trajectory(n=500, seed=4)
    rng = np.random.default_rng(5)
    # Drifting estimate: noisy increments, a few missing poses and slightly jittered stamps
    steps = np.diff(ref[:, :2], axis=0)
    est = ref.copy()
    est[1:, :2] = ref[0, :2] + np.cumsum(steps * (1.02 + 0.05 * rng.standard_normal((len(steps), 1))), axis=0)
    est[:, 2] = wrap_angle(ref[:, 2] + np.cumsum(0.002 * rng.standard_normal(len(ref))))
    keep = rng.random(len(ref)) > 0.05
    est_stamps = stamps + rng.uniform(-0.004, 0.004, len(ref))
    ref_path, est_path = tmp_path / "ref.tum", tmp_path / "est.tum"
    write_tum_trajectory(ref_path, stamps, ref)
    write_tum_trajectory(est_path, est_stamps[keep], est[keep])

    scored = json.loads(subprocess.run([sys.executable, str(SCORE_PY), str(ref_path), str(est_path), "--json"],
                                       capture_output=True, text=True, check=True).stdout)
    assert main(["evaluate", str(ref_path), str(est_path), "--json"]) == 0
    ours = json.loads(capsys.readouterr().out)["estimates"][0]
    assert ours["coverage"] == pytest.approx(scored["coverage"], abs=1e-12)
    assert ours["ape_m"]["rmse"] == pytest.approx(scored["ate_rmse"], abs=1e-6)
    assert ours["rpe"]["1"]["t_m"]["mean"] == pytest.approx(scored["rpe1_t"], abs=1e-6)
    assert ours["rpe"]["100"]["t_m"]["mean"] == pytest.approx(scored["rpe100_t"], abs=1e-6)
    assert ours["aae_deg"]["mean"] == pytest.approx(scored["ate_rot"], abs=1e-6)
    assert main(["evaluate", str(ref_path), str(est_path), "--json", "--no-align"]) == 0
    anchored = json.loads(capsys.readouterr().out)["estimates"][0]
    assert anchored["ape_m"]["final"] == pytest.approx(scored["final_t"], abs=1e-6)
    assert anchored["aae_deg"]["final"] == pytest.approx(scored["final_r"], abs=1e-6)
