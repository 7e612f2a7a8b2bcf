"""Faults a run survives: a killed agent's worker ends with it, a stopped worker is reported and can be interrupted,
and one process at a time uses a run directory. Real processes throughout."""

import os
import signal
import subprocess
import sys
import textwrap
import time

import gymnasium as gym
import numpy as np
import pytest
from stable_baselines3 import PPO
from stable_baselines3.common.vec_env import DummyVecEnv

from sb3_sequel import PreferenceCallback, PreferenceRewardWrapper, runlock
from sb3_sequel.schedule import process_state
from sb3_sequel.teachers import ScriptedTeacher
from sb3_sequel.web.store import LabelStore

linux_only = pytest.mark.skipif(not sys.platform.startswith("linux"), reason="the process worker is forked")

#: a process that holds a run directory's lock and ``human/.lock``, starts a background session whose worker runs for
#: ever (or until told), prints the worker's pid, then waits for it
AGENT = textwrap.dedent(
    """
    import sys, time
    from sb3_sequel import runlock
    from sb3_sequel.schedule import BackgroundTraining, Stage
    from sb3_sequel.session import Session
    from sb3_sequel.web.store import LabelStore

    run = sys.argv[1]
    runlock.acquire(run)
    store = LabelStore(run + "/human")

    def forever():
        while True:
            time.sleep(0.05)

    background = BackgroundTraining("process")
    session = Session(index=7, timestep=0, started=0.0, pool=None, n_queries=0)
    background.start(session, [Stage(forever, name="the reward training")], 0)
    print(background.pending.process[0].pid, flush=True)
    try:
        background.join()
    except KeyboardInterrupt:
        print("interrupted", flush=True)
        sys.exit(130)
    """
)


def _start_agent(run):
    proc = subprocess.Popen([sys.executable, "-c", AGENT, str(run)], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True, env={**os.environ, "PYTHONUNBUFFERED": "1"})  # fmt: skip
    worker = int(proc.stdout.readline())
    return proc, worker


def _gone(pid, seconds=10.0):
    deadline = time.monotonic() + seconds
    while time.monotonic() < deadline:
        if process_state(pid) in (None, "Z"):
            return True
        time.sleep(0.05)
    return False


@linux_only
def test_a_sigkilled_agent_takes_its_worker_and_the_locks_with_it(tmp_path):
    proc, worker = _start_agent(tmp_path)
    try:
        assert process_state(worker) not in (None, "Z", "T")  # alive
        with pytest.raises(runlock.RunDirectoryLocked, match=f"pid {proc.pid}"):  # held while the agent runs
            runlock.acquire(tmp_path)
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=10)
        assert _gone(worker), "the worker outlived the agent"
    finally:  # a failed assertion above must not leave either process behind
        proc.kill()
        if process_state(worker) not in (None, "Z"):
            os.kill(worker, signal.SIGKILL)
    # the run directory and human/.lock are free again: a resume and `sb3-sequel label` can start
    key = runlock.acquire(tmp_path)
    runlock.release(key)
    LabelStore(tmp_path / "human").close()


@linux_only
def test_a_stopped_worker_is_reported_and_ctrl_c_ends_the_run(tmp_path):
    proc, worker = _start_agent(tmp_path)
    try:
        os.kill(worker, signal.SIGSTOP)
        deadline = time.monotonic() + 20
        while process_state(worker) != "T" and time.monotonic() < deadline:
            time.sleep(0.05)
        lines = []
        while time.monotonic() < deadline:  # the agent says so on stderr, naming the session and the stage
            lines.append(proc.stderr.readline())
            if "is stopped" in lines[-1]:
                break
        assert f"the worker process (pid {worker}) of session 7, in the reward training, is stopped" in lines[-1]
        proc.send_signal(signal.SIGINT)
        assert proc.wait(timeout=10) == 130  # one Ctrl-C ends it, the worker stopped or not
        assert proc.stdout.readline().strip() == "interrupted"
        assert _gone(worker)
    finally:
        proc.kill()
        if process_state(worker) == "T":
            os.kill(worker, signal.SIGKILL)


HOLDER = (
    "import sys, time; from sb3_sequel import runlock; runlock.acquire(sys.argv[1]); print('held', flush=True); time.sleep(60)"
)


def test_a_second_process_is_refused_at_once_with_the_holder_s_pid_before_any_query(tmp_path):
    holder = subprocess.Popen([sys.executable, "-c", HOLDER, str(tmp_path)], stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline().strip() == "held"
        teacher = ScriptedTeacher()
        asked = []
        teacher.label = lambda *a, **k: asked.append(1)  # type: ignore[method-assign]
        env = PreferenceRewardWrapper(DummyVecEnv([lambda: gym.make("Pendulum-v1")]))
        model = PPO("MlpPolicy", env, n_steps=64, batch_size=64, seed=0)
        cb = PreferenceCallback(teacher=teacher, save_path=tmp_path, max_feedback=10, queries_per_session=10,
                                feedback_freq=64, segment_length=10, min_segments=2, verbose=0)  # fmt: skip
        started = time.monotonic()
        with pytest.raises(runlock.RunDirectoryLocked, match=f"pid {holder.pid}"):
            model.learn(256, callback=cb)
        assert time.monotonic() - started < 10 and asked == [] and model.num_timesteps == 0
        # sb3-sequel label on the same folder is refused too, in one line
        (tmp_path / "human").mkdir()
        out = subprocess.run([sys.executable, "-m", "sb3_sequel.cli", "label", str(tmp_path)], capture_output=True,
                             text=True, timeout=60)  # fmt: skip
        assert out.returncode == 1 and f"pid {holder.pid}" in out.stderr and "Traceback" not in out.stderr
    finally:
        holder.kill()
        holder.wait()
    key = runlock.acquire(tmp_path)  # the holder is gone: the lock is free
    runlock.release(key)


def test_a_lock_left_by_a_dead_process_is_taken_over_with_a_message(tmp_path):
    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()
    (tmp_path / runlock.LOCK_NAME).write_text(f"{dead.pid}\n")
    with pytest.warns(UserWarning, match=f"took over the lock of .* left by pid {dead.pid}, which no longer runs"):
        key = runlock.acquire(tmp_path)
    assert (tmp_path / runlock.LOCK_NAME).read_text() == f"{os.getpid()}\n"
    runlock.release(key)


def test_a_lock_file_that_is_a_symlink_is_refused(tmp_path):
    outside = tmp_path / "outside"
    run = tmp_path / "run"
    run.mkdir()
    (run / runlock.LOCK_NAME).symlink_to(outside)  # dangling: opening it would create a file outside the run
    with pytest.raises(ValueError, match="is a symbolic link"):
        runlock.acquire(run)
    assert not outside.exists()


def test_inside_one_process_the_lock_is_shared_and_released_by_its_last_holder(tmp_path):
    a = runlock.acquire(tmp_path)
    b = runlock.acquire(tmp_path)
    assert a == b and runlock.held(tmp_path)
    runlock.release(a)
    assert runlock.held(tmp_path)
    runlock.release(b)
    assert not runlock.held(tmp_path)
    assert (tmp_path / runlock.LOCK_NAME).read_text() == ""  # an orderly end leaves no pid to take over


# ------------------------------------------------------------------------------------------- the labeling server
def _segments(n, length=4, seed=0):
    import numpy as np

    from sb3_sequel.segments import Segments

    rng = np.random.default_rng(seed)
    return Segments(rng.normal(size=(n, length, 3)).astype(np.float32), rng.normal(size=(n, length, 1)).astype(np.float32),
                    np.zeros((n, length), np.float32), np.ones((n, length), bool))  # fmt: skip


@pytest.fixture()
def answering(tmp_path):
    """A store with one 6-query session, and a client of its app (the real FastAPI app, in process)."""
    from fastapi.testclient import TestClient

    from sb3_sequel.web import create_app

    store = LabelStore(tmp_path / "human")
    session = store.create_session(_segments(6), _segments(6, seed=1), env_id="Pendulum-v1")
    token = "t" * 24
    client = TestClient(create_app(store, None, token), headers={"X-Token": token})  # type: ignore[arg-type]
    yield store, session, client
    store.close()


def _post(client, query, choice):
    return client.post("/api/answer", json={"session": 0, "query": query, "choice": choice})


def test_a_full_disk_leaves_the_answer_file_exactly_as_it_was_and_nothing_unacknowledged_counts(answering, monkeypatch):
    import errno

    import sb3_sequel.web.store as store_module

    store, session, client = answering
    assert _post(client, 0, "left").status_code == 200 and _post(client, 1, "equal").status_code == 200
    path = session.path / "answers.jsonl"
    before = path.read_bytes()
    real_write = os.write
    answers_fd = store._writers[0]

    def full_disk(fd, data):
        if fd != answers_fd:
            return real_write(fd, data)
        real_write(fd, data[: len(data) // 2])  # what reached the file before the disk filled
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(store_module.os, "write", full_disk)
    with pytest.warns(UserWarning, match="could not be written") as logged:
        failed = [_post(client, q, "left") for q in (2, 3, 4)]
    assert [r.status_code for r in failed] == [500, 500, 500]
    assert "nothing was recorded" in failed[0].json()["detail"]
    assert len([w for w in logged if "could not be written" in str(w.message)]) == 1  # once per kind
    assert path.read_bytes() == before  # no partial line, nothing waiting in a buffer
    monkeypatch.setattr(store_module.os, "write", real_write)
    assert _post(client, 2, "right").status_code == 200  # the disk has room again
    store.close()
    reread = LabelStore(session.path.parent, lock=False).sessions[0]
    # the acknowledged "right" is query 2's answer (not the failed "left"); 3 and 4 were never answered
    assert {q: a["choice"] for q, a in reread.answers.items()} == {0: "left", 1: "equal", 2: "right"}
    assert reread.pending() == [3, 4, 5]


def test_an_answer_file_that_is_a_symlink_is_never_written_through(answering, tmp_path):
    store, session, client = answering
    outside = tmp_path / "elsewhere.jsonl"
    outside.write_bytes(b"")
    path = session.path / "answers.jsonl"
    path.unlink()
    path.symlink_to(outside)
    response = _post(client, 0, "left")
    assert response.status_code == 500 and "symbolic link" in response.json()["detail"]
    assert outside.read_bytes() == b"" and 0 not in session.answers


def test_a_dangling_human_lock_symlink_creates_nothing_outside(tmp_path):
    root = tmp_path / "human"
    root.mkdir()
    (root / ".lock").symlink_to(tmp_path / "made-outside")
    with pytest.raises(ValueError, match="symbolic link"):
        LabelStore(root)
    assert not (tmp_path / "made-outside").exists()


def test_no_error_body_repeats_a_request_value(answering):
    _, _, client = answering
    huge = int("7" * 4000)
    for body in ({"session": 0, "query": huge, "choice": "left"}, {"session": huge, "query": 0, "choice": "left"},
                 {"session": 0, "query": 6, "choice": "left"}):  # fmt: skip
        response = client.post("/api/answer", json=body)
        assert response.status_code == 404
        assert "7777" not in response.text and len(response.content) < 200
    assert _post(client, 0, "left").status_code == 200
    again = _post(client, 0, "right")
    assert again.status_code == 409 and "0" not in again.json()["detail"]


KILLED_IN_FIRST_SESSION = textwrap.dedent(
    """
    import os, runpy, signal, sys

    def killed_after_the_answers(self, session):  # the first session's answers are on disk, nothing trained yet
        os.kill(os.getpid(), signal.SIGKILL)

    import sb3_sequel.learner as learner_module
    learner_module.PreferenceLearner.augment = killed_after_the_answers
    sys.argv = [sys.argv[1], *sys.argv[2:]]
    runpy.run_path(sys.argv[0], run_name="__main__")
    """
)


def test_answers_given_before_the_first_session_s_checkpoint_are_not_stranded(tmp_path):
    import json

    from sb3_sequel import PreferenceDataset

    script = os.path.join(os.path.dirname(__file__), "scripts", "train_pendulum.py")
    run = str(tmp_path / "run")
    killed = subprocess.run([sys.executable, "-c", KILLED_IN_FIRST_SESSION, script, run, "2048"], capture_output=True,
                            text=True, timeout=300)  # fmt: skip
    assert killed.returncode == -signal.SIGKILL, killed.stderr[-2000:]
    asked = PreferenceDataset.load(os.path.join(run, "preferences")).arrays()
    assert len(asked["labels"]) == 15  # the first session's 20 answers (a quarter held out) reached the disk
    # a checkpoint was written before the first question: the resume starts from it and keeps those answers
    out = subprocess.run([sys.executable, script, run, "2048", "--resume"], capture_output=True, text=True, timeout=600)
    assert out.returncode == 0, out.stderr[-3000:]
    with open(os.path.join(run, "progress.json")) as f:
        progress = json.load(f)
    assert progress["recoveries"][0]["recovered_sessions"] == 1
    after = PreferenceDataset.load(os.path.join(run, "preferences")).arrays()
    np.testing.assert_array_equal(after["labels"][:15], asked["labels"])
    np.testing.assert_array_equal(after["seg0_obs"][:15], asked["seg0_obs"])


CLI_RUN = ["train", "--env", "Pendulum-v1", "--method", "sequel", "-n", "12288", "--no-progress", "--eval-freq", "-1",
           "--max-feedback", "40", "--pref", "hidden_sizes:[16]", "eval_queries:20", "max_reward_steps:5",
           "vae_max_steps:5", "vae_epochs:1", "feedback_freq:512", "queries_per_session:20", "min_segments:4"]  # fmt: skip


def _fail_second_session(monkeypatch):
    import sb3_sequel.learner as learner_module

    real = learner_module.PreferenceLearner.train_session

    def train_session(self, session, *args, **kwargs):
        if session.index >= 1:  # the second session trains in the background worker
            raise FloatingPointError("planted failure in the reward training")
        return real(self, session, *args, **kwargs)

    monkeypatch.setattr(learner_module.PreferenceLearner, "train_session", train_session)


def _disk_full(monkeypatch):
    import errno

    import sb3_sequel.rundir as rundir_module

    calls = []

    def write_progress(folder, progress):
        calls.append(1)
        if len(calls) > 1:
            raise OSError(errno.ENOSPC, "No space left on device", os.path.join(folder, "progress.json"))

    monkeypatch.setattr(rundir_module, "write_progress", write_progress)


def _write_protected(monkeypatch):
    import errno

    import sb3_sequel.checkpoint as checkpoint_module

    def write_checkpoint(folder, *args, **kwargs):
        raise PermissionError(errno.EACCES, "Permission denied", os.path.join(folder, "manifest.json"))

    monkeypatch.setattr(checkpoint_module, "write_checkpoint", write_checkpoint)
    import sb3_sequel.callback as callback_module

    monkeypatch.setattr(callback_module, "write_checkpoint", write_checkpoint)


@pytest.mark.parametrize(
    "fault, expected",
    [
        (_fail_second_session, "reward training of session 1 failed (FloatingPointError: planted failure in the reward"),
        (_disk_full, "No space left on device ("),
        (_write_protected, "Permission denied ("),
    ],
    ids=["worker", "disk-full", "write-protected"],
)
def test_machine_faults_are_one_line_naming_the_file_or_session_and_the_traceback_goes_to_a_log(
    fault, expected, tmp_path, monkeypatch, capsys
):
    from sb3_sequel import cli

    fault(monkeypatch)
    code = cli.main([*CLI_RUN, "-f", str(tmp_path / "logs")])
    err = capsys.readouterr().err
    assert code == 1, err[-2000:]
    last = err.strip().splitlines()[-1]
    assert last.startswith("sb3-sequel: error: ") and expected in last and "Traceback" not in err
    if expected.startswith(("No space", "Permission")):
        assert str(tmp_path / "logs") in last  # the file is named
    log = last.rsplit("the traceback is in ", 1)[1].rstrip(")")
    with open(log) as f:
        assert "Traceback" in f.read()


def _served(tmp_path, **limits):
    from sb3_sequel.web import LabelServer, create_app

    store = LabelStore(tmp_path / "human")
    store.create_session(_segments(200), _segments(200, seed=1), env_id="Pendulum-v1")
    token = "s" * 24
    server = LabelServer(create_app(store, None, token), token, **limits)  # type: ignore[arg-type]
    server.start()
    return store, server, token


def _answer(port, token, query, conn=None):
    import http.client
    import json

    c = conn or http.client.HTTPConnection("127.0.0.1", port, timeout=10)
    body = json.dumps({"session": 0, "query": query, "choice": "left"})
    c.request("POST", "/api/answer", body=body, headers={"X-Token": token, "Content-Type": "application/json"})
    response = c.getresponse()
    response.read()
    if conn is None:
        c.close()
    return response.status


def test_slow_and_unauthenticated_clients_are_shed_and_a_labeler_is_served(tmp_path):
    import http.client
    import socket

    store, server, token = _served(tmp_path, max_connections=8, request_seconds=1.0)
    slow = []
    try:
        labeler = http.client.HTTPConnection("127.0.0.1", server.port, timeout=10)
        assert _answer(server.port, token, 0, labeler) == 200  # a keep-alive labeler, trusted from now on
        for _ in range(30):  # slowloris: headers begun, never finished
            s = socket.create_connection(("127.0.0.1", server.port))
            s.sendall(b"GET /api/query HTTP/1.1\r\nHost: x\r\nX-Wait: ")
            slow.append(s)
        time.sleep(0.3)
        assert len(server.guard.open) <= 8 and server.guard.shed >= 10
        # the labeler's connection was never shed, and a new one (fresh connection per answer) gets through too
        assert [_answer(server.port, token, q, labeler) for q in (1, 2)] == [200, 200]
        assert _answer(server.port, token, 3) == 200
        time.sleep(1.5)  # past request_seconds: every slow connection is closed by the server
        for s in slow:
            s.settimeout(5)
            try:
                closed = s.recv(1) == b""
            except ConnectionResetError:
                closed = True
            assert closed
        assert sorted(store.sessions[0].answers) == [0, 1, 2, 3]
    finally:
        for s in slow:
            s.close()
        server.stop()
        store.close()


def test_a_storm_of_one_error_is_logged_once():
    import logging

    from sb3_sequel.web.app import OncePerKind

    records = []
    handler = logging.Handler()
    handler.emit = records.append  # type: ignore[method-assign]
    logger = logging.getLogger("sb3-sequel-test-storm")
    logger.addHandler(handler)
    logger.addFilter(OncePerKind())
    for k in range(1000):
        logger.error("socket.accept() out of system resource: %s", k)
    logger.error("another kind")
    assert [r.getMessage() for r in records] == ["socket.accept() out of system resource: 0", "another kind"]
