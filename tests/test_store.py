"""SqliteStore: durable, idempotent, ordered appends."""
from __future__ import annotations

import sqlite3
import threading

import pytest

from cairn.server.errors import BatchConflict, IdempotencyKeyInUse, StaleStamp, StorageFull, UnknownSession
from cairn.server.store import SqliteStore, StoreCorrupt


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


# -- durability settings and atomicity ------------------------------------------------
def test_the_store_runs_with_wal_and_an_fsync_per_commit(store):
    assert store.durability() == {"journal_mode": "wal", "synchronous": "full"}
    # what SQLite reports on a connection of its own, too: the journal mode is the file's
    db = sqlite3.connect(store.path)
    try:
        assert db.execute("PRAGMA journal_mode").fetchone()[0] == "wal"
    finally:
        db.close()


def test_a_failure_in_the_middle_of_an_append_leaves_nothing(store):
    store.create_session("s1", "one", {})
    store.append_batch("s1", "a", payload([1.0], [1.0]))
    # a trigger makes the second statement of the append (the session's counters) fail, after its batch row
    db = sqlite3.connect(store.path, isolation_level=None)
    db.execute("CREATE TRIGGER fail_counters BEFORE UPDATE OF batches ON sessions "
               "BEGIN SELECT RAISE(ABORT, 'injected failure'); END")
    try:
        with pytest.raises(sqlite3.DatabaseError, match="injected failure"):
            store.append_batch("s1", "b", payload([2.0], [2.0]))
        assert [b.batch_id for b in store.batches_after("s1", 0)] == ["a"]     # no half-written batch
        rec = store.get_session("s1")
        assert (rec.batches, rec.scans, rec.last_scan_stamp) == (1, 1, 1.0)
    finally:
        db.execute("DROP TRIGGER fail_counters")
        db.close()
    assert store.append_batch("s1", "b", payload([2.0], [2.0])).seq == 2     # and the store goes on


def test_a_full_store_refuses_with_507_and_keeps_what_it_acknowledged(tmp_path):
    s = SqliteStore(tmp_path / "full.sqlite3", max_bytes=256 * 1024)
    try:
        s.create_session("s1", "one", {})
        s.create_session("s2", "two", {})
        big = {"odometry": [], "scans": [{"stamp": 0.0, "angle_min": -1.0, "angle_increment": 0.01,
                                          "range_min": 0.1, "range_max": 10.0, "ranges": [1.234567] * 2000,
                                          "intensities": None}]}
        acknowledged = []
        with pytest.raises(StorageFull) as full:
            for k in range(1000):
                big["scans"][0]["stamp"] = float(k)
                acknowledged.append(s.append_batch("s1", f"b{k}", big).seq)
        assert full.value.status == 507 and "CAIRN_MAX_STORE_BYTES" in full.value.detail
        assert 0 < len(acknowledged) < 1000
        assert [b.seq for b in s.batches_after("s1", 0, limit=10_000)] == acknowledged
        assert s.get_session("s1").batches == len(acknowledged)
        # space comes back when a session goes: appends resume where they stopped
        s.delete_session("s2")
        s.delete_session("s1")
        s.create_session("s4", "four", {})
        assert s.append_batch("s4", "a", payload([1.0], [1.0])).seq == 1
    finally:
        s.close()


# -- a damaged file ---------------------------------------------------------------------
def _stored(path):
    s = SqliteStore(path)
    s.create_session("s1", "one", {})
    for k in range(200):
        s.append_batch("s1", f"b{k}", payload([float(k)], [float(k)]))
    s.close()


@pytest.mark.parametrize("damage", ["garbage", "truncated", "empty", "header", "page"])
def test_a_damaged_file_is_refused_not_started_afresh(tmp_path, damage):
    path = tmp_path / "store.sqlite3"
    _stored(path)
    data = path.read_bytes()
    if damage == "garbage":
        path.write_bytes(b"this is not a database" * 100)
    elif damage == "truncated":
        path.write_bytes(data[: len(data) // 2])
    elif damage == "empty":
        path.write_bytes(b"")
    elif damage == "header":
        path.write_bytes(data[:16] + bytes(84) + data[100:])
    else:   # one page of the log zeroed: the file opens, its sessions list, but the log cannot be read back
        page = 4096 * (len(data) // 4096 // 2)
        path.write_bytes(data[:page] + bytes(4096) + data[page + 4096:])
    damaged = path.read_bytes()
    with pytest.raises(StoreCorrupt) as refused:
        SqliteStore(path)
    assert str(path) in str(refused.value) and "backup" in str(refused.value)
    assert path.read_bytes() == damaged   # left as it was, for whoever repairs it


def test_a_new_store_is_created_where_none_was(tmp_path):
    path = tmp_path / "new" / "store.sqlite3"
    s = SqliteStore(path)
    try:
        assert s.list_sessions() == [] and path.exists()
        assert not list(path.parent.glob("*.new*"))
    finally:
        s.close()


def test_an_idempotency_key_names_one_live_session_per_owner(store):
    store.create_session("s1", "one", {}, owner="a", idempotency_key="k", request_digest="d1")
    store.create_session("s2", "two", {}, owner="b", idempotency_key="k", request_digest="d1")   # another owner
    assert store.session_by_idempotency_key("a", "k").id == "s1"
    assert store.session_by_idempotency_key(None, "k") is None
    with pytest.raises(IdempotencyKeyInUse):
        store.create_session("s3", "three", {}, owner="a", idempotency_key="k", request_digest="d1")
    store.delete_session("s1")   # a deleted session frees its key
    assert store.session_by_idempotency_key("a", "k") is None
    assert store.create_session("s4", "four", {}, owner="a", idempotency_key="k").id == "s4"
