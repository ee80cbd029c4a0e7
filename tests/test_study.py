"""The study: its database, its HTTP API, restarts, export and learning over HTTP."""

from __future__ import annotations

import csv
import json
import shutil
import sqlite3

import pytest
import torch

pytest.importorskip("starlette")
pytest.importorskip("httpx2")

from starlette.testclient import TestClient  # noqa: E402

from torchpref import ActiveLearner, QueryPool, envs  # noqa: E402
from torchpref.errors import StudyError, UnsupportedError, ValidationError  # noqa: E402
from torchpref.population import ask_together  # noqa: E402
from torchpref.study import SCHEMA_VERSION, Store, Study, StudyConfig, pool_identity  # noqa: E402
from torchpref.study.scheduler import Scheduler  # noqa: E402
from torchpref.study.server import create_app  # noqa: E402
from torchpref.study.store import hash_token, outcome_of  # noqa: E402

from .conftest import SHORT_SAMPLER  # noqa: E402


def make_config(pool_dir, **kw):
    pool = QueryPool.load(pool_dir)
    # the study tests check the study's plumbing, not the posterior: a short sampler warm-up
    options = dict(queries=6, batch_size=3, samples=100, frames=3, fps=5, sampler_options=SHORT_SAMPLER)
    options.update(kw)
    return StudyConfig(task="driver", pool=str(pool_dir), pool_identity=pool_identity(pool), **options)


@pytest.fixture(scope="module")
def study_template(tmp_path_factory, driver_pool):
    directory = tmp_path_factory.mktemp("study") / "template"
    created, admin = Study.create(directory, make_config(driver_pool), workers=1, progress=False)
    created.store.close()  # no connection left to add or drop the -shm file while it is copied
    return directory, admin


@pytest.fixture
def study(tmp_path, study_template):
    template, admin = study_template
    directory = tmp_path / "study"
    # SQLite's shared-memory index (-shm) is rebuilt on open; another thread's connection may
    # create or delete it while the folder is copied
    shutil.copytree(template, directory, ignore=shutil.ignore_patterns("*-shm"))
    s = Study(directory)
    s.admin = admin
    return s


def answer_all(client, token, choose=lambda q: "left", limit=200):
    """Answer every query of a participant through the API; the queries seen, in order."""
    seen = []
    headers = {"Authorization": f"Bearer {token}"}
    for _ in range(limit):
        body = client.get("/api/query", headers=headers).json()
        if body.get("done"):
            assert client.app.rounds.wait_idle()  # the final checkpoint, after the last answer
            return seen
        if body.get("preparing"):
            client.app.rounds.wait_idle()
            continue
        reply = client.post(
            "/api/answer", headers=headers, json={"query": body["query"], "answer": choose(body)}
        )
        assert reply.status_code == 200, reply.text
        seen.append(body)
    raise AssertionError("the study did not end")


# ---- the database ----------------------------------------------------------------------------


def test_every_connection_runs_wal_with_full_sync(study):
    db = study.store.connection()
    assert db.execute("PRAGMA journal_mode").fetchone()[0] == "wal"
    assert db.execute("PRAGMA synchronous").fetchone()[0] == 2  # FULL
    assert db.execute("PRAGMA busy_timeout").fetchone()[0] > 0
    # a second connection (another thread's) gets the per-connection settings too
    other = Store(study.store.path)
    assert other.connection().execute("PRAGMA synchronous").fetchone()[0] == 2


def test_answers_are_append_only(study):
    p = study.add_participant()
    Scheduler(study).advance(p["participant"])
    q = study.store.current_query(p["participant"])
    study.store.record_answer(p["participant"], q.id, "left")
    db = study.store.connection()
    for statement in ("UPDATE answers SET answer = 'right'", "DELETE FROM answers"):
        with pytest.raises(sqlite3.IntegrityError, match="append-only"):
            db.execute(statement)
    assert study.store.queries(p["participant"])[0].answer == "left"


def test_tokens_are_stored_only_as_hashes(study):
    p = study.add_participant("ann")
    assert len(p["token"]) >= 22  # 128 bits or more, URL-safe
    raw = study.store.path.read_bytes()
    assert p["token"].encode() not in raw and study.admin.encode() not in raw
    assert study.store.read("SELECT token_hash FROM participants")[0][0] == hash_token(p["token"])
    assert p["url"].endswith(f"/?token={p['token']}")


# The schema of version 1, frozen as it was written, to test the migration.
SCHEMA_V1 = """
CREATE TABLE meta (key TEXT PRIMARY KEY, value TEXT NOT NULL);
CREATE TABLE participants (id TEXT PRIMARY KEY, number INTEGER NOT NULL UNIQUE, name TEXT,
    token_hash TEXT NOT NULL UNIQUE, seed INTEGER NOT NULL, created_at REAL NOT NULL, revoked_at REAL);
CREATE TABLE trajectories (id INTEGER PRIMARY KEY, clip TEXT);
CREATE TABLE queries (id TEXT PRIMARY KEY, participant TEXT NOT NULL REFERENCES participants(id),
    seq INTEGER NOT NULL, batch INTEGER NOT NULL, learner_id INTEGER NOT NULL, pool_index INTEGER NOT NULL,
    left_side INTEGER NOT NULL CHECK (left_side IN (0, 1)), created_at REAL NOT NULL,
    UNIQUE (participant, seq));
CREATE TABLE answers (query TEXT PRIMARY KEY REFERENCES queries(id),
    participant TEXT NOT NULL REFERENCES participants(id),
    answer TEXT NOT NULL CHECK (answer IN ('left', 'right', 'same')),
    outcome INTEGER NOT NULL CHECK (outcome IN (-1, 0, 1)), answered_at REAL NOT NULL);
CREATE TABLE checkpoints (participant TEXT NOT NULL REFERENCES participants(id), batch INTEGER NOT NULL,
    answered INTEGER NOT NULL, meta TEXT NOT NULL, tensors BLOB NOT NULL, created_at REAL NOT NULL,
    PRIMARY KEY (participant, batch));
INSERT INTO meta VALUES ('schema_version', '1');
INSERT INTO participants VALUES ('p1-aa', 1, NULL, 'h', 0, 1.0, NULL);
INSERT INTO queries VALUES ('q0000000000000001', 'p1-aa', 0, 0, 0, 5, 1, 2.0);
INSERT INTO answers VALUES ('q0000000000000001', 'p1-aa', 'left', -1, 3.0);
"""


# Version 2, the previous schema: version 1 plus when each query was shown.
SCHEMA_V2 = (
    SCHEMA_V1.replace(
        "created_at REAL NOT NULL,\n    UNIQUE (participant, seq));",
        "created_at REAL NOT NULL, shown_at REAL,\n    UNIQUE (participant, seq));",
    )
    .replace("VALUES ('schema_version', '1')", "VALUES ('schema_version', '2')")
    .replace("5, 1, 2.0);", "5, 1, 2.0, 2.5);")
)


@pytest.mark.parametrize("version, schema", [(1, SCHEMA_V1), (2, SCHEMA_V2)])
def test_a_database_of_a_previous_schema_is_migrated(tmp_path, version, schema):
    assert f"'schema_version', '{version}'" in schema and (version == 1) == ("shown_at" not in schema)
    path = tmp_path / "study.sqlite"
    db = sqlite3.connect(path)
    db.executescript(schema)
    db.close()
    store = Store(path)
    assert store.schema_version() == SCHEMA_VERSION == 3
    (query,) = store.queries()
    assert (query.pool_index, query.left_side, query.answer, query.outcome) == (5, 1, "left", -1)
    assert query.shown_at == (None if version == 1 else 2.5)  # the column version 2 added
    assert query.repeat_of is None  # the column version 3 added
    assert store.current_query("p1-aa") is None


def test_a_newer_or_foreign_database_is_refused(tmp_path):
    path = tmp_path / "study.sqlite"
    db = sqlite3.connect(path)
    db.executescript(
        "CREATE TABLE meta (key TEXT PRIMARY KEY, value TEXT);"
        "INSERT INTO meta VALUES ('schema_version', '99');"
    )
    db.close()
    with pytest.raises(StudyError, match="newer torchpref"):
        Store(path)
    (tmp_path / "junk.sqlite").write_bytes(b"not a database at all" * 100)
    with pytest.raises(StudyError, match="not a readable study database"):
        Store(tmp_path / "junk.sqlite")
    with pytest.raises(StudyError, match="no study"):
        Study(tmp_path / "nowhere")


def test_outcomes_are_in_the_pools_orientation():
    assert [outcome_of(a, s) for a in ("left", "right", "same") for s in (0, 1)] == [1, -1, -1, 1, 0, 0]


# ---- creation --------------------------------------------------------------------------------


def test_create_refuses_what_cannot_run(tmp_path, driver_pool):
    with pytest.raises(UnsupportedError, match="nonbatch"):
        make_config(driver_pool, method="nonbatch")
    with pytest.raises(UnsupportedError, match='volume_removal" has no form for tie answers'):
        make_config(driver_pool, weak=True, objective="volume_removal")
    with pytest.raises(ValidationError, match="larger than the pool"):
        Study.create(tmp_path / "a", make_config(driver_pool, batch_size=29), workers=1, progress=False)
    with pytest.raises(ValidationError, match="more than the pool holds"):
        Study.create(tmp_path / "b", make_config(driver_pool, queries=29), workers=1, progress=False)
    assert not (tmp_path / "a").exists() and not (tmp_path / "b").exists()


def test_create_renders_one_clip_per_trajectory(study):
    rows = study.store.read("SELECT id, clip FROM trajectories ORDER BY id")
    assert [r[0] for r in rows] == list(range(8))  # 8 trajectories, not 28 pairs
    for _, clip in rows:
        assert study.clip_store().path(clip).read_bytes()[:4] == b"\x1a\x45\xdf\xa3"
    with pytest.raises(StudyError, match="already holds a study"):
        Study.create(study.directory, study.config, workers=1, progress=False)


# ---- the HTTP API ----------------------------------------------------------------------------


@pytest.fixture
def client(study):
    with TestClient(create_app(study, "thread")) as c:
        yield c


def first_query(client, token):
    headers = {"Authorization": f"Bearer {token}"}
    for _ in range(50):
        body = client.get("/api/query", headers=headers).json()
        if not body.get("preparing"):
            return body
        client.app.rounds.wait_idle()
    raise AssertionError("no query came")


def stored_answers(study):
    return study.store.read("SELECT query, answer FROM answers ORDER BY answered_at")


def test_a_whole_study_over_http(study, client):
    p = study.add_participant()
    seen = answer_all(client, p["token"], choose=lambda q: "right")
    assert len(seen) == 6 and len({q["query"] for q in seen}) == 6
    assert [q["answered"] for q in seen] == list(range(6)) and {q["total"] for q in seen} == {6}
    assert all(q["answers"] == ["left", "right"] for q in seen)
    assert [a for _, a in stored_answers(study)] == ["right"] * 6
    status = client.get("/api/admin/status", headers={"Authorization": f"Bearer {study.admin}"}).json()
    assert status["participants"][0]["answered"] == 6 and status["participants"][0]["done"]
    # the final learner state is kept after the last answer
    assert client.app.rounds.wait_idle()
    assert study.store.latest_checkpoint(p["participant"])[1] == 6


def test_bad_requests_get_their_4xx_and_store_nothing(study, client):
    alice, bob = study.add_participant(), study.add_participant()
    qa, qb = first_query(client, alice["token"]), first_query(client, bob["token"])
    auth = {"Authorization": f"Bearer {alice['token']}"}

    def post(body, headers=auth, raw=None):
        if raw is not None:
            return client.post(
                "/api/answer", headers={**headers, "Content-Type": "application/json"}, content=raw
            )
        return client.post("/api/answer", headers=headers, json=body)

    ok = {"query": qa["query"], "answer": "left"}
    assert post(ok, headers={"Authorization": "Bearer nope"}).status_code == 401
    assert post(ok, headers={}).status_code == 401
    assert client.get("/api/query").status_code == 401
    assert post({"query": qb["query"], "answer": "left"}).status_code == 404  # bob's query: unknown to alice
    assert post({"query": "q" + "0" * 16, "answer": "left"}).status_code == 404
    assert post({"query": "../../etc/passwd", "answer": "left"}).status_code == 404
    assert post(None, raw=b"{not json").status_code == 400
    assert post(None, raw=b"[1, 2]").status_code == 400
    assert post({"query": qa["query"], "answer": "same"}).status_code == 422  # not a weak study
    assert post({"query": qa["query"], "answer": "LEFT"}).status_code == 422
    assert post({"query": qa["query"], "answer": "left", "x": 1}).status_code == 400
    big = json.dumps({"query": qa["query"], "answer": "left", "client": "x" * 5000}).encode()
    assert post(None, raw=big).status_code == 413
    assert stored_answers(study) == []
    assert "error" in post(None, raw=b"{").json()

    # replayed answer: 200 duplicate, stored once; changed answer: 409, the first answer kept
    first = post(ok).json()
    assert first["stored"] and not first["duplicate"]
    again = post(ok).json()
    assert again["stored"] and again["duplicate"]
    changed = post({"query": qa["query"], "answer": "right"})
    assert changed.status_code == 409 and "first answer is kept" in changed.json()["error"]
    assert stored_answers(study) == [(qa["query"], "left")]

    # a revoked token gets 403, and opening a link never uses it up
    assert client.get("/api/query", headers=auth).status_code == 200
    assert client.get(f"/api/query?token={alice['token']}").status_code == 200
    study.store.revoke(alice["participant"])
    assert client.get("/api/query", headers=auth).status_code == 403
    assert post({"query": qa["query"], "answer": "left"}).status_code == 403
    assert client.get("/api/admin/status", headers=auth).status_code == 401
    assert stored_answers(study) == [(qa["query"], "left")]


def test_reload_shows_the_same_pending_query(study, client):
    p = study.add_participant()
    a = first_query(client, p["token"])
    b = first_query(client, p["token"])
    assert a == b


def test_clips_are_served_by_hash_with_ranges(study, client):
    p = study.add_participant()
    q = first_query(client, p["token"])
    assert q["left"].startswith("/clips/") and q["left"] != q["right"]
    full = client.get(q["left"])
    assert full.status_code == 200 and full.headers["content-type"] == "video/webm"
    part = client.get(q["left"], headers={"Range": "bytes=4-19"})
    assert part.status_code == 206 and part.content == full.content[4:20]
    assert part.headers["content-range"] == f"bytes 4-19/{len(full.content)}"
    assert client.get("/clips/" + "0" * 64 + ".webm").status_code == 404
    assert client.get("/clips/..%2Fstudy.sqlite.webm").status_code == 404


def test_pages_carry_security_headers(client):
    page = client.get("/")
    assert page.status_code == 200
    csp = page.headers["content-security-policy"]
    assert "script-src 'self'" in csp and "unsafe-inline" not in csp
    assert page.headers["x-content-type-options"] == "nosniff"
    assert client.get("/static/app.js").headers["x-content-type-options"] == "nosniff"


# ---- restarts --------------------------------------------------------------------------------


def test_a_restart_continues_exactly_where_it_was(study, tmp_path):
    # one participant answers without a restart; a copy of the study is restarted after every
    # answer (learners rebuilt from their checkpoints): both see the same queries
    copy = tmp_path / "copy"
    shutil.copytree(study.directory, copy, ignore=shutil.ignore_patterns("*-shm"))
    p = study.add_participant()
    seen_plain = []
    with TestClient(create_app(study, "thread")) as client:
        seen_plain = [q["query"] for q in answer_all(client, p["token"])]
    indices_plain = [q.pool_index for q in study.store.queries(p["participant"])]

    restarted = Study(copy)
    q = restarted.add_participant()
    indices = []
    for _ in range(20):
        s = Study(copy)
        with TestClient(create_app(s, "thread")) as client:
            body = first_query(client, q["token"])
            if body.get("done"):
                break
            client.post("/api/answer", headers={"Authorization": f"Bearer {q['token']}"},
                        json={"query": body["query"], "answer": "left"})  # fmt: skip
    indices = [x.pool_index for x in Study(copy).store.queries(q["participant"])]
    assert len(seen_plain) == 6
    assert indices == indices_plain


def test_a_checkpoint_that_disagrees_with_the_log_is_passed_over_for_the_log(study, tmp_path, capsys):
    control = Study(
        shutil.copytree(study.directory, tmp_path / "control", ignore=shutil.ignore_patterns("*-shm"))
    )
    pids = []
    for s in (study, control):
        p = s.add_participant()
        Scheduler(s).advance(p["participant"])
        for q in s.store.queries(p["participant"]):
            s.store.record_answer(p["participant"], q.id, "left")
        pids.append(p["participant"])
    study.store.connection().execute("UPDATE checkpoints SET answered = 2")
    capsys.readouterr()
    Scheduler(study).advance(pids[0])
    Scheduler(control).advance(pids[1])
    assert "disagrees with the answer log" in capsys.readouterr().err
    indices = [[q.pool_index for q in s.store.queries(pid)] for s, pid in zip((study, control), pids)]
    assert len(indices[0]) == 6 and indices[0] == indices[1]


# ---- export ----------------------------------------------------------------------------------


def test_export_json_and_csv(study, client, tmp_path):
    p = study.add_participant("ann")
    seen = answer_all(client, p["token"], choose=lambda q: "left" if q["answered"] % 2 else "right")
    n = study.export(tmp_path / "a.json")
    doc = json.loads((tmp_path / "a.json").read_text())
    assert n == 6 and set(doc) >= {"config", "answers"} and doc["config"]["seed"] == 0
    assert "torch" in doc["versions"]
    rows = doc["answers"]
    assert [r["query"] for r in rows] == [q["query"] for q in seen]
    assert {r["participant"] for r in rows} == {p["participant"]}
    pool = study.pool
    for r in rows:
        a, b = pool.pairs[r["pool_index"]].tolist()
        assert (r["trajectory_a"], r["trajectory_b"]) == (a, b)
        expected = 1 if (r["answer"] == "left") == (r["left"] == "A") else -1
        assert r["outcome"] == expected
        assert list(r["features_a"].values()) == pytest.approx(pool.features[r["pool_index"], 0].tolist())
        assert r["answered_at"] >= r["shown_at"] >= r["asked_at"]
    study.export(tmp_path / "a.csv")
    with open(tmp_path / "a.csv") as f:
        table = list(csv.DictReader(f))
    assert [r["query"] for r in table] == [r["query"] for r in rows]
    assert {"participant", "query", "answer", "pool_index", "left", "a_heading", "b_heading"} <= set(table[0])
    with pytest.raises(ValidationError, match=r"\.json or \.csv"):
        study.export(tmp_path / "a.txt")


# ---- learning over HTTP ----------------------------------------------------------------------


def gumbel_choice(features_a, features_b, traj_a, traj_b, seq, w_true, beta=1.0, seed=0):
    """A softmax (Bradley-Terry) person whose noise is tied to the trajectories, not the screen side.

    With i.i.d. Gumbel noise per (query number, trajectory), ``P(A) = sigmoid(beta w . psi)``.
    """

    def noise(t):
        g = torch.Generator().manual_seed(seed * 1_000_003 + seq * 1_009 + t)
        return -torch.log(-torch.log(torch.rand((), generator=g, dtype=torch.float64)))

    ua = beta * float(w_true @ features_a.double()) + noise(traj_a)
    ub = beta * float(w_true @ features_b.double()) + noise(traj_b)
    return bool(ua > ub)


def test_a_participant_over_http_learns_as_the_learner_does_in_process(tmp_path, driver_pool):
    w_true = torch.tensor([0.6, -0.5, 0.3, 0.55], dtype=torch.float64)
    w_true = w_true / w_true.norm()
    config = make_config(driver_pool, queries=12, batch_size=3, samples=200)
    study, _ = Study.create(tmp_path / "s", config, workers=1, progress=False)
    pool = study.pool
    traj = pool.trajectories.features
    clip_to_traj = {clip: t for t, clip in study.store.read("SELECT id, clip FROM trajectories")}

    p = study.add_participant()

    def choose(body):
        left = clip_to_traj[body["left"].split("/")[-1].removesuffix(".webm")]
        right = clip_to_traj[body["right"].split("/")[-1].removesuffix(".webm")]
        return (
            "left"
            if gumbel_choice(traj[left], traj[right], left, right, body["answered"], w_true)
            else "right"
        )

    with TestClient(create_app(study, "thread")) as client:
        answer_all(client, p["token"], choose)
    http_indices = [q.pool_index for q in study.store.queries(p["participant"])]

    learner = ActiveLearner(pool, seed=config.participant_seed(1), **config.learner_options())
    in_process = []
    while learner.num_answered < config.queries:
        b = min(config.batch_size, config.queries - learner.num_answered)
        batch = ask_together([learner], [b], config.population_scoring())[0]  # as the rounds compute it
        answers = []
        for i, index in enumerate(batch.indices.tolist()):
            a, b = pool.pairs[index].tolist()
            prefer_a = gumbel_choice(traj[a], traj[b], a, b, learner.num_answered + i, w_true)
            answers.append(1 if prefer_a else -1)
        in_process += batch.indices.tolist()
        learner.tell(batch.ids, answers)
    assert in_process == http_indices  # the same queries, so the same answers and posterior
    outcomes = [q.outcome for q in study.store.queries(p["participant"])]
    assert outcomes == learner.data()[1].tolist()


def test_a_pool_of_independent_pairs_gets_its_clips_per_query_on_demand(tmp_path):
    directory = tmp_path / "pool"
    QueryPool.build(envs.make("driver"), directory, size=12, seed=1)
    config = make_config(directory, queries=3, batch_size=3)
    study, _ = Study.create(tmp_path / "s", config, workers=1, progress=False)
    assert study.store.read("SELECT COUNT(*) FROM trajectories")[0][0] == 0  # nothing rendered up front
    p = study.add_participant()
    with TestClient(create_app(study, "thread")) as client:
        assert client.get("/api/query", headers={"Authorization": f"Bearer {p['token']}"}).json()["preparing"]
        q = first_query(client, p["token"])
        for side in ("left", "right"):
            assert client.get(q[side]).content[:4] == b"\x1a\x45\xdf\xa3"
    rendered = {t for (t,) in study.store.read("SELECT id FROM trajectories")}
    asked = {t for x in study.store.queries() for t in (2 * x.pool_index, 2 * x.pool_index + 1)}
    assert rendered == asked  # the batch's six trajectories, cached by trajectory


def test_two_processes_never_hand_out_two_batches(study):
    # a terminal session beside the server: both find the batch due; the second one stores nothing
    p = study.add_participant()
    first, second = Scheduler(study), Scheduler(Study(study.directory))
    first.advance(p["participant"])
    for q in study.store.queries(p["participant"]):
        study.store.record_answer(p["participant"], q.id, "left")
    second.advance(p["participant"])  # moves on to batch 1
    assert first.advance(p["participant"]) == []  # its learner is stale: rebuilt, and nothing is due
    queries = study.store.queries(p["participant"])
    assert [q.seq for q in queries] == list(range(6)) and {q.batch for q in queries} == {0, 1}


def test_a_revoked_participant_cannot_store_an_answer(study):
    from torchpref.study.store import Revoked

    p = study.add_participant()
    Scheduler(study).advance(p["participant"])
    q = study.store.current_query(p["participant"])
    study.store.revoke(p["participant"])
    with pytest.raises(Revoked):
        study.store.record_answer(p["participant"], q.id, "left")
    assert stored_answers(study) == []


def test_a_weak_study_takes_about_the_same(tmp_path, driver_pool):
    config = make_config(driver_pool, weak=True, delta=0.5, clips=False)  # the answers, not the clips
    study, _ = Study.create(tmp_path / "w", config, workers=1, progress=False)
    assert study.config.learner_options()["likelihood"] == "weak"
    p = study.add_participant()
    with TestClient(create_app(study, "thread")) as client:
        seen = answer_all(client, p["token"], choose=lambda q: ["left", "right", "same"][q["answered"] % 3])
    assert all(q["answers"] == ["left", "right", "same"] for q in seen)
    outcomes = [q.outcome for q in study.store.queries(p["participant"])]
    assert outcomes.count(0) == 2  # "same" is stored as 0 in the pool's orientation
    learner = Scheduler(study)._learner(study.store.participants()[0], study.store.queries(p["participant"]))
    assert learner.data()[1].tolist() == outcomes and learner.noise.supports_ties


# ---- the command line ------------------------------------------------------------------------


def test_the_study_commands(tmp_path, driver_pool, capsys, monkeypatch):
    # `study create` without --workers takes the default (a process per CPU, test_study_clips
    # checks the count) on a machine that shows one CPU: no process spawned to import torch again
    import torchpref.parallel
    from torchpref.cli import main

    monkeypatch.setattr(torchpref.parallel, "available_cpus", lambda: 1)

    d = str(tmp_path / "cli")
    base = ["study", "create", d, "--task", "driver", "--pool", str(driver_pool), "--queries", "4"]
    assert main([*base, "--method", "nonbatch"]) == 2
    assert "nonbatch" in capsys.readouterr().err
    assert main([*base, "--task", "lds"]) == 2
    assert "conflicts with the pool" in capsys.readouterr().err
    assert main([*base, "--batch-size", "2", "--frames", "3", "--quiet", "--samples", "100"]) == 0
    created = json.loads(capsys.readouterr().out)
    assert len(created["admin_token"]) >= 22
    assert main(["study", "add-participant", d, "--name", "ann", "--public-url", "https://x.org/s"]) == 0
    line = capsys.readouterr().out
    link = json.loads(line)
    assert line.count("\n") == 1 and set(link) == {"participant", "token", "url"}
    assert link["url"] == f"https://x.org/s/?token={link['token']}"
    assert main(["study", "status", d]) == 0
    status = json.loads(capsys.readouterr().out)
    assert [(p["participant"], p["answered"], p["total"]) for p in status["participants"]] == [
        (link["participant"], 0, 4)
    ]
    assert main(["study", "revoke", d, "p9-nobody"]) == 2
    assert "no participant" in capsys.readouterr().err
    assert main(["study", "revoke", d, link["participant"]]) == 0
    capsys.readouterr()
    assert main(["study", "export", d, "--out", str(tmp_path / "a.json")]) == 0
    assert json.loads((tmp_path / "a.json").read_text())["answers"] == []
    assert main(["study", "status", str(tmp_path / "none")]) == 2
    assert "no study" in capsys.readouterr().err


def test_planted_repeats_measure_consistency_without_reaching_the_learner(tmp_path, driver_pool):
    config = make_config(driver_pool, queries=9, batch_size=3, repeats=5, clips=False)  # no clip is read
    assert (config.num_batches, config.planted_repeats, config.total) == (3, 2, 11)
    study, _ = Study.create(tmp_path / "r", config, workers=1, progress=False)
    p = study.add_participant()
    with TestClient(create_app(study, "thread")) as client:
        seen = answer_all(client, p["token"], choose=lambda q: "left")
    assert len(seen) == 11 and {q["total"] for q in seen} == {11}
    queries = study.store.queries(p["participant"])
    repeats = [q for q in queries if q.repeat_of is not None]
    by_id = {q.id: q for q in queries}
    assert [q.batch for q in repeats] == [1, 2] and all(q.learner_id == -1 for q in repeats)
    for r in repeats:
        original = by_id[r.repeat_of]
        assert (r.pool_index, r.left_side) == (original.pool_index, 1 - original.left_side)
        assert original.seq < r.seq and original.repeat_of is None
        # the same click on swapped sides is the opposite preference: inconsistent, as recorded
        assert r.outcome == -original.outcome
    learner = Scheduler(study)._learner(
        study.store.participants()[0], [q for q in queries if q.repeat_of is None]
    )
    assert learner.num_answered == 9  # the learner never saw the repeats
    rows = {r["query"]: r for r in study.answer_rows()}
    assert {rows[r.id]["repeat_of"] for r in repeats} == {r.repeat_of for r in repeats}
