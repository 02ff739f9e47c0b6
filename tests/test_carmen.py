"""CARMEN FLASER reader/writer pair: synthetic logs through io.StringIO, and the shared Intel log."""
from __future__ import annotations

import gzip
import io
import math
from pathlib import Path

import numpy as np
import pytest

from cairn.clients.carmen import CarmenFormatError, CarmenLog, CarmenScan, read_carmen_log, write_carmen_log
from cairn.frontends.errors import CairnError

SHARED = Path(__file__).resolve().parents[1].parent / "shared"
INTEL_LOG = SHARED / "data" / "carmen" / "intel-corrected.log.gz"

SYNTHETIC = """\
# message formats defined: PARAM SYNC ODOM FLASER
# PARAM param_name param_value
PARAM robot_frontlaser_offset 0.0 nohost 0
ODOM 0 0 0 0 0 0 0.000246 pippo 0.000246
FLASER 4 1.0 2.0 80.0 3.5 0.5 0.25 0.1 0.6 0.3 0.2 10.5 pippo 10.5
NEFF 15
ODOM 0.1 0 0 0 0 0 10.7 pippo 10.7

FLASER 4 1.5 80.0 2.5 3.0 1.0 0.5 0.2 1.1 0.6 0.25 11.0 pippo 11.0
"""


def synthetic_log() -> CarmenLog:
    return read_carmen_log(io.StringIO(SYNTHETIC))


def random_scans(n: int, beams: int, rng: np.random.Generator) -> list[CarmenScan]:
    return [CarmenScan(stamp=100.0 + 0.2 * i,
                       ranges=np.round(rng.uniform(0.1, 30.0, beams), 3),
                       odom=rng.uniform(-5, 5, 3), reference=rng.uniform(-5, 5, 3))
            for i in range(n)]


def test_reads_flaser_fields_and_skips_other_messages():
    carmen = synthetic_log()
    assert len(carmen) == 2
    first, second = carmen
    assert first.stamp == pytest.approx(10.5)
    np.testing.assert_allclose(first.ranges, [1.0, 2.0, 80.0, 3.5])
    # odometry is the odom_* triple, the reference is the corrected x y theta
    np.testing.assert_allclose(first.odom, [0.6, 0.3, 0.2])
    np.testing.assert_allclose(first.reference, [0.5, 0.25, 0.1])
    np.testing.assert_allclose(second.odom, [1.1, 0.6, 0.25])
    assert carmen.params == {"robot_frontlaser_offset": "0.0"}


def test_max_range_defaults_to_largest_value_and_can_be_given():
    assert synthetic_log().max_range_m == pytest.approx(80.0)
    assert read_carmen_log(io.StringIO(SYNTHETIC), max_range_m=50.0).max_range_m == 50.0


@pytest.mark.parametrize("beams, increment", [(180, math.pi / 180), (181, math.pi / 180), (4, math.pi / 4)])
def test_beam_angles_even_and_odd_counts(beams, increment):
    scan = CarmenScan(stamp=0.0, ranges=np.ones(beams), odom=np.zeros(3), reference=np.zeros(3))
    assert scan.angle_min == pytest.approx(-math.pi / 2)
    assert scan.angle_increment == pytest.approx(increment)
    if beams % 2:  # odd: the last beam points exactly left
        assert scan.angle_min + (beams - 1) * scan.angle_increment == pytest.approx(math.pi / 2)


def test_round_trip_through_stringio():
    rng = np.random.default_rng(0)
    scans = random_scans(5, 181, rng)
    buffer = io.StringIO()
    write_carmen_log(buffer, scans, params={"robot_frontlaser_offset": "0.0"})
    buffer.seek(0)
    carmen = read_carmen_log(buffer)
    assert len(carmen) == 5
    assert carmen.params == {"robot_frontlaser_offset": "0.0"}
    for written, read in zip(scans, carmen):
        assert read.stamp == pytest.approx(written.stamp, abs=1e-6)
        np.testing.assert_allclose(read.ranges, written.ranges, atol=1e-4)
        np.testing.assert_allclose(read.odom, written.odom, atol=1e-6)
        np.testing.assert_allclose(read.reference, written.reference, atol=1e-6)


def test_round_trip_through_gzip_file(tmp_path):
    scans = random_scans(3, 180, np.random.default_rng(0))
    path = tmp_path / "sim.log.gz"
    write_carmen_log(path, scans)
    with open(path, "rb") as f:
        assert f.read(2) == b"\x1f\x8b"
    carmen = read_carmen_log(path)
    assert len(carmen) == 3 and carmen.source == str(path)
    np.testing.assert_allclose(carmen.odometry, [s.odom for s in scans], atol=1e-6)
    # an open binary gzip stream reads the same
    with open(path, "rb") as f:
        assert len(read_carmen_log(f)) == 3


@pytest.mark.parametrize("line, reason", [
    ("FLASER 4 1.0 2.0 3.0 0 0 0 0 0 0 1.0 host 1.0", "needs 15 fields"),
    ("FLASER four 1 2 3 4 0 0 0 0 0 0 1.0 host 1.0", "beam count"),
    ("FLASER 4 1.0 x 3.0 4.0 0 0 0 0 0 0 1.0 host 1.0", "non-numeric"),
    ("FLASER 4 1.0 nan 3.0 4.0 0 0 0 0 0 0 1.0 host 1.0", "NaN"),
    ("FLASER 4 1.0 -2.0 3.0 4.0 0 0 0 0 0 0 1.0 host 1.0", "negative range"),
])
def test_malformed_line_names_its_number(line, reason):
    text = "PARAM a 1 host 0\n" + "# comment\n" + line + "\n"
    with pytest.raises(CarmenFormatError, match=reason) as err:
        read_carmen_log(io.StringIO(text))
    assert "<stream>:3" in str(err.value)
    assert isinstance(err.value, CairnError)


def test_missing_file_is_a_clear_error(tmp_path):
    with pytest.raises(CarmenFormatError, match="no such CARMEN log"):
        read_carmen_log(tmp_path / "absent.log")


def test_steady_clock_restamps_non_increasing_logs():
    scans = random_scans(3, 4, np.random.default_rng(0))
    scans[2] = CarmenScan(stamp=scans[1].stamp, ranges=scans[2].ranges, odom=scans[2].odom,
                          reference=scans[2].reference)
    carmen = CarmenLog(scans=scans, max_range_m=30.0)
    assert not carmen.stamps_increasing
    steady = carmen.with_steady_clock()
    assert steady.stamps_increasing
    np.testing.assert_allclose(steady.stamps, scans[0].stamp + np.arange(3))


@pytest.mark.skipif(not INTEL_LOG.exists(), reason=f"shared data absent: {INTEL_LOG} (../shared beside the checkout)")
def test_intel_log_facts():
    carmen = read_carmen_log(INTEL_LOG)
    assert len(carmen) == 910
    assert {s.beams for s in carmen} == {180}
    assert carmen[0].angle_increment == pytest.approx(math.pi / 180)
    assert 50.0 <= carmen.max_range_m <= 82.0
    ranges = np.concatenate([s.ranges for s in carmen])
    no_return = ranges >= carmen.max_range_m
    assert 0 < no_return.mean() < 0.1  # some beams saw nothing, most did
    assert carmen.stamps[-1] - carmen.stamps[0] == pytest.approx(2651, abs=5)
    # the same file read through an open plain-text stream
    with gzip.open(INTEL_LOG, "rt") as f:
        again = read_carmen_log(f)
    np.testing.assert_array_equal(again.references, carmen.references)
