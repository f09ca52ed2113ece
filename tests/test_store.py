"""LabelStore: append-only labels with history and undo, schema versions, concurrent writers,
a writer killed mid-transaction, export/import round trips, agreement statistics; the store
tests run against SQLite and against a real PostgreSQL server started by a fixture."""

from __future__ import annotations

import glob
import json
import multiprocessing as mp
import os
import shutil
import signal
import socket
import sqlite3
import subprocess
import tempfile
import time
import uuid
from pathlib import Path

import pytest
import sqlalchemy as sa

from tap_core.errors import LabelStoreError
from tap_core.failures import agreement as ag
from tap_core.failures.label_export import export_csv, export_json
from tap_core.failures.label_import import import_labels
from tap_core.store import SCHEMA_VERSION, LabelStore, labels_table, meta_table
from tests.conftest import require_or_skip

# ---- a PostgreSQL server for the session (Debian's postgresql package) --------------------


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _pg_bin() -> Path | None:
    found = sorted(glob.glob("/usr/lib/postgresql/*/bin/initdb"))
    return Path(found[-1]).parent if found else None


@pytest.fixture(scope="session")
def pg_server():
    """Start a throwaway PostgreSQL server on a free local port; yields a URL maker."""
    bindir = _pg_bin()
    if bindir is None:
        require_or_skip("postgres", "PostgreSQL server binaries not found (apt-get install postgresql)")
    try:
        import psycopg  # noqa: F401
    except ImportError:
        require_or_skip("postgres", "psycopg is not installed (pip install 'psycopg[binary]')")
    # not under pytest's tmp folder: that is private to the test user (root) and the server
    # runs as another user
    base = Path(tempfile.mkdtemp(prefix="tap-pg-"))
    data, port = base / "data", _free_port()
    prefix: list[str] = []
    if os.geteuid() == 0:  # the server refuses to run as root
        if shutil.which("runuser") is None:
            require_or_skip("postgres", "running as root and runuser is missing to drop to the postgres user")
        try:
            import pwd

            pw = pwd.getpwnam("postgres")
        except KeyError:
            require_or_skip("postgres", "running as root and there is no 'postgres' user to run the server")
        os.chown(base, pw.pw_uid, pw.pw_gid)
        prefix = ["runuser", "-u", "postgres", "--"]
    run = dict(capture_output=True, text=True, timeout=60)
    init = subprocess.run(
        [*prefix, str(bindir / "initdb"), "-D", str(data), "-A", "trust", "-U", "tap", "--no-sync"],
        **run,
    )
    if init.returncode != 0:
        require_or_skip("postgres", f"initdb failed: {init.stderr.strip()[:300]}")
    opts = f"-p {port} -k {base} -c listen_addresses=127.0.0.1 -c fsync=off"
    start = subprocess.run(
        [
            *prefix,
            str(bindir / "pg_ctl"),
            "-D",
            str(data),
            "-o",
            opts,
            "-l",
            str(base / "log"),
            "-w",
            "start",
        ],
        **run,
    )
    if start.returncode != 0:
        require_or_skip("postgres", f"PostgreSQL did not start: {start.stderr.strip()[:300]}")
    admin = sa.create_engine(
        f"postgresql+psycopg://tap@127.0.0.1:{port}/postgres", isolation_level="AUTOCOMMIT"
    )

    def make_url() -> str:
        name = f"t_{uuid.uuid4().hex[:12]}"
        with admin.connect() as conn:
            conn.exec_driver_sql(f"CREATE DATABASE {name}")
        return f"postgresql+psycopg://tap@127.0.0.1:{port}/{name}"

    yield make_url
    admin.dispose()
    subprocess.run(
        [*prefix, str(bindir / "pg_ctl"), "-D", str(data), "-m", "immediate", "stop"], **run
    )
    shutil.rmtree(base, ignore_errors=True)


@pytest.fixture(params=["sqlite", "postgresql"])
def store_url(request, tmp_path):
    """The same store tests on SQLite and on PostgreSQL."""
    if request.param == "sqlite":
        return f"sqlite:///{tmp_path / 'labels.db'}"
    return request.getfixturevalue("pg_server")()


def _episode(store: LabelStore, **kw) -> int:
    fields = dict(
        model="tap",
        checkpoint="c",
        task="carrot",
        scenario="standard",
        seed=0,
        trial=0,
        success=False,
        partial=False,
        steps=20,
        video="v.mp4",
    )
    fields.update(kw)
    return store.add_episode(**fields)


# ---- store behaviour (SQLite and PostgreSQL) ----------------------------------------------


def test_episode_fields_round_trip(store_url):
    store = LabelStore(store_url)
    sugg = {"category": "semantic", "subtype": "freezing", "evidence": "EE still"}
    ep = store.add_episode(
        model="tap",
        checkpoint="ck/final",
        task="carrot",
        scenario="viewpoint",
        seed=3,
        trial=7,
        success=False,
        partial=True,
        steps=60,
        video="v/a.mp4",
        trace="v/a.npz",
        suggestion=sugg,
        extras={"entire": 0.0},
        source="sim",
    )
    got = store.episode(ep)
    assert (got["model"], got["seed"], got["trial"], got["partial"], got["steps"]) == (
        "tap",
        3,
        7,
        True,
        60,
    )
    assert got["suggestion"] == sugg and got["extras"] == {"entire": 0.0}
    assert store.episodes(failures_only=True)[0]["id"] == ep
    res = store.results()
    assert res.loc[0, "suggestion_category"] == "semantic" and res.loc[0, "extras.entire"] == 0.0
    with pytest.raises(LabelStoreError, match="unknown episode fields"):
        store.add_episode(modle="tap")
    with pytest.raises(LabelStoreError, match="source 'robot'"):
        store.add_episode(source="robot")


def test_relabel_keeps_history_and_undo_reverts(store_url):
    store = LabelStore(store_url)
    ep = _episode(store)
    first = store.add_label(ep, "ann", "execution", "slip", onset_frame=4, note="n1")
    store.add_label(ep, "ann", "semantic", "freezing")
    store.add_label(ep, "bob", "semantic", "wrong_object")
    current = {lab.annotator: (lab.category, lab.subtype) for lab in store.labels(ep)}
    assert current == {"ann": ("semantic", "freezing"), "bob": ("semantic", "wrong_object")}
    back = store.undo(ep, "ann")
    assert back.id == first and back.onset_frame == 4 and back.note == "n1"
    assert {lab.annotator: lab.subtype for lab in store.labels(ep)}["ann"] == "slip"
    assert store.undo(ep, "ann") is None
    assert [lab.annotator for lab in store.labels(ep)] == ["bob"]
    with pytest.raises(LabelStoreError, match="nothing to undo"):
        store.undo(ep, "ann")
    kinds = [(h.annotator, h.kind, h.subtype) for h in store.history(ep)]
    assert kinds == [
        ("ann", "label", "slip"),
        ("ann", "label", "freezing"),
        ("bob", "label", "wrong_object"),
        ("ann", "undo", None),
        ("ann", "undo", None),
    ]


def test_bad_labels_are_refused_and_nothing_is_written(store_url):
    store = LabelStore(store_url)
    ep = _episode(store)
    with pytest.raises(LabelStoreError, match="category 'wrong'"):
        store.add_label(ep, "ann", "wrong")
    with pytest.raises(LabelStoreError, match="not a execution subtype"):
        store.add_label(ep, "ann", "execution", "freezing")
    with pytest.raises(LabelStoreError, match="no episode with id 999"):
        store.add_label(999, "ann", "semantic", "freezing")
    with pytest.raises(LabelStoreError, match="annotator name"):
        store.add_label(ep, "  ", "semantic")
    with pytest.raises(LabelStoreError, match="'adjudicated' is reserved"):
        store.add_label(ep, "adjudicated", "semantic")
    assert store.history(ep) == []


def test_newer_schema_is_refused(store_url):
    store = LabelStore(store_url)
    assert store.schema_version() == SCHEMA_VERSION
    with store.engine.begin() as conn:
        conn.execute(meta_table.update().values(value=str(SCHEMA_VERSION + 1)))
    store.close()
    with pytest.raises(LabelStoreError, match=f"schema version {SCHEMA_VERSION + 1}, newer"):
        LabelStore(store_url)


def _writer(url: str, ep: int, name: str, n: int) -> None:
    store = LabelStore(url)
    for i in range(n):
        store.add_label(ep, name, "semantic" if i % 2 else "execution", note=str(i))
    store.close()


def test_four_concurrent_writers_lose_nothing(store_url):
    store = LabelStore(store_url)
    ep = _episode(store)
    ctx = mp.get_context("fork")
    procs = [ctx.Process(target=_writer, args=(store_url, ep, f"w{k}", 250)) for k in range(4)]
    for p in procs:
        p.start()
    for p in procs:
        p.join(120)
    assert [p.exitcode for p in procs] == [0, 0, 0, 0]
    rows = store.history(ep)
    assert len(rows) == 1000
    for k in range(4):
        assert sorted(int(r.note) for r in rows if r.annotator == f"w{k}") == list(range(250))
    assert len({r.uid for r in rows}) == 1000


def test_export_import_json_is_lossless(store_url, tmp_path):
    src = LabelStore(store_url)
    a, b = _episode(src, seed=1), _episode(src, seed=2, suggestion={"category": "semantic"})
    src.add_label(a, "ann", "execution", "slip", onset_frame=3, note="x", confidence=0.5)
    src.add_label(a, "ann", "semantic", "freezing")
    src.undo(a, "ann")
    src.add_label(b, "bob", "semantic", "wrong_object")
    src.add_label(b, "judge", "semantic", "wrong_direction", role="adjudicator")
    text = export_json(src)
    dst = LabelStore(f"sqlite:///{tmp_path / 'copy.db'}")
    rep = import_labels(dst, text)
    assert (rep.episodes_added, rep.labels_added, rep.labels_skipped) == (2, 5, 0)

    assert json.loads(export_json(dst))["episodes"] == json.loads(text)["episodes"]
    again = import_labels(dst, text)  # merging twice adds nothing
    assert (again.episodes_added, again.episodes_matched, again.labels_added) == (0, 2, 0)
    assert len(dst.all_history()) == 5


# ---- SQLite-specific durability ------------------------------------------------------------


def test_a_file_that_is_not_a_database_is_refused(tmp_path):
    (tmp_path / "notes.db").write_text("these are my notes, not a database" * 40)
    with pytest.raises(LabelStoreError, match="cannot open the label store .*notes.db"):
        LabelStore(f"sqlite:///{tmp_path / 'notes.db'}")
    assert (tmp_path / "notes.db").read_text().startswith("these are my notes")


def test_sqlite_uses_wal_and_busy_timeout(tmp_path):
    store = LabelStore(f"sqlite:///{tmp_path / 'x.db'}")
    with store.engine.connect() as conn:
        assert conn.exec_driver_sql("PRAGMA journal_mode").scalar() == "wal"
        assert conn.exec_driver_sql("PRAGMA busy_timeout").scalar() == 30000


def _killed_writer(url: str, ep: int, log: str) -> None:
    store = LabelStore(url)
    with open(log, "a") as fh:
        for i in range(100):
            uid = str(uuid.uuid4())
            store.add_label(ep, "victim", "execution", "slip", note=str(i), uid=uid)
            fh.write(uid + "\n")
            fh.flush()
        with store._write() as conn:  # an open transaction, killed before it commits
            for _ in range(200):
                conn.execute(
                    labels_table.insert().values(
                        uid=str(uuid.uuid4()),
                        episode_id=ep,
                        annotator="victim",
                        role="annotator",
                        kind="label",
                        category="semantic",
                        note="uncommitted",
                        created_at="x",
                    )
                )
            fh.write("IN-TRANSACTION\n")
            fh.flush()
            time.sleep(60)


def test_sigkill_mid_transaction_keeps_committed_labels(tmp_path):
    url = f"sqlite:///{tmp_path / 'kill.db'}"
    store = LabelStore(url)
    ep = _episode(store)
    log = tmp_path / "committed.txt"
    proc = mp.get_context("fork").Process(target=_killed_writer, args=(url, ep, str(log)))
    proc.start()
    deadline = time.time() + 60
    while time.time() < deadline and "IN-TRANSACTION" not in (
        log.read_text() if log.exists() else ""
    ):
        time.sleep(0.02)
    os.kill(proc.pid, signal.SIGKILL)
    proc.join(10)
    assert proc.exitcode == -signal.SIGKILL
    store.close()
    con = sqlite3.connect(tmp_path / "kill.db")
    assert con.execute("PRAGMA integrity_check").fetchone()[0] == "ok"
    con.close()
    committed = [u for u in log.read_text().split() if u != "IN-TRANSACTION"]
    assert len(committed) == 100
    stored = LabelStore(url).label_uids()
    assert set(committed) <= stored
    assert len(stored) == 100  # the uncommitted transaction left nothing behind


# ---- CSV merge and agreement ---------------------------------------------------------------


def test_csv_export_merges_without_duplicates(tmp_path):
    a = LabelStore(f"sqlite:///{tmp_path / 'a.db'}")
    eps = [_episode(a, seed=i) for i in range(3)]
    a.add_label(eps[0], "ann", "execution", "slip", onset_frame=2)
    a.add_label(eps[1], "ann", "semantic", "freezing")
    csv_text = export_csv(a)
    b = LabelStore(f"sqlite:///{tmp_path / 'b.db'}")
    import_labels(b, export_json(a))  # same episodes (uids)
    b.add_label(1, "bob", "semantic", "wrong_object")
    rep = import_labels(b, csv_text, "csv")  # the labelled two only
    assert (rep.episodes_added, rep.episodes_matched, rep.labels_added) == (0, 2, 0)
    rep = import_labels(a, export_csv(b), "csv")
    assert (rep.labels_added, rep.labels_skipped) == (1, 2)
    got = {(lab.episode_id, lab.annotator): lab.subtype for lab in a.labels()}
    assert got == {(1, "ann"): "slip", (2, "ann"): "freezing", (1, "bob"): "wrong_object"}
    header = csv_text.splitlines()[0].split(",")
    assert "ann.category" in header and "adjudicated.category" in header


def test_csv_holds_the_labelled_episodes_with_the_pages_id_unless_all_are_asked(tmp_path):
    import csv
    import io

    a = LabelStore(f"sqlite:///{tmp_path / 'a.db'}")
    eps = [_episode(a, seed=i) for i in range(4)]
    a.add_label(eps[1], "ann", "execution", "slip")
    a.add_label(eps[3], "ann", "semantic", "freezing")
    a.undo(eps[3], "ann")  # an undone label is still the episode's history: kept
    rows = list(csv.DictReader(io.StringIO(export_csv(a))))
    assert [int(r["episode"]) for r in rows] == [eps[1], eps[3]]
    assert [r["ann.category"] for r in rows] == ["execution", ""]
    every = list(csv.DictReader(io.StringIO(export_csv(a, labelled_only=False))))
    assert [int(r["episode"]) for r in every] == eps
    b = LabelStore(f"sqlite:///{tmp_path / 'b.db'}")
    _episode(b, seed=98), _episode(b, seed=99)  # other ids: an import matches by uid
    rep = import_labels(b, export_csv(a), "csv")
    assert (rep.episodes_added, rep.labels_added) == (2, 1)
    (ep,) = [e for e in b.episodes() if b.labels(e["id"])]
    assert ep["uid"] == a.episode(eps[1])["uid"] and ep["id"] != eps[1]
    assert [(lab.annotator, lab.subtype) for lab in b.labels(ep["id"])] == [("ann", "slip")]


def test_cohen_kappa_matches_hand_computation(tmp_path):
    store = LabelStore(f"sqlite:///{tmp_path / 'k.db'}")
    # ann vs bob on 4 episodes: agree on 3 -> p_o = 0.75; marginals ann (3 exe, 1 sem),
    # bob (2 exe, 2 sem) -> p_e = 0.75*0.5 + 0.25*0.5 = 0.5; kappa = (0.75-0.5)/0.5 = 0.5
    pairs = [
        ("execution", "execution"),
        ("execution", "execution"),
        ("execution", "semantic"),
        ("semantic", "semantic"),
    ]
    for i, (x, y) in enumerate(pairs):
        ep = _episode(store, seed=i)
        store.add_label(ep, "ann", x)
        store.add_label(ep, "bob", y)
    table = ag.current_table(store)
    res = ag.agreement(table)
    assert res.method == "cohen" and res.n_episodes == 4
    assert res.kappa == pytest.approx(0.5)
    dis = ag.disagreements(table, level="category")
    assert dis.episode_id.tolist() == [3]
    store.add_label(3, "judge", "semantic", role="adjudicator")
    assert ag.disagreements(ag.current_table(store)).empty
    ref = ag.reference_labels(ag.current_table(store))
    assert ref.category.tolist() == ["execution", "execution", "semantic", "semantic"]
    shares = ag.shares(ref, by=("model",))
    assert shares.execution_share.tolist() == [0.5]


def test_fleiss_kappa_for_three_annotators(tmp_path):
    from statsmodels.stats.inter_rater import fleiss_kappa

    store = LabelStore(f"sqlite:///{tmp_path / 'f.db'}")
    votes = [
        ("execution",) * 3,
        ("semantic",) * 3,
        ("execution", "execution", "semantic"),
        ("semantic", "semantic", "unclear"),
    ]
    for i, row in enumerate(votes):
        ep = _episode(store, seed=i)
        for name, cat in zip(("a", "b", "c"), row, strict=True):
            store.add_label(ep, name, cat)
    res = ag.agreement(ag.current_table(store))
    # counts per episode over (execution, semantic, unclear)
    expected = fleiss_kappa([[3, 0, 0], [0, 3, 0], [2, 1, 0], [0, 2, 1]])
    assert res.method == "fleiss" and res.kappa == pytest.approx(expected)
    assert set(res.pairwise) == {"a vs b", "a vs c", "b vs c"}


def test_suggestion_agreement_counts_only_the_labels_made_without_the_suggestion_on_screen(
        tmp_path):
    store = LabelStore(f"sqlite:///{tmp_path / 's.db'}")
    for i, (sugg, human) in enumerate(
        [("semantic", "semantic"), ("execution", "execution"), ("semantic", "execution")]
    ):
        ep = _episode(store, seed=i, suggestion={"category": sugg, "subtype": None})
        store.add_label(ep, "ann", human, suggestion_shown=False)
    for shown in (True, None):  # labelled beside the suggestion, or not known: left out
        ep = _episode(store, seed=10 + int(bool(shown)), suggestion={"category": "semantic"})
        store.add_label(ep, "ann", "execution", suggestion_shown=shown)
    res = ag.suggestion_agreement(store)
    assert res.n_episodes == 3
    # p_o = 2/3; p_e = (2/3*1/3 + 1/3*2/3) = 4/9 -> kappa = (2/3-4/9)/(5/9) = 0.4
    assert res.kappa == pytest.approx(0.4)


def _uidless_file(n: int) -> str:
    """A label file of n episodes without uids, one label each."""

    src = LabelStore("sqlite://")
    for i in range(n):
        _episode(src, seed=i, trial=i)
        src.add_label(i + 1, "ann", "semantic", "wrong_object")
    doc = json.loads(export_json(src))
    for rec in doc["episodes"]:
        rec.pop("uid")
        for lab in rec["history"]:
            lab.pop("uid", None)
    return json.dumps(doc)


def _merger(url: str, text: str) -> None:

    store = LabelStore(url)
    import_labels(store, text, "json", "labels.json")
    store.close()


def test_concurrent_merges_store_what_sequential_ones_do(store_url):
    text = _uidless_file(30)
    ctx = mp.get_context("fork")
    procs = [ctx.Process(target=_merger, args=(store_url, text)) for _ in range(8)]
    for p in procs:
        p.start()
    for p in procs:
        p.join(120)
    assert [p.exitcode for p in procs] == [0] * 8
    _merger(store_url, text)  # and once more, after them
    store = LabelStore(store_url)
    assert len(store.episodes()) == 30
    assert sum(len(store.labels(e["id"])) for e in store.episodes()) == 30


def test_distinct_uids_never_collapse_and_an_ambiguous_record_is_refused(store_url):

    store = LabelStore(store_url)
    doc = json.loads(_uidless_file(1))
    rec = doc["episodes"][0]
    doc["episodes"] = [{**rec, "uid": f"u{k}"} for k in range(3)]
    import_labels(store, json.dumps(doc), "json", "three.json")
    assert sorted(e["uid"] for e in store.episodes()) == ["u0", "u1", "u2"]
    assert all(len(store.labels(e["id"])) == 1 for e in store.episodes())
    before = len(store.history(store.episodes()[0]["id"]))
    doc["episodes"] = [rec]  # no uid, and three stored episodes have its fields
    with pytest.raises(LabelStoreError, match=r"no uid and matches 3 stored episodes"):
        import_labels(store, json.dumps(doc), "json", "ambiguous.json")
    assert len(store.history(store.episodes()[0]["id"])) == before


def test_a_merge_reads_the_stored_episodes_once(store_url, monkeypatch):

    store, text = LabelStore(store_url), _uidless_file(40)
    calls = []
    real = LabelStore.episodes
    monkeypatch.setattr(LabelStore, "episodes",
                        lambda self, *a, **k: calls.append(1) or real(self, *a, **k))
    import_labels(store, text, "json", "labels.json")
    assert len(calls) == 1  # an index, not a scan per record


def test_a_stored_uid_is_a_named_error_or_with_if_new_the_stored_episode(store_url):
    store = LabelStore(store_url)
    first = _episode(store, uid="same")
    with pytest.raises(LabelStoreError, match=r"uid 'same' is already stored \(id \d+\)"):
        _episode(store, uid="same")
    assert _episode(store, uid="same", if_new=True) == first
    assert len(store.episodes()) == 1
