"""SqliteStore: durable, idempotent, ordered appends."""
from __future__ import annotations

import threading

import pytest

from server.errors import BatchConflict, StaleStamp, UnknownSession
from server.store import SqliteStore


def payload(odom_stamps=(), scan_stamps=()):
    return {
        "odometry": [{"stamp": t, "x": t, "y": 0.0, "theta": 0.0, "covariance": None} for t in odom_stamps],
        "scans": [{"stamp": t, "angle_min": -1.0, "angle_increment": 0.1, "range_min": 0.1, "range_max": 10.0,
                   "ranges": [1.0, 2.0], "intensities": None} for t in scan_stamps],
    }


@pytest.fixture
def store(tmp_path):
    s = SqliteStore(tmp_path / "store.sqlite3")
    yield s
    s.close()


def test_append_assigns_increasing_seq_and_counts(store):
    store.create_session("s1", "one", {})
    a = store.append_batch("s1", "a", payload([1.0, 2.0], [1.5]))
    b = store.append_batch("s1", "b", payload([3.0], [2.5, 3.5]))
    assert (a.seq, a.duplicate, a.odometry, a.scans) == (1, False, 2, 1)
    assert (b.seq, b.duplicate, b.odometry, b.scans) == (2, False, 1, 2)
    rec = store.get_session("s1")
    assert (rec.batches, rec.odometry, rec.scans) == (2, 3, 3)
    assert (rec.last_odometry_stamp, rec.last_scan_stamp) == (3.0, 3.5)
    assert [x.batch_id for x in store.batches_after("s1", 0)] == ["a", "b"]
    assert [x.seq for x in store.batches_after("s1", 1)] == [2]


def test_same_batch_id_same_content_is_a_duplicate_not_reapplied(store):
    store.create_session("s1", "one", {})
    first = store.append_batch("s1", "a", payload([1.0], [1.0]))
    store.append_batch("s1", "b", payload([2.0], [2.0]))
    again = store.append_batch("s1", "a", payload([1.0], [1.0]))   # stamps now old: still acknowledged
    assert again.duplicate and again.seq == first.seq
    assert store.get_session("s1").batches == 2
    assert len(store.batches_after("s1", 0)) == 2


def test_same_batch_id_other_content_conflicts(store):
    store.create_session("s1", "one", {})
    store.append_batch("s1", "a", payload([1.0]))
    with pytest.raises(BatchConflict):
        store.append_batch("s1", "a", payload([1.5]))
    assert store.get_session("s1").batches == 1


@pytest.mark.parametrize("odom, scans, field", [
    ([2.0], [], "odometry[0].stamp"),
    ([1.5], [], "odometry[0].stamp"),
    ([], [3.0], "scans[0].stamp"),
])
def test_stamps_must_be_newer_than_last_accepted(store, odom, scans, field):
    store.create_session("s1", "one", {})
    store.append_batch("s1", "a", payload([1.0, 2.0], [3.0]))
    with pytest.raises(StaleStamp) as err:
        store.append_batch("s1", "b", payload(odom, scans))
    assert err.value.errors[0].field == field
    rec = store.get_session("s1")
    assert (rec.batches, rec.odometry, rec.scans) == (1, 2, 1)


def test_streams_are_ordered_independently(store):
    store.create_session("s1", "one", {})
    store.append_batch("s1", "a", payload([10.0], []))
    store.append_batch("s1", "b", payload([], [5.0]))     # scans have their own clock
    assert store.get_session("s1").last_scan_stamp == 5.0


def test_unknown_and_deleted_sessions(store):
    with pytest.raises(UnknownSession):
        store.get_session("nope")
    with pytest.raises(UnknownSession):
        store.append_batch("nope", "a", payload([1.0]))
    store.create_session("s1", "one", {"fusion": "ci"})
    store.append_batch("s1", "a", payload([1.0]))
    store.delete_session("s1")
    with pytest.raises(UnknownSession):
        store.get_session("s1")
    with pytest.raises(UnknownSession):
        store.delete_session("s1")
    assert store.list_sessions() == []
    assert store.batches_after("s1", 0) == []


def test_reopening_the_file_gives_everything_back(tmp_path):
    path = tmp_path / "store.sqlite3"
    s = SqliteStore(path)
    s.create_session("s1", "one", {"fusion": "icp"})
    s.create_session("s2", "two", {})
    s.append_batch("s1", "a", payload([1.0], [1.0]))
    s.append_batch("s1", "b", payload([2.0], [2.0]))
    s.delete_session("s2")
    s.close()

    s = SqliteStore(path)
    [rec] = s.list_sessions()
    assert (rec.id, rec.name, rec.config, rec.batches, rec.last_scan_stamp) == ("s1", "one", {"fusion": "icp"}, 2, 2.0)
    batches = s.batches_after("s1", 0)
    assert [b.payload for b in batches] == [payload([1.0], [1.0]), payload([2.0], [2.0])]
    assert s.append_batch("s1", "a", payload([1.0], [1.0])).duplicate   # idempotence survives reopening
    assert s.append_batch("s1", "c", payload([3.0])).seq == 3
    s.close()


def test_concurrent_appends_get_distinct_contiguous_seqs(store):
    store.create_session("s1", "one", {})
    results = []

    def post(k):
        results.append(store.append_batch("s1", f"b{k}", {"odometry": [], "scans": []}))

    threads = [threading.Thread(target=post, args=(k,)) for k in range(20)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert sorted(r.seq for r in results) == list(range(1, 21))
