"""The human teacher: a real browser answers, answers survive SIGKILL, and the server rejects what it must."""

from __future__ import annotations

import http.client
import json
import os
import queue
import shutil
import signal
import subprocess
import sys
import threading
import time
import urllib.parse
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest

import sb3_sequel  # noqa: F401 - registers SocialNav-v0
from sb3_sequel.render import SegmentRenderer, with_render_state
from sb3_sequel.segments import Segments
from sb3_sequel.teachers import HumanTeacher
from sb3_sequel.teachers.human import answered_dataset, label_main
from sb3_sequel.web import ClipWorker, LabelServer, LabelStore, create_app
from sb3_sequel.web.store import Session

CHROMIUM = "/usr/bin/chromium"
CHROMIUM_ARGS = [
    "--headless",
    "--no-sandbox",
    "--disable-gpu",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--no-first-run",
]
TOKEN = "test-token-0123456789abcdef"
LENGTH = 8


def social_nav_segments(n: int, seed: int) -> Segments:
    """n real SocialNav segments of LENGTH steps with their render states (a wobbly forward policy)."""
    env = with_render_state(gym.make("SocialNav-v0"))
    rng = np.random.default_rng(seed)
    obs, _ = env.reset(seed=seed)
    rows: dict[str, list] = {"obs": [], "actions": [], "rewards": [], "states": []}
    for _ in range(n * LENGTH):
        action = np.array([1.0, rng.uniform(-1, 1)], dtype=np.float32)
        next_obs, reward, terminated, truncated, info = env.step(action)
        for key, value in (("obs", obs), ("actions", action), ("rewards", reward), ("states", info["render_state"])):
            rows[key].append(value)
        obs = env.reset()[0] if terminated or truncated else next_obs
    shaped = {k: np.asarray(v).reshape(n, LENGTH, *np.asarray(v).shape[1:]) for k, v in rows.items()}
    return Segments(
        shaped["obs"].astype(np.float32),
        shaped["actions"].astype(np.float32),
        shaped["rewards"].astype(np.float32),
        np.ones((n, LENGTH), bool),
        shaped["states"].astype(np.float64),
    )


@pytest.fixture(scope="module")
def queries() -> tuple[Segments, Segments]:
    return social_nav_segments(6, seed=0), social_nav_segments(6, seed=1)


class Client:
    """Raw HTTP to the labeling server (http.client sends paths exactly as given: no '..' normalization)."""

    def __init__(self, port: int, token: str | None = TOKEN) -> None:
        self.port, self.token = port, token

    def request(
        self, method: str, path: str, body: bytes | str | dict | None = None, headers: dict[str, str] | None = None
    ) -> tuple[int, bytes]:
        conn = http.client.HTTPConnection("127.0.0.1", self.port, timeout=60)
        all_headers = dict(headers or {})
        if self.token is not None:
            all_headers.setdefault("X-Token", self.token)
        if isinstance(body, dict):
            body = json.dumps(body)
        if body is not None:
            all_headers.setdefault("Content-Type", "application/json")
        try:
            conn.request(method, path, body=body, headers=all_headers)
            response = conn.getresponse()
            return response.status, response.read()
        finally:
            conn.close()

    def json(self, method: str, path: str, body: dict | str | None = None) -> tuple[int, dict]:
        status, data = self.request(method, path, body)
        return status, json.loads(data)

    def answer(self, session: int, query: int, choice: str) -> int:
        return self.request("POST", "/api/answer", {"session": session, "query": query, "choice": choice})[0]


def answer_lines(session_dir: Path) -> list[dict]:
    return [json.loads(line) for line in (session_dir / "answers.jsonl").read_text().splitlines()]


def start_teacher(run_dir: Path, seg0: Segments, seg1: Segments, **kwargs) -> tuple[HumanTeacher, threading.Thread, dict]:
    """A HumanTeacher whose label() runs on a thread (as the callback would block on it), once it serves."""
    teacher = HumanTeacher(run_dir, env_id="SocialNav-v0", token=TOKEN, verbose=False, **kwargs)
    out: dict = {}

    def label() -> None:
        try:
            out["labels"] = teacher.label(seg0, seg1)
        except BaseException as exc:  # kept for the test to assert on: a thread's exception fails nothing by itself
            out["error"] = exc

    thread = threading.Thread(target=label, daemon=True)
    thread.start()
    deadline = time.monotonic() + 30
    while teacher.store is None or not teacher.store.serving:
        assert time.monotonic() < deadline, "the teacher did not start serving"
        time.sleep(0.02)
    return teacher, thread, out


# ------------------------------------------------------------------------------------------------ browser
@pytest.mark.skipif(not os.path.exists(CHROMIUM), reason="needs Debian's chromium (apt-get install chromium)")
def test_browser_answers_by_click_and_keyboard(tmp_path: Path, queries) -> None:
    from playwright.sync_api import sync_playwright

    seg0, seg1 = queries
    task = "Prefer the robot that collects stars safely as it crosses the corridor."
    teacher, thread, out = start_teacher(tmp_path, seg0, seg1, task=task, max_feedback=40)
    session_dir = tmp_path / "human" / "session_0000"
    # (how, input, expected label) for queries 0..5
    script = [
        ("click", "#btn-left", 0.0),
        ("key", "ArrowRight", 1.0),
        ("click", "#btn-equal", 0.5),
        ("key", "s", np.nan),
        ("key", "ArrowDown", 0.5),
        ("click", "#btn-right", 1.0),
    ]
    try:
        with sync_playwright() as p:
            browser = p.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS)
            page = browser.new_page()
            page.goto(teacher.url)
            page.wait_for_selector('#stage[data-query="0"]', timeout=30_000)
            assert page.inner_text("#task") == task
            assert page.inner_text("#progress-session") == "this session: 0 / 6"
            assert page.inner_text("#progress-overall") == "overall: 0 / 40 queries answered"
            assert page.evaluate("document.getElementById('clip-left').naturalWidth") == 320  # SocialNav's frame width
            for q, (how, what, _) in enumerate(script):
                if how == "click":
                    page.click(what)
                else:
                    page.keyboard.press(what)
                if q + 1 < len(script):
                    page.wait_for_selector(f'#stage[data-query="{q + 1}"]', timeout=30_000)
                    # The page moved on only after the answer was on disk.
                    assert len(answer_lines(session_dir)) == q + 1
                    assert page.inner_text("#progress-session") == f"this session: {q + 1} / 6"
            page.wait_for_selector("body.is-done", timeout=30_000)
            browser.close()
        thread.join(timeout=30)
    finally:
        teacher.close()
    assert not thread.is_alive(), "label() did not return once every query was answered"
    assert "error" not in out, out.get("error")
    expected = np.array([label for _, _, label in script])
    np.testing.assert_array_equal(out["labels"], expected)
    lines = answer_lines(session_dir)
    assert [line["choice"] for line in lines] == ["left", "right", "equal", "skip", "equal", "right"]
    assert [line["label"] for line in lines] == [0.0, 1.0, 0.5, None, 0.5, 1.0]
    assert json.loads((session_dir / "closed.json").read_text())["reason"] == "complete"
    # The skipped query is dropped: 5 labeled pairs, and query 3 is not among them.
    dataset = answered_dataset(tmp_path)
    np.testing.assert_array_equal(dataset.labels, [0.0, 1.0, 0.5, 0.5, 1.0])
    np.testing.assert_array_equal(dataset.segments(0).obs, seg0.obs[[0, 1, 2, 4, 5]])
    assert dataset.teachers == ["human"]


@pytest.mark.skipif(not os.path.exists(CHROMIUM), reason="needs Debian's chromium (apt-get install chromium)")
def test_browser_retries_a_failing_server_and_stops_on_a_refused_token(tmp_path: Path, queries) -> None:
    from playwright.sync_api import sync_playwright

    seg0, seg1 = queries
    teacher, thread, out = start_teacher(tmp_path, seg0, seg1, max_feedback=40)
    polls: list[int] = []

    def failing_twice(route) -> None:
        polls.append(1)
        if len(polls) <= 2:
            route.fulfill(status=500, content_type="application/json", body='{"detail": "store unavailable"}')
        else:
            route.continue_()

    try:
        with sync_playwright() as p:
            browser = p.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS)
            # A server error (a 500 from a store it could not read) is retried, and the page labels once it clears.
            page = browser.new_page()
            page.route("**/api/query", failing_twice)
            page.goto(teacher.url)
            page.wait_for_function("document.getElementById('message').textContent.includes('retrying')", timeout=10_000)
            assert page.inner_text("#message") == "The labeling server answered: store unavailable; retrying…"
            assert page.evaluate("document.getElementById('message').className") == "error"
            page.wait_for_selector('#stage[data-query="0"]', timeout=30_000)
            assert len(polls) == 3
            assert page.inner_text("#message") == ""
            page.click("#btn-left")
            page.wait_for_selector('#stage[data-query="1"]', timeout=30_000)
            page.close()
            # A refused token (the server restarted with a new one) stops the page: no more requests, and it says why.
            refused: list[int] = []
            page = browser.new_page()
            page.route("**/api/query", lambda route: (refused.append(1), route.fulfill(status=401, body="{}")))
            page.goto(teacher.url)
            page.wait_for_function("document.getElementById('message').textContent.includes('token')", timeout=10_000)
            page.wait_for_timeout(5_000)  # more than two retry periods
            assert refused == [1]
            assert "open the address it printed" in page.inner_text("#message")
            assert page.evaluate("Array.from(document.querySelectorAll('#buttons button')).every(b => b.disabled)")
            browser.close()
    finally:
        teacher.close()
    thread.join(timeout=30)
    # The one answer given through the recovered page is on disk.
    assert [line["choice"] for line in answer_lines(tmp_path / "human" / "session_0000")] == ["left"]


# ------------------------------------------------------------------------------------------------ SIGKILL
def start_label_process(run_dir: Path) -> tuple[subprocess.Popen, int]:
    code = "import sys; from sb3_sequel.teachers.human import label_main; sys.exit(label_main(sys.argv[1:]))"
    proc = subprocess.Popen(
        [sys.executable, "-u", "-c", code, str(run_dir), "--token", TOKEN],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    lines: queue.Queue[str] = queue.Queue()
    threading.Thread(target=lambda: [lines.put(line) for line in proc.stdout], daemon=True).start()  # type: ignore[union-attr]
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline:
        try:
            line = lines.get(timeout=1)
        except queue.Empty:
            assert proc.poll() is None, "the label process died"
            continue
        if "label them at" in line:
            return proc, urllib.parse.urlsplit(line.split("label them at ")[1].strip()).port  # type: ignore[return-value]
    proc.kill()
    raise AssertionError("the label process did not print its URL")


def test_answers_survive_sigkill_and_restart_shows_only_the_rest(tmp_path: Path, queries) -> None:
    seg0, seg1 = queries
    store = LabelStore(tmp_path / "human")
    store.create_session(seg0, seg1, env_id="SocialNav-v0", task="compare")
    store.close()
    session_dir = tmp_path / "human" / "session_0000"

    proc, port = start_label_process(tmp_path)
    try:
        client = Client(port)
        given = ["left", "right", "skip"]
        for q, choice in enumerate(given):
            status, body = client.json("GET", "/api/query")
            assert (status, body["query"]) == (200, q)
            assert client.request("GET", body["clips"]["left"])[0] == 200
            assert client.answer(0, q, choice) == 200
    finally:
        proc.send_signal(signal.SIGKILL)  # in the middle of the session, no cleanup of any kind
        proc.wait(timeout=10)
    # Simulate being killed while writing the next answer: a torn last line.
    with open(session_dir / "answers.jsonl", "a") as f:
        f.write('{"query": 3, "cho')

    proc, port = start_label_process(tmp_path)
    try:
        client = Client(port)
        status, body = client.json("GET", "/api/status")
        assert body["sessions"][0]["answered"] == 3 and body["progress"]["pending"] == 3
        assert client.answer(0, 0, "right") == 409  # answered before the kill: kept, not asked again
        shown = []
        for choice in ["equal", "left", "right"]:
            status, body = client.json("GET", "/api/query")
            shown.append(body["query"])
            assert client.answer(0, body["query"], choice) == 200
        assert shown == [3, 4, 5]
        assert proc.wait(timeout=30) == 0  # everything answered: `sb3-sequel label` ends by itself
    finally:
        if proc.poll() is None:
            proc.kill()
    # The torn fragment stayed on a line of its own, skipped; the answers after it are whole lines.
    text = (session_dir / "answers.jsonl").read_text().splitlines()
    assert text[3] == '{"query": 3, "cho'
    lines = [json.loads(line) for line in text[:3] + text[4:]]
    assert [(line["query"], line["choice"]) for line in lines] == list(enumerate(given + ["equal", "left", "right"]))


def test_a_complete_record_missing_only_its_newline_is_kept(tmp_path: Path, queries) -> None:
    seg0, seg1 = queries
    store = LabelStore(tmp_path / "human")
    session = store.create_session(seg0[:3], seg1[:3], env_id="SocialNav-v0")
    store.close()
    (session.path / "answers.jsonl").write_text('{"query": 0, "choice": "equal", "label": 0.5, "time": 1.0}')
    store = LabelStore(tmp_path / "human")
    assert store.answer(0, 1, "left")["label"] == 0.0
    store.close()
    np.testing.assert_array_equal(LabelStore(tmp_path / "human", lock=False).sessions[0].labels(), [0.5, 0.0, np.nan])


# ------------------------------------------------------------------------------------------------ safety
@pytest.fixture()
def server(tmp_path: Path, queries):
    seg0, seg1 = queries
    store = LabelStore(tmp_path / "human")
    session = store.create_session(seg0[:3], seg1[:3], env_id="SocialNav-v0")
    (tmp_path / "secret.txt").write_text("TOP SECRET")
    (tmp_path / "human" / "secret.txt").write_text("TOP SECRET")
    os.symlink(tmp_path / "secret.txt", session.path / "q0002_0.webp")  # a clip name that points outside
    renderer = SegmentRenderer("SocialNav-v0")
    clips = ClipWorker(store, lambda s: renderer)
    clips.start()
    srv = LabelServer(create_app(store, clips, TOKEN), TOKEN)
    srv.start()
    yield srv.port, store, session
    srv.stop()
    clips.stop()
    store.close()


def test_a_clip_that_cannot_be_drawn_is_refused_at_once_and_the_worker_goes_on(tmp_path: Path, queries, monkeypatch) -> None:
    from sb3_sequel.web.clips import ClipUnavailable

    seg0, seg1 = queries
    store = LabelStore(tmp_path / "human")
    session = store.create_session(seg0[:2], seg1[:2], env_id="SocialNav-v0")
    real, failing = Session.segments, [True]

    def segments(self):
        if failing[0]:
            raise OSError("queries.npz: no space left on device")
        return real(self)

    monkeypatch.setattr(Session, "segments", segments)
    renderer = SegmentRenderer("SocialNav-v0")
    clips = ClipWorker(store, lambda s: renderer)
    clips.start()
    try:
        started = time.monotonic()
        with pytest.raises(ClipUnavailable, match=r"q0000_0\.\w+ of session_0000 could not be drawn: OSError: queries"):
            clips.get(session, 0, 0, timeout=60)
        assert time.monotonic() - started < 20  # before: the worker died and every request waited its whole timeout
        assert clips._thread is not None and clips._thread.is_alive()
        failing[0] = False  # the cause cleared: the next request draws the clip
        assert clips.get(session, 0, 0, timeout=60).exists() and clips.get(session, 1, 1, timeout=60).exists()
    finally:
        clips.stop()
        store.close()


def test_wrong_or_missing_token_is_rejected(server) -> None:
    port, store, session = server
    for client, path in (
        (Client(port, None), "/api/query"),
        (Client(port, "wrong-token-0123456789"), "/api/query"),
        (Client(port, None), f"/api/query?token={TOKEN}x"),
        (Client(port, None), "/"),
        (Client(port, None), "/clips/session_0000/q0000_0.webp"),
        (Client(port, "nope"), "/clips/session_0000/q0000_0.webp"),
    ):
        assert client.request("GET", path)[0] == 401, path
    assert Client(port, None).request("POST", "/api/answer", {"session": 0, "query": 0, "choice": "left"})[0] == 401
    assert session.answers == {} and answer_lines(session.path) == []
    # The right token works in each of its three forms.
    assert Client(port, None).request("GET", f"/api/query?token={TOKEN}")[0] == 200
    assert Client(port, None).request("GET", "/api/query", headers={"Authorization": f"Bearer {TOKEN}"})[0] == 200
    status, data = Client(port, None).request("GET", f"/clips/session_0000/q0000_0.webp?token={TOKEN}")
    assert status == 200 and data[:4] == b"RIFF" and data[8:12] == b"WEBP"


def test_forged_duplicate_and_malformed_answers_change_nothing(server) -> None:
    port, store, session = server
    client = Client(port)
    assert client.answer(0, 1, "right") == 200
    before = (session.path / "answers.jsonl").read_bytes()
    rejected = {
        409: [{"session": 0, "query": 1, "choice": "left"}],  # duplicate
        404: [
            {"session": 7, "query": 0, "choice": "left"},
            {"session": 0, "query": 3, "choice": "left"},
            {"session": 0, "query": -1, "choice": "left"},
        ],  # forged
        422: [
            {"session": 0, "query": "0", "choice": "left"},
            {"session": 0, "query": 0.0, "choice": "left"},
            {"session": True, "query": 0, "choice": "left"},
            {"session": 0, "query": 0, "choice": "LEFT"},
            {"session": 0, "query": 0, "choice": "left", "label": 1},
            {"session": 0, "query": 0},
            '{"session": 0, "query": 0, "choice": "left"',
            "[0, 0, 1]",
        ],  # malformed
    }
    for status, bodies in rejected.items():
        for body in bodies:
            assert client.request("POST", "/api/answer", body)[0] == status, body
    assert (session.path / "answers.jsonl").read_bytes() == before
    assert list(session.answers) == [1]
    store.close_session(session, "timeout")
    assert client.answer(0, 0, "left") == 409  # closed session
    assert (session.path / "answers.jsonl").read_bytes() == before


def test_clips_are_served_only_from_the_run_directory(server) -> None:
    port, store, session = server
    client = Client(port)
    for path in (
        "/clips/../secret.txt",
        "/clips/session_0000/../secret.txt",
        "/clips/session_0000/../../secret.txt",
        "/clips/%2e%2e/%2e%2e/secret.txt",
        "/clips/session_0000/..%2f..%2fsecret.txt",
        "/clips//etc/passwd",
        "/clips/session_0000/queries.npz",
        "/clips/session_0000/meta.json",
        "/clips/session_0000/q0002_0.webp",
        "/clips/session_0000/q0009_0.webp",
        "/clips/session_0001/q0000_0.webp",
        "/clips/session_0000/q0000_0.webp/../../secret.txt",
    ):
        status, data = client.request("GET", path)
        assert status == 404 and b"SECRET" not in data and b"root:" not in data, path
    assert client.request("GET", "/clips/session_0000/q0001_1.webp")[0] == 200


def test_nul_bytes_and_symlink_loops_in_clip_paths_are_404(server) -> None:
    port, store, session = server
    os.symlink(session.path / "loop_b", session.path / "loop_a")
    os.symlink(session.path / "loop_a", session.path / "loop_b")
    os.symlink(session.path / "q0000_1.webp", session.path / "q0000_1.webp.self")
    client = Client(port)
    for path in ("/clips/session_0000/q0000_0.webp%00", "/clips/session_0000/%00", "/clips/session_0000/loop_a",
                 "/clips/session_0000/loop_a/q0000_0.webp"):  # fmt: skip
        status, data = client.request("GET", path)
        assert status == 404 and json.loads(data) == {"detail": "no such clip"}, path


@pytest.mark.parametrize(
    "body",
    [
        '{"session": NaN, "query": 0, "choice": "left"}',
        '{"session": 0, "query": Infinity, "choice": "left"}',
        '{"session": 0, "query": 1e400, "choice": "left"}',
        '{"session": 0, "query": 0, "choice": "\\ud800"}',
        '{"session": 0, "query": 0, "choice": "left", "\\udfff": 1}',
    ],
    ids=["NaN", "Infinity", "1e400", "lone surrogate value", "lone surrogate key"],
)
def test_non_finite_numbers_and_lone_surrogates_are_422_not_500(server, body) -> None:
    port, store, session = server
    status, data = Client(port).request("POST", "/api/answer", body)
    assert status == 422
    detail = json.loads(data)["detail"]  # valid JSON, valid UTF-8
    assert detail and all(set(error) == {"loc", "msg", "type"} for error in detail)
    assert answer_lines(session.path) == []


def test_request_bodies_are_bounded_and_never_echoed(server) -> None:
    port, store, session = server
    client = Client(port)
    huge = json.dumps({"session": 0, "query": 0, "choice": "x" * 10_000_000})
    status, data = client.request("POST", "/api/answer", huge)
    assert status == 413 and len(data) < 200 and b"xxxx" not in data
    padded = json.dumps({"session": 0, "query": 0, "choice": "y" * 10_000})  # under the limit, still invalid
    status, data = client.request("POST", "/api/answer", padded)
    assert status == 422 and len(data) < 1000 and b"yyyy" not in data
    conn = http.client.HTTPConnection("127.0.0.1", port, timeout=30)
    conn.putrequest("POST", "/api/answer")
    conn.putheader("X-Token", TOKEN)
    conn.putheader("Transfer-Encoding", "chunked")
    conn.endheaders()
    conn.send(b"5\r\nhello\r\n0\r\n\r\n")
    assert conn.getresponse().status == 411
    conn.close()
    assert answer_lines(session.path) == []


def test_keep_alive_requests_are_answered_without_nagle_delay(server) -> None:
    port, store, session = server
    import socket

    conn = http.client.HTTPConnection("127.0.0.1", port, timeout=30)
    conn.connect()
    assert conn.sock.getsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY)  # our side: http.client sets it too
    times = []
    for _ in range(30):
        start = time.perf_counter()
        conn.request("GET", "/api/query", headers={"X-Token": TOKEN})
        response = conn.getresponse()
        response.read()
        assert response.status == 200
        times.append(time.perf_counter() - start)
    conn.close()
    # with Nagle's algorithm on the server side, every keep-alive answer waited ~40 ms for a delayed ACK
    assert sorted(times)[len(times) // 2] < 0.02, sorted(times)


def test_malformed_answer_lines_are_skipped_with_their_line_number(tmp_path: Path, queries) -> None:
    seg0, seg1 = queries
    store = LabelStore(tmp_path / "human")
    session = store.create_session(seg0[:5], seg1[:5], env_id="SocialNav-v0")
    store.close()
    lines = [
        '{"query": 0, "choice": "left", "label": 0.0, "time": 1.0}',
        '{"query": 1, "choice": "right", "time": 2.0}',  # no label
        '{"query": 2, "choice": "equal", "label": 0.5}',  # no time
        '{"query": 3, "choice": "left", "label": 1.0, "time": 3.0}',  # label against the choice
        "not json at all",
        '{"query": 4, "choice": "skip", "label": null, "time": 4.0}',
    ]
    (session.path / "answers.jsonl").write_text("\n".join(lines) + "\n")
    with pytest.warns(UserWarning) as caught:
        store = LabelStore(tmp_path / "human", lock=False)
    messages = sorted(str(w.message).rsplit("/", 1)[-1] for w in caught)
    assert messages == [
        "answers.jsonl:2: skipped a malformed answer (no 'label')",
        "answers.jsonl:3: skipped a malformed answer ('time' must be a finite number, got None)",
        "answers.jsonl:4: skipped a malformed answer ('label' 1.0 does not match the choice 'left')",
        "answers.jsonl:5: skipped a line that is not JSON",
    ]
    labels = store.sessions[0].labels()  # training reads these: no KeyError
    np.testing.assert_array_equal(labels, [0.0, np.nan, np.nan, np.nan, np.nan])
    assert sorted(store.sessions[0].answers) == [0, 4] and store.sessions[0].pending() == [1, 2, 3]


# ------------------------------------------------------------------------------------------------ teacher
def test_timeout_drops_unanswered_queries(tmp_path: Path, queries) -> None:
    seg0, seg1 = queries
    teacher, thread, out = start_teacher(tmp_path, seg0[:3], seg1[:3], timeout=2.0)
    try:
        client = Client(teacher.server.port)
        assert client.answer(0, 1, "right") == 200
        thread.join(timeout=30)
        assert not thread.is_alive(), "label() did not return after its timeout"
        assert "error" not in out, out.get("error")
        np.testing.assert_array_equal(out["labels"], [np.nan, 1.0, np.nan])
        closed = json.loads((tmp_path / "human" / "session_0000" / "closed.json").read_text())
        assert closed["reason"] == "timeout"
        assert client.answer(0, 0, "left") == 409  # the session is over: the page is told it closed
        assert client.json("GET", "/api/query")[1]["done"] is True
    finally:
        teacher.close()


def test_an_answer_arriving_as_the_session_times_out_is_in_the_labels_or_refused(tmp_path: Path, queries, monkeypatch) -> None:
    # a POST in the moment between the timeout and the close: before, the labels were read outside the store's lock,
    # so an answer acknowledged ("saved") right after the read was on disk but never reached D_l
    seg0, seg1 = queries
    real_labels, late = Session.labels, {}

    def labels(session):
        out = real_labels(session)
        if "status" not in late:  # the late POST, on the server's side, while the labels are being read
            client = Client(teacher.server.port)
            poster = threading.Thread(target=lambda: late.update(status=client.answer(0, 0, "left")), daemon=True)
            poster.start()
            poster.join(timeout=1.0)  # answered at once when nothing holds the lock; else it waits for the close
            late["thread"] = poster
        return out

    monkeypatch.setattr(Session, "labels", labels)
    teacher, thread, out = start_teacher(tmp_path, seg0[:2], seg1[:2], timeout=0.5)
    try:
        thread.join(timeout=30)
        late["thread"].join(timeout=30)
        assert "error" not in out, out.get("error")
        assert late["status"] == 409  # refused as closed: nothing was acknowledged that the labels lack
        np.testing.assert_array_equal(out["labels"], [np.nan, np.nan])
        answers = tmp_path / "human" / "session_0000" / "answers.jsonl"
        assert not answers.exists() or answers.read_text() == ""
        closed = json.loads((tmp_path / "human" / "session_0000" / "closed.json").read_text())
        assert (closed["reason"], closed["answered"]) == ("timeout", 0)
    finally:
        teacher.close()


def test_restarted_run_resumes_the_open_session(tmp_path: Path, queries) -> None:
    seg0, seg1 = queries
    store = LabelStore(tmp_path / "human")
    session = store.create_session(seg0[:3], seg1[:3], env_id="SocialNav-v0")
    store.answer(session.index, 0, "right")
    store.close()  # the training process "died" here
    teacher, thread, out = start_teacher(tmp_path, seg0[:3], seg1[:3])
    try:
        client = Client(teacher.server.port)
        for expected, choice in ((1, "left"), (2, "equal")):
            assert client.json("GET", "/api/query")[1]["query"] == expected
            assert client.answer(0, expected, choice) == 200
        thread.join(timeout=30)
    finally:
        teacher.close()
    assert not thread.is_alive(), "label() did not return once every query was answered"
    assert "error" not in out, out.get("error")
    np.testing.assert_array_equal(out["labels"], [1.0, 0.0, 0.5])
    assert sorted(p.name for p in (tmp_path / "human").glob("session_*")) == ["session_0000"]


def test_a_restarted_run_that_asks_other_queries_closes_the_old_session_and_names_its_answers(tmp_path: Path, queries) -> None:
    seg0, seg1 = queries
    store = LabelStore(tmp_path / "human")
    old = store.create_session(seg0[:3], seg1[:3], env_id="SocialNav-v0")
    store.answer(old.index, 0, "right")
    store.answer(old.index, 2, "left")
    store.close()  # the training process "died" here; resumed, it collects other segments
    with pytest.warns(UserWarning, match=r"session_0000 was left open with 2 answers to queries this run does not ask"):
        teacher, thread, out = start_teacher(tmp_path, seg0[3:5], seg1[3:5])
    try:
        client = Client(teacher.server.port)
        assert client.json("GET", "/api/query")[1]["session"] == 1  # the old queries are no longer offered
        for q in (0, 1):
            assert client.answer(1, q, "left") == 200
        thread.join(timeout=30)
    finally:
        teacher.close()
    assert "error" not in out, out.get("error")
    np.testing.assert_array_equal(out["labels"], [0.0, 0.0])
    closed = json.loads((tmp_path / "human" / "session_0000" / "closed.json").read_text())
    assert (closed["reason"], closed["answered"]) == ("superseded", 2)
    kept = answered_dataset(tmp_path)  # the old answers are on disk and read with the new ones
    assert sorted(kept.arrays()["labels"].tolist()) == [0.0, 0.0, 0.0, 1.0]


def test_preference_callback_trains_on_human_answers(tmp_path: Path) -> None:
    """The teacher inside the real loop: PPO on SocialNav, two sessions answered over HTTP by a script."""
    import torch
    from stable_baselines3 import PPO
    from stable_baselines3.common.vec_env import DummyVecEnv

    from sb3_sequel import PreferenceCallback, PreferenceRewardWrapper

    torch.set_num_threads(1)
    # The timeout only bounds a failing test: the answering script below answers within milliseconds.
    teacher = HumanTeacher(tmp_path, env_id="SocialNav-v0", token=TOKEN, timeout=60, verbose=False)
    venv = PreferenceRewardWrapper(DummyVecEnv([lambda: with_render_state(gym.make("SocialNav-v0"))]))
    callback = PreferenceCallback(
        teacher,
        max_feedback=4,
        queries_per_session=2,
        feedback_freq=64,
        segment_length=8,
        crop_window=0,
        min_segments=4,
        selection="uniform",
        hidden_sizes=(16,),
        reward_batch_size=4,
        max_reward_steps=3,
        eval_queries=0,
        save_path=tmp_path,
        seed=0,
        verbose=0,
    )
    choices = iter(["left", "right", "skip", "left"])
    done = threading.Event()
    sent: list[tuple[int, int, str, int]] = []  # (session, query, choice, HTTP status) of every answer posted
    errors: list[BaseException] = []  # what went wrong on the answering thread, asserted below on the test's own

    def answer_everything() -> None:
        try:
            while not done.is_set():
                server = teacher.server
                if server is None:
                    time.sleep(0.05)
                    continue
                client = Client(server.port)
                try:
                    status, q = client.json("GET", "/api/query")
                except OSError:  # the server is between sessions or already closed
                    time.sleep(0.05)
                    continue
                if q["done"]:
                    time.sleep(0.05)
                    continue
                choice = next(choices)  # a fifth query served would raise StopIteration here
                sent.append((q["session"], q["query"], choice, client.answer(q["session"], q["query"], choice)))
        except BaseException as exc:
            errors.append(exc)

    answerer = threading.Thread(target=answer_everything, daemon=True)
    answerer.start()
    try:
        PPO("MlpPolicy", venv, n_steps=64, batch_size=32, n_epochs=1, seed=0).learn(200, callback=callback)
    finally:
        done.set()
        teacher.close()
        answerer.join(timeout=30)
    assert not answerer.is_alive(), "the answering thread did not stop"
    assert errors == [], errors
    assert sent == [(0, 0, "left", 200), (0, 1, "right", 200), (1, 0, "skip", 200), (1, 1, "left", 200)]
    assert callback.labels_used == 4 and callback.n_sessions == 2
    np.testing.assert_array_equal(callback.dataset.labels, [0.0, 1.0, 0.0])  # the skipped query never entered D_l
    assert callback.dataset.segments(0).states is not None  # render states travel into the preference data
    assert sorted(p.name for p in (tmp_path / "human").glob("session_*")) == ["session_0000", "session_0001"]


def test_arguments_are_checked(tmp_path: Path, queries) -> None:
    seg0, seg1 = queries
    with pytest.raises(ValueError, match="env_id"):
        HumanTeacher(tmp_path)
    with pytest.raises(ValueError, match="timeout"):
        HumanTeacher(tmp_path, env_id="SocialNav-v0", timeout=0)
    bare = Segments(seg0.obs, seg0.actions, seg0.rewards, seg0.mask, None)
    with pytest.raises(ValueError, match="with_render_state"):
        HumanTeacher(tmp_path, env_id="SocialNav-v0", verbose=False).label(bare, bare)
    assert label_main([str(tmp_path / "missing")]) == 2
    (tmp_path / "human").mkdir(exist_ok=True)
    assert label_main([str(tmp_path)]) == 0  # nothing pending
    shutil.rmtree(tmp_path / "human")
