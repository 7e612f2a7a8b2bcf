"""Latency of the labeling server under a bounded load from this machine (127.0.0.1 only).

    python benchmarks/server_load.py --requests 500 --out benchmarks/results/server

Starts a real :class:`~sb3_sequel.web.LabelServer` in a process of its own, with one session of queries and an
open-file limit of ``--nofile`` (256, a common default), then times, from this process:

- one client: ``GET /api/query`` and ``POST /api/answer`` over one keep-alive connection and over a fresh connection
  per request, ``--requests`` of each;
- ``--clients`` (20) clients at once, each over its own keep-alive connection, answering;
- one client answering while ``--slow`` (300) slowloris clients are connected: each opens a connection, starts a
  request's headers without the access token and sends one more byte every half second, and connects again half a
  second after the server drops it (keep-alive and fresh connections, as above).

Every answer is a real one (appended to ``answers.jsonl`` and fsynced before the reply). Prints p50/p99 in
milliseconds and requests per second, and writes ``server_load.csv`` / ``server_load.md``. The load is bounded in
count (``--requests``) and time (``--max-seconds``) and stops by itself.
"""

from __future__ import annotations

import argparse
import asyncio
import concurrent.futures
import http.client
import itertools
import json
import os
import resource
import subprocess
import sys
import tempfile
import threading
import time

import numpy as np
from tables import write_results

TOKEN = "benchmark-token-0123456789abcdef"
HOST = "127.0.0.1"


def serve(root: str, n: int, nofile: int) -> None:
    """The server process: one session of ``n`` queries under ``root``, served until stdin closes."""
    from sb3_sequel.segments import Segments
    from sb3_sequel.web import ClipWorker, LabelServer, LabelStore, create_app

    resource.setrlimit(resource.RLIMIT_NOFILE, (nofile, resource.getrlimit(resource.RLIMIT_NOFILE)[1]))
    rng = np.random.default_rng(0)

    def segments() -> Segments:
        return Segments(rng.normal(size=(n, 4, 2)).astype(np.float32), rng.normal(size=(n, 4, 1)).astype(np.float32),
                        rng.normal(size=(n, 4)).astype(np.float32), np.ones((n, 4), bool))  # fmt: skip

    store = LabelStore(os.path.join(root, "human"))
    session = store.create_session(segments(), segments(), env_id="none")
    store.serving = {session.index}
    clips = ClipWorker(store, lambda s: None)  # never started: no clip is drawn, /api/query only names them
    server = LabelServer(create_app(store, clips, TOKEN), TOKEN, host=HOST, port=0)
    server.start()
    print(server.port, flush=True)
    sys.stdin.read()
    print(f"shed {server.guard.shed} connections", file=sys.stderr, flush=True)
    server.stop()
    store.close()


def _time(port: int, method: str, bodies: list[bytes | None], keep_alive: bool, deadline: float) -> list[float]:
    """Seconds per request, until every body was sent or ``deadline`` passed."""
    path = "/api/query" if method == "GET" else "/api/answer"
    headers = {"X-Token": TOKEN, "Content-Type": "application/json"}
    out = []
    conn = http.client.HTTPConnection(HOST, port, timeout=30) if keep_alive else None
    for body in bodies:
        if time.monotonic() > deadline:
            break
        start = time.perf_counter()
        c = conn or http.client.HTTPConnection(HOST, port, timeout=30)
        c.request(method, path, body=body, headers=headers)
        response = c.getresponse()
        response.read()
        if response.status != 200:
            raise RuntimeError(f"{method} {path} answered {response.status}")
        if conn is None:
            c.close()
        out.append(time.perf_counter() - start)
    if conn is not None:
        conn.close()
    return out


class Slowloris:
    """``n`` clients that each hold a connection with a request that never ends, reconnecting when dropped."""

    def __init__(self, port: int, n: int) -> None:
        self.port, self.n = port, n
        self.connects = 0
        self.loop = asyncio.new_event_loop()
        self.stop = asyncio.Event()
        self.thread = threading.Thread(target=self.loop.run_until_complete, args=(self._main(),), daemon=True)

    async def _client(self) -> None:
        while not self.stop.is_set():
            try:
                reader, writer = await asyncio.open_connection(HOST, self.port)
                self.connects += 1
                writer.write(b"GET /api/query HTTP/1.1\r\nHost: x\r\nX-Slow: ")
                while not self.stop.is_set() and not reader.at_eof():
                    writer.write(b"a")
                    await writer.drain()
                    try:
                        await asyncio.wait_for(reader.read(1), 0.5)
                    except asyncio.TimeoutError:
                        continue
                writer.close()
            except OSError:
                pass
            await asyncio.sleep(0.5)  # dropped: connect again at the next tick, as slowloris tools do

    async def _main(self) -> None:
        await asyncio.gather(*(self._client() for _ in range(self.n)))

    def __enter__(self) -> Slowloris:
        self.thread.start()
        time.sleep(2.0)  # all of them connected, the server shedding
        return self

    def __exit__(self, *exc: object) -> None:
        self.loop.call_soon_threadsafe(self.stop.set)
        self.thread.join(timeout=10)


def _row(name: str, kind: str, times: list[float]) -> dict:
    ms = np.asarray(times) * 1000
    p50, p99 = (round(float(np.percentile(ms, q)), 2) for q in (50, 99))
    return {"request": name, "connection": kind, "n": len(ms), "p50_ms": p50, "p99_ms": p99,
            "requests_per_s": round(len(ms) / (ms.sum() / 1000), 1)}  # fmt: skip


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--requests", type=int, default=500, help="requests per endpoint and connection kind")
    parser.add_argument("--clients", type=int, default=20, help="concurrent clients of the second measurement")
    parser.add_argument("--slow", type=int, default=300, help="slowloris clients of the third measurement")
    parser.add_argument("--nofile", type=int, default=256, help="the server process's open-file limit")
    parser.add_argument("--max-seconds", type=float, default=120.0, help="stop each measurement after this long")
    parser.add_argument("--out", default=None, help="folder for server_load.csv and server_load.md")
    parser.add_argument("--serve", default=None, help=argparse.SUPPRESS)  # the server process (internal)
    args = parser.parse_args(argv)
    if not 1 <= args.requests <= 100_000:
        parser.error("--requests must be in [1, 100000]")
    n = args.requests * (4 + 2 * args.clients + 2)
    if args.serve:
        serve(args.serve, n, args.nofile)
        return 0
    soft, hard = resource.getrlimit(resource.RLIMIT_NOFILE)  # the clients' side needs one descriptor per slow client
    resource.setrlimit(resource.RLIMIT_NOFILE, (min(hard, max(soft, args.slow + 256)), hard))
    rows, slow_connects = [], 0
    with tempfile.TemporaryDirectory() as root:
        argv = [sys.executable, os.path.abspath(__file__), "--serve", root, "--requests", str(args.requests),
                "--clients", str(args.clients), "--nofile", str(args.nofile)]  # fmt: skip
        pipes = dict(stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
        server = subprocess.Popen(argv, text=True, **pipes)  # type: ignore[call-overload]
        try:
            port = int(server.stdout.readline())
            queries = itertools.count()

            def answers(k: int) -> list[bytes | None]:
                return [json.dumps({"session": 0, "query": next(queries), "choice": "left"}).encode() for _ in range(k)]

            def deadline() -> float:
                return time.monotonic() + args.max_seconds

            for keep_alive in (True, False):
                kind = "keep-alive" if keep_alive else "fresh connection"
                rows.append(_row("GET /api/query", f"1 client, {kind}", _time(port, "GET", [None] * args.requests,
                                                                              keep_alive, deadline())))  # fmt: skip
                rows.append(_row("POST /api/answer", f"1 client, {kind}", _time(port, "POST", answers(args.requests),
                                                                                keep_alive, deadline())))  # fmt: skip
            work = [answers(args.requests) for _ in range(args.clients)]
            with concurrent.futures.ThreadPoolExecutor(args.clients) as pool:
                end = deadline()
                done = list(pool.map(lambda bodies: _time(port, "POST", bodies, True, end), work))
            rows.append(_row("POST /api/answer", f"{args.clients} clients at once, keep-alive", sum(done, [])))
            with Slowloris(port, args.slow) as slow:
                for keep_alive in (True, False):
                    kind = "keep-alive" if keep_alive else "fresh connection"
                    times = _time(port, "POST", answers(args.requests), keep_alive, deadline())
                    rows.append(_row("POST /api/answer", f"1 client beside {args.slow} slow clients, {kind}", times))
                slow_connects = slow.connects
        finally:
            server.stdin.close()
            server.wait(timeout=30)
            log = server.stderr.read()
    log_lines = [line for line in log.splitlines() if line.strip()]
    print(f"server log: {len(log_lines)} lines, {len(log)} bytes; {log_lines[-1] if log_lines else ''}")
    lines = ["| request | connection | n | p50 ms | p99 ms | requests/s |", "|---|---|---|---|---|---|"]
    lines += [f"| {r['request']} | {r['connection']} | {r['n']} | {r['p50_ms']} | {r['p99_ms']} | {r['requests_per_s']} |"
              for r in rows]  # fmt: skip
    lines += [
        "",
        f"Server: open-file limit {args.nofile}; the slow clients connected {slow_connects} times (the server "
        f"shed them); its log held {len(log_lines)} lines ({len(log)} bytes): {' / '.join(log_lines)[:300]}",
    ]
    write_results(args.out, "server_load", rows, "\n".join(lines))
    return 0


if __name__ == "__main__":
    sys.exit(main())
