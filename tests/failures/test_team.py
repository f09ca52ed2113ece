"""Labelling as a team: who labelled comes from the deployment (tap_core.identity), each role may
do what it may, and the label log is a hash chain in which an edited, deleted, reordered or
truncated record is found and named (`tap labels verify`)."""

from __future__ import annotations

import json
import shutil
import sqlite3

import pandas as pd
import pytest

from tap_core.cli import main
from tap_core.errors import ConfigError
from tap_core.failures import agreement as ag
from tap_core.failures.label_export import export_csv, export_json
from tap_core.failures.label_import import import_labels
from tap_core.failures.lerobot_queue import queue_summary
from tap_core.failures.queue import episode_title, mix_gold, visible_labels
from tap_core.identity import (
    Actor,
    AuthError,
    PermissionRefused,
    cli_actor,
    page_actor,
    require,
)
from tap_core.store import LabelStore
from tap_core.workspace import FIXTURES, mark_seeded

SECRET = "s3cret-of-the-proxy"


@pytest.fixture
def ws(tmp_path, monkeypatch):
    root = tmp_path / "ws"
    root.mkdir()
    mark_seeded(root)
    monkeypatch.setenv("TAP_WORKSPACE", str(root))
    for var in ("TAP_AUTH", "TAP_AUTH_SECRET", "TAP_USER", "TAP_AUTH_USER_HEADER",
                "TAP_AUTH_NAME_CLAIM", "TAP_AUTH_GROUPS_CLAIM"):
        monkeypatch.delenv(var, raising=False)
    return root


def labelled_store(root) -> tuple[LabelStore, str]:
    url = f"sqlite:///{root / 'results.db'}"
    store = LabelStore(url)
    for uid in ("e1", "e2"):
        store.add_episode(uid=uid, model="tap", success=False, video=f"videos/{uid}.mp4")
    store.add_label(1, "alice", "semantic", "wrong_object", person_role="annotator")
    store.add_label(1, "bob", "execution", "slip", note="first", person_role="annotator")
    store.add_label(2, "alice", "execution", "slip", person_role="annotator")
    store.undo(2, "alice", person_role="annotator")
    store.add_label(1, "carol", "semantic", "wrong_object", role="adjudicator",
                    person_role="reviewer")
    return store, url


def tamper(root, sql: str) -> None:
    with sqlite3.connect(root / "results.db") as conn:
        conn.execute(sql)


def test_an_untouched_log_holds_and_every_tampering_is_named(ws) -> None:
    store, _ = labelled_store(ws)
    verdict = store.verify()
    assert verdict.holds and verdict.records == 5 and "holds: 5 records" in str(verdict)
    store.close()
    cases = [
        ("UPDATE labels SET note = 'second' WHERE id = 2", 2, "edited"),
        ("UPDATE labels SET annotator = 'mallory' WHERE id = 3", 3, "edited"),
        ("DELETE FROM labels WHERE id = 2", 3, "deleted, inserted or moved"),
        ("UPDATE labels SET id = 99 WHERE id = 1", 2, "deleted, inserted or moved"),
        ("DELETE FROM labels WHERE id = 5", None, "deleted from the end"),
    ]
    for i, (sql, where, why) in enumerate(cases):
        copy = ws / f"copy{i}"
        copy.mkdir()
        shutil.copy(ws / "results.db", copy / "results.db")
        tamper(copy, sql)
        reader = LabelStore(f"sqlite:///{copy / 'results.db'}", read_only=True)
        verdict = reader.verify()
        reader.close()
        assert not verdict.holds and verdict.broken_id == where and why in verdict.why, sql


def test_tap_labels_verify_on_the_fixture_store_and_on_a_tampered_copy(ws, capsys) -> None:
    """The fixture store (schema 2) is chained when a copy is first opened for writing; the
    command exits 0 when the chain holds and 1, naming the record, when it does not."""
    shutil.copy(FIXTURES / "results.db", ws / "results.db")
    url = f"sqlite:///{ws / 'results.db'}"
    store = LabelStore(url)
    n = len(store.all_history())
    store.add_label(1, "alice", "semantic", "wrong_object")
    store.close()
    assert main(["labels", "verify", "--store", url]) == 0
    assert f"the label chain holds: {n + 1} records" in capsys.readouterr().out
    tamper(ws, "UPDATE labels SET category = 'execution', subtype = 'slip' "
               "WHERE id = (SELECT max(id) FROM labels)")
    assert main(["labels", "verify", "--store", url]) == 1
    out = capsys.readouterr().out
    assert "the label chain is broken at record" in out and "edited" in out


def test_imports_keep_the_files_identity_and_name_the_importer(ws, tmp_path) -> None:
    store, _ = labelled_store(ws)
    other = LabelStore(f"sqlite:///{tmp_path / 'other.db'}")
    import_labels(other, export_json(store), imported_by="dana")
    rows = other.all_history()
    assert {r.annotator for r in rows} == {"alice", "bob", "carol"}
    assert {r.imported_by for r in rows} == {"dana"}
    assert other.verify().holds and [lab.uid for lab in other.labels()] == \
        [lab.uid for lab in store.labels()]


def test_the_header_mode_refuses_a_request_without_the_proxys_secret(ws, monkeypatch) -> None:
    monkeypatch.setenv("TAP_AUTH", "header")
    with pytest.raises(AuthError, match="TAP_AUTH_SECRET"):
        page_actor({"X-Forwarded-User": "alice"}, "localhost", ws)
    monkeypatch.setenv("TAP_AUTH_SECRET", SECRET)
    for headers in ({"X-Forwarded-User": "alice"},
                    {"X-Forwarded-User": "alice", "X-Tap-Proxy-Secret": "guess"}):
        with pytest.raises(AuthError, match="through its authenticating proxy only"):
            page_actor(headers, "localhost", ws)
    with pytest.raises(AuthError, match="named no user"):
        page_actor({"X-Tap-Proxy-Secret": SECRET}, "localhost", ws)
    actor = page_actor({"x-forwarded-user": "alice", "x-tap-proxy-secret": SECRET}, "0.0.0.0", ws,
                       typed="mallory")
    assert (actor.name, actor.role, actor.verified) == ("alice", "annotator", True)
    groups = {"X-Forwarded-User": "bob", "X-Tap-Proxy-Secret": SECRET,
              "X-Forwarded-Groups": "staff, tap-reviewer"}
    assert page_actor(groups, "localhost", ws).role == "reviewer"
    monkeypatch.setenv("TAP_AUTH_USER_HEADER", "X-Auth-Request-User")
    assert page_actor({"X-Auth-Request-User": "eve", "X-Tap-Proxy-Secret": SECRET}, "::1",
                      ws).name == "eve"


def logged_in(**claims) -> dict:
    """What st.user holds for a login whose ID token carries `claims`."""
    return {"is_logged_in": True, "sub": "0f3a", "provider": "default", **claims}


def test_the_oidc_mode_names_the_person_by_one_claim_and_refuses_a_login_without_it(
        ws, monkeypatch) -> None:
    """The email claim names the person (or TAP_AUTH_NAME_CLAIM's); a token without it, an
    unverified email, a logged-out user and a server without an [auth] section get no page."""
    monkeypatch.setenv("TAP_AUTH", "oidc")
    with pytest.raises(AuthError, match=r"needs an \[auth\] section"):
        page_actor({}, "localhost", ws, oidc_user={})
    with pytest.raises(AuthError, match="log in to use this workbench"):
        page_actor({}, "localhost", ws, oidc_user={"is_logged_in": False})
    actor = page_actor({"X-Forwarded-User": "mallory"}, "0.0.0.0", ws, typed="mallory",
                       oidc_user=logged_in(email="alice@lab.example", email_verified=True,
                                           name="Alice", preferred_username="al"))
    assert actor == Actor("alice@lab.example", "annotator", True, "oidc")
    for claims in ({"name": "Carol"}, {"email": ""}, {"email": ["carol@lab.example"]}):
        with pytest.raises(AuthError, match="has no 'email' claim.*TAP_AUTH_NAME_CLAIM"):
            page_actor({}, "localhost", ws, oidc_user=logged_in(**claims))
    for verified in (False, "false"):
        with pytest.raises(AuthError, match="not verified the email 'eve@lab.example'"):
            page_actor({}, "localhost", ws,
                       oidc_user=logged_in(email="eve@lab.example", email_verified=verified))
    monkeypatch.setenv("TAP_AUTH_NAME_CLAIM", "preferred_username")
    keycloak = logged_in(email="alice@lab.example", email_verified=False,
                         preferred_username="alice")
    assert page_actor({}, "localhost", ws, oidc_user=keycloak).name == "alice"
    with pytest.raises(AuthError, match="has no 'preferred_username' claim"):
        page_actor({}, "localhost", ws, oidc_user=logged_in(email="alice@lab.example"))


def test_an_oidc_login_takes_its_role_from_its_groups_or_roles_json(ws, monkeypatch) -> None:
    monkeypatch.setenv("TAP_AUTH", "oidc")
    role = lambda **claims: page_actor({}, "localhost", ws,  # noqa: E731
                                       oidc_user=logged_in(**claims)).role
    assert role(email="bob@lab.example", groups=["staff", "tap-reviewer"]) == "reviewer"
    assert role(email="bob@lab.example", groups="staff,tap-admin") == "admin"
    assert role(email="bob@lab.example", groups=[7, None]) == "annotator"
    monkeypatch.setenv("TAP_AUTH_GROUPS_CLAIM", "roles")
    assert role(email="bob@lab.example", groups=["tap-admin"]) == "annotator"
    assert role(email="bob@lab.example", roles=["tap-admin"]) == "admin"
    (ws / "roles.json").write_text(json.dumps({"reviewer": ["rita@lab.example"]}))
    assert (role(email="rita@lab.example"), role(email="bob@lab.example")) == \
        ("reviewer", "annotator")


def test_a_name_from_the_login_or_the_proxy_is_checked_like_a_typed_one(ws, monkeypatch) -> None:
    """NFKC-normalized and trimmed; a control, format or bidi character or a mix of scripts is
    refused, by the claim or header it came from (no page: AuthError)."""
    monkeypatch.setenv("TAP_AUTH", "oidc")
    name = lambda value: page_actor({}, "localhost", ws,  # noqa: E731
                                    oidc_user=logged_in(email=value)).name
    assert name(" ａｌｉｃｅ@lab.example ") == "alice@lab.example"
    for forged, why in (("alice\u202e@lab.example", "bidi"), ("al\u200bice@lab.example", "bidi"),
                        ("\u0430lice@lab.example", "mixes scripts"), ("x" * 300, "characters")):
        with pytest.raises(AuthError, match=f"the login's 'email' claim names nobody.*{why}"):
            name(forged)
    monkeypatch.setenv("TAP_AUTH", "header")
    monkeypatch.setenv("TAP_AUTH_SECRET", SECRET)
    with pytest.raises(AuthError, match="the proxy's user header names nobody.*mixes scripts"):
        page_actor({"X-Forwarded-User": "\u0430lice", "X-Tap-Proxy-Secret": SECRET}, "::1", ws)


def test_local_mode_serves_loopback_only_and_says_names_are_unverified(ws) -> None:
    actor = page_actor({}, "localhost", ws, typed=" alice ")
    assert (actor.name, actor.role, actor.verified) == ("alice", "admin", False)
    assert page_actor({}, "127.0.0.1", ws).name is None
    with pytest.raises(AuthError, match="loopback only"):
        page_actor({}, "0.0.0.0", ws, typed="alice")


def test_roles_come_from_roles_json_and_each_refusal_is_named(ws, monkeypatch) -> None:
    (ws / "roles.json").write_text(json.dumps({"admin": ["root"], "reviewer": ["rita"]}))
    ann = page_actor({}, "localhost", ws, typed="alice")
    rev = page_actor({}, "localhost", ws, typed="rita")
    adm = page_actor({}, "localhost", ws, typed="root")
    assert (ann.role, rev.role, adm.role) == ("annotator", "reviewer", "admin")
    require(ann, "label", annotator="alice")
    with pytest.raises(PermissionRefused, match="may not label as 'bob'"):
        require(ann, "label", annotator="bob")
    with pytest.raises(PermissionRefused, match=r"alice \(annotator\) may not adjudicate"):
        require(ann, "adjudicate")
    require(rev, "adjudicate")
    with pytest.raises(PermissionRefused, match=r"rita \(reviewer\) may not import"):
        require(rev, "import")
    require(adm, "import")
    (ws / "roles.json").write_text('{"admin": "root"}')
    with pytest.raises(ConfigError, match="roles.json must be"):
        page_actor({}, "localhost", ws, typed="alice")


def test_the_cli_acts_as_the_environments_user_in_its_role(ws, monkeypatch, tmp_path, capsys):
    store, url = labelled_store(ws)
    doc = tmp_path / "labels.json"
    doc.write_text(export_json(store))
    (ws / "roles.json").write_text(json.dumps({"admin": ["root"]}))
    fresh = f"sqlite:///{tmp_path / 'fresh.db'}"
    LabelStore(fresh).close()
    monkeypatch.setenv("TAP_USER", "alice")
    assert cli_actor(ws).role == "annotator"
    assert main(["labels", "import", str(doc), "--store", fresh]) != 0
    assert "alice (annotator) may not import" in capsys.readouterr().err
    assert LabelStore(fresh).all_history() == []
    monkeypatch.setenv("TAP_USER", "root")
    assert main(["labels", "import", str(doc), "--store", fresh]) == 0
    assert {r.imported_by for r in LabelStore(fresh).all_history()} == {"root"}


def test_gold_episodes_come_every_fifth_in_an_annotators_queue_unmarked() -> None:
    eps = pd.DataFrame({"id": range(1, 13), "model": "tap"})
    mixed = mix_gold(eps, {2, 9, 11})
    assert list(mixed.id) == [1, 3, 4, 5, 2, 6, 7, 8, 10, 9, 12, 11]
    assert set(mixed.columns) == set(eps.columns)  # nothing marks them
    assert list(mix_gold(eps, set()).id) == list(range(1, 13))


def test_a_viewer_sees_no_gold_answer_and_while_blind_only_their_own_label(ws) -> None:
    store, _ = labelled_store(ws)
    store.add_label(1, "dana", "execution", "slip", role="gold", person_role="admin")
    current = store.labels(1)
    names = lambda labs: sorted((lab.annotator, lab.role) for lab in labs)  # noqa: E731
    assert names(visible_labels(current, "alice", False, False)) == [
        ("alice", "annotator"), ("bob", "annotator"), ("carol", "adjudicator")]
    assert names(visible_labels(current, "alice", True, False)) == [("alice", "annotator")]
    assert ("dana", "gold") in names(visible_labels(current, "dana", False, True))


def test_accuracy_on_gold_and_kappa_against_the_others_per_annotator(ws, capsys) -> None:
    """Four gold episodes: alice matches 3, bob 1; alice and bob agree on 2 of 4."""
    store = LabelStore(f"sqlite:///{ws / 'results.db'}")
    for i in range(4):
        store.add_episode(uid=f"g{i}", model="tap", success=False)
    gold = ["execution", "semantic", "execution", "semantic"]
    alice = ["execution", "semantic", "execution", "execution"]
    bob = ["semantic", "semantic", "semantic", "execution"]
    for ep, (g, a, b) in enumerate(zip(gold, alice, bob, strict=True), start=1):
        sub = {"execution": "slip", "semantic": "wrong_object"}
        store.add_label(ep, "dana", g, sub[g], role="gold")
        store.add_label(ep, "alice", a, sub[a])
        store.add_label(ep, "bob", b, sub[b])
    q = ag.annotator_quality(ag.current_table(store), resamples=200).set_index("annotator")
    assert list(q.index) == ["alice", "bob"]
    assert (q.loc["alice", "gold_correct"], q.loc["bob", "gold_correct"]) == (3, 1)
    assert q.loc["alice", "gold_accuracy"] == 0.75 and q.loc["alice", "gold_n"] == 4
    assert 0.0 < q.loc["alice", "gold_lo"] < 0.75 < q.loc["alice", "gold_hi"] <= 1.0
    # alice vs bob agree on episodes 2 and 4: p_o = 0.5, p_e = 3/4 * 1/4 + 1/4 * 3/4 = 0.375,
    # kappa = (0.5 - 0.375) / (1 - 0.375) = 0.2
    assert q.loc["alice", "kappa"] == pytest.approx(0.2) == q.loc["bob", "kappa"]
    assert q.loc["alice", "kappa_lo"] <= 0.2 <= q.loc["alice", "kappa_hi"]
    assert q.loc["alice", "kappa_n"] == 4
    assert main(["labels", "stats", "--store", f"sqlite:///{ws / 'results.db'}"]) == 0
    assert "alice: gold 3/4 [" in capsys.readouterr().out
    # exports carry gold apart from the annotators, and import again as gold
    for kind, text in (("json", export_json(store)), ("csv", export_csv(store))):
        other = LabelStore(f"sqlite:///{ws / f'{kind}.db'}")
        import_labels(other, text, kind, name=f"x.{kind}")
        assert sorted((lab.annotator, lab.role) for lab in other.labels(1)) == [
            ("alice", "annotator"), ("bob", "annotator"), ("dana", "gold")]
        other.close()


def test_what_queueing_says_counts_the_failure_queue_and_titles_say_what_is_known(ws) -> None:
    store = LabelStore(f"sqlite:///{ws / 'results.db'}")
    ids = [store.add_episode(uid=f"i{k}", source="import", model="widowx_250", success=ok)
           for k, ok in enumerate((True, None, True, False))]
    queued = [(f"ep{k}", i) for k, i in enumerate(ids)]
    assert queue_summary(store, queued) == ("2 are in the failure queue (2 successful episodes "
                                            "are stored but not queued for failure labelling)")
    assert queue_summary(store, queued[1:2]) == "1 is in the failure queue"
    nan = float("nan")
    assert episode_title({"id": 838, "source": "import", "model": "widowx_250", "task": "",
                          "scenario": "", "seed": nan, "trial": nan}) == "#838 imported / widowx_250"
    assert episode_title({"id": 5, "source": "sim", "model": "tap", "task": "t",
                          "scenario": "standard", "seed": 30001.0, "trial": 2}) == \
        "#5 tap / t / standard / seed 30001 / trial 2"
