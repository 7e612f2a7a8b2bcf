"""Latency of the labeling server under a bounded load from this machine (127.0.0.1 only).

    python benchmarks/server_load.py --requests 500 --out benchmarks/results/server

Starts a real :class:`~sb3_sequel.web.LabelServer` on a loopback port with one session of queries, then times
``GET /api/query`` and ``POST /api/answer`` over one keep-alive connection and over a fresh connection per request,
``--requests`` of each (every answer is a real one: appended to ``answers.jsonl`` and fsynced before the reply).
Prints p50/p99 in milliseconds and requests per second, and writes ``server_load.csv`` / ``server_load.md``.
The load is bounded in count (``--requests``) and time (``--max-seconds``) and stops by itself.
"""

from __future__ import annotations

import argparse
import http.client
import json
import os
import sys
import tempfile
import time

import numpy as np
from tables import write_results

from sb3_sequel.segments import Segments
from sb3_sequel.web import ClipWorker, LabelServer, LabelStore, create_app

TOKEN = "benchmark-token-0123456789abcdef"
HOST = "127.0.0.1"


def _segments(n: int, seed: int) -> Segments:
    rng = np.random.default_rng(seed)
    return Segments(rng.normal(size=(n, 4, 2)).astype(np.float32), rng.normal(size=(n, 4, 1)).astype(np.float32),
                    rng.normal(size=(n, 4)).astype(np.float32), np.ones((n, 4), bool))  # fmt: skip


def _time(port: int, method: str, path: str, bodies: list[bytes | None], keep_alive: bool, deadline: float) -> list[float]:
    """Seconds per request, until every body was sent or ``deadline`` passed."""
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


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--requests", type=int, default=500, help="requests per endpoint and connection kind")
    parser.add_argument("--max-seconds", type=float, default=120.0, help="stop each measurement after this long")
    parser.add_argument("--out", default=None, help="folder for server_load.csv and server_load.md")
    args = parser.parse_args(argv)
    if not 1 <= args.requests <= 100_000:
        parser.error("--requests must be in [1, 100000]")
    rows = []
    with tempfile.TemporaryDirectory() as root:
        store = LabelStore(os.path.join(root, "human"))
        n = 2 * args.requests
        session = store.create_session(_segments(n, 0), _segments(n, 1), env_id="none")
        store.serving = {session.index}
        clips = ClipWorker(store, lambda s: None)  # never started: no clip is drawn, /api/query only names them
        server = LabelServer(create_app(store, clips, TOKEN), TOKEN, host=HOST, port=0)
        server.start()
        try:
            queries = iter(range(n))
            for keep_alive in (True, False):
                kind = "keep-alive" if keep_alive else "fresh connection"
                gets = _time(server.port, "GET", "/api/query", [None] * args.requests, keep_alive,
                             time.monotonic() + args.max_seconds)  # fmt: skip
                answers = [json.dumps({"session": session.index, "query": next(queries), "choice": "left"}).encode()
                           for _ in range(args.requests)]  # fmt: skip
                posts = _time(server.port, "POST", "/api/answer", answers, keep_alive, time.monotonic() + args.max_seconds)
                for name, times in (("GET /api/query", gets), ("POST /api/answer", posts)):
                    ms = np.asarray(times) * 1000
                    rows.append({"request": name, "connection": kind, "n": len(ms),
                                 "p50_ms": round(float(np.percentile(ms, 50)), 2),
                                 "p99_ms": round(float(np.percentile(ms, 99)), 2),
                                 "requests_per_s": round(len(ms) / (ms.sum() / 1000), 1)})  # fmt: skip
        finally:
            server.stop()
            store.close()
    lines = ["| request | connection | n | p50 ms | p99 ms | requests/s |", "|---|---|---|---|---|---|"]
    lines += [f"| {r['request']} | {r['connection']} | {r['n']} | {r['p50_ms']} | {r['p99_ms']} | {r['requests_per_s']} |"
              for r in rows]  # fmt: skip
    write_results(args.out, "server_load", rows, "\n".join(lines))
    return 0


if __name__ == "__main__":
    sys.exit(main())
