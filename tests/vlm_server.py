"""A scriptable local server speaking the OpenAI chat-completions protocol, standing in for a VLM served by vLLM.

It is a real HTTP server process (stdlib `http.server`, one thread per connection) that tests, benchmarks and other
engineers start as a subprocess; it binds 127.0.0.1 only and exits by itself after --lifetime-s.

    python tests/vlm_server.py --port 0 --mode good            # prints the port on its first stdout line
    python tests/vlm_server.py --port 0 --mode mix --mix good:6,http_429:1,timeout:1 --transient 1 --latency 0.05

Endpoints: POST /v1/chat/completions, GET /v1/models, GET /stats (JSON counts: requests, by_behaviour, distinct
request bodies, attempts of the most retried body, in_flight now, max_in_flight ever), POST /reset (zero the counts).

Behaviours (--mode, or weights in --mix; a body's behaviour is picked from its sha256, so a retry of the same request
meets the same behaviour, unless --transient N makes failures last only for a body's first N attempts):
  good       a well-formed answer: <think> with "Goal:" (read from the prompt's grounding hints, when present) and
             "Decision:" (the expert's manoeuvre, read from the prompt's waypoints), then <summary>
  http_429   429 with Retry-After: 0            http_500   500            http_400   400 (a client error)
  hang       sleeps --hang-s before answering (past the client's timeout)
  malformed  200 with a body that is not JSON   truncated  finish_reason "length" and half an answer
  offformat  prose without the tags             empty      an empty message
--latency L delays every chat answer by L seconds. --api-key-env NAME makes it require "Bearer $NAME" (401 else).

From Python (tests): `with VLMServer("--mode", "good") as server: server.url, server.stats()`.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import math
import os
import re
import socket
import subprocess
import sys
import threading
import time
import urllib.request
from collections import Counter
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))  # runnable as a script from anywhere
from annotators.records import expert_manoeuvre  # noqa: E402

BEHAVIOURS = ("good", "http_429", "http_500", "http_400", "hang", "malformed", "truncated", "offformat", "empty")
FAILURES = frozenset(BEHAVIOURS) - {"good"}
_WAYPOINT = re.compile(r"\((-?[\d.]+), (-?[\d.]+), (-?[\d.]+)\)")


def good_answer(prompt: str) -> str:
    """An answer the project's filters keep: it names no object, states the goal status given by the grounding hints
    (or "not visible" without them) and decides the manoeuvre the waypoints in the prompt imply."""
    line = next((x for x in prompt.splitlines() if x.startswith("The expert will move along")), "")
    waypoints = [(float(x), float(y), math.radians(float(t))) for x, y, t in _WAYPOINT.findall(line)]
    trajectory = np.array(waypoints, dtype=np.float32).reshape(-1, 3)
    decision = expert_manoeuvre(trajectory, "In words: stop here." in prompt)
    goal = "visible" if "goal visible: yes" in prompt else "not visible"
    return (f"<think>I compare what I see now with what I remember and follow the route ahead. Goal: {goal}. "
            f"That is the way to go. Decision: {decision}.</think>"
            "<summary>A stretch of the apartment passed on the way to the goal.</summary>")


def _completion(text: str, finish: str = "stop", model: str = "test-vlm") -> bytes:
    return json.dumps({
        "id": "chatcmpl-test", "object": "chat.completion", "created": int(time.time()), "model": model,
        "choices": [{"index": 0, "message": {"role": "assistant", "content": text}, "finish_reason": finish}],
        "usage": {"prompt_tokens": 1, "completion_tokens": 1, "total_tokens": 2},
    }).encode()


class _State:
    def __init__(self, args: argparse.Namespace) -> None:
        self.args = args
        self.lock = threading.Lock()
        weights = dict(item.split(":") for item in args.mix.split(",")) if args.mode == "mix" else {args.mode: 1}
        unknown = set(weights) - set(BEHAVIOURS)
        if unknown:
            raise SystemExit(f"unknown behaviour(s): {', '.join(sorted(unknown))} (known: {', '.join(BEHAVIOURS)})")
        self.wheel = [name for name, weight in weights.items() for _ in range(int(weight))]
        self.key = os.environ.get(args.api_key_env) if args.api_key_env else None
        self.reset()

    def reset(self) -> None:
        with self.lock:
            self.requests, self.in_flight, self.max_in_flight, self.unauthorised = 0, 0, 0, 0
            self.by_behaviour: Counter[str] = Counter()
            self.attempts: Counter[str] = Counter()

    def stats(self) -> dict[str, Any]:
        with self.lock:
            return {"requests": self.requests, "by_behaviour": dict(self.by_behaviour),
                    "distinct": len(self.attempts), "most_attempts": max(self.attempts.values(), default=0),
                    "in_flight": self.in_flight, "max_in_flight": self.max_in_flight,
                    "unauthorised": self.unauthorised}

    def begin(self, body: bytes) -> str:
        digest = hashlib.sha256(body).hexdigest()
        with self.lock:
            self.requests += 1
            self.in_flight += 1
            self.max_in_flight = max(self.max_in_flight, self.in_flight)
            self.attempts[digest] += 1
            behaviour = self.wheel[int(digest[:8], 16) % len(self.wheel)]
            if behaviour in FAILURES and 0 < self.args.transient < self.attempts[digest]:
                behaviour = "good"
            self.by_behaviour[behaviour] += 1
        return behaviour

    def end(self) -> None:
        with self.lock:
            self.in_flight -= 1


class _Handler(BaseHTTPRequestHandler):
    protocol_version = "HTTP/1.1"
    server: _Server

    def setup(self) -> None:
        super().setup()
        # headers and body go out in two writes: without this, Nagle's algorithm meets the client's delayed ACK
        self.request.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)

    def log_message(self, format: str, *args: Any) -> None:  # quiet: tests read stdout for the port only
        pass

    def _reply(self, status: int, body: bytes, headers: dict[str, str] | None = None) -> None:
        self.send_response(status)
        self.send_header("Content-Type", "application/json")
        self.send_header("Content-Length", str(len(body)))
        for name, value in (headers or {}).items():
            self.send_header(name, value)
        self.end_headers()
        self.wfile.write(body)

    def _authorised(self) -> bool:
        state = self.server.state
        if state.key is None or self.headers.get("Authorization") == f"Bearer {state.key}":
            return True
        with state.lock:
            state.unauthorised += 1
        self._reply(401, b'{"error": {"message": "invalid api key"}}')
        return False

    def do_GET(self) -> None:
        state = self.server.state
        if self.path == "/stats":
            self._reply(200, json.dumps(state.stats()).encode())
        elif self.path == "/v1/models" and self._authorised():
            self._reply(200, json.dumps({"object": "list", "data": [{"id": state.args.model}]}).encode())
        elif self.path != "/v1/models":
            self._reply(404, b'{"error": "not found"}')

    def do_POST(self) -> None:
        body = self.rfile.read(int(self.headers.get("Content-Length", "0")))
        state = self.server.state
        if self.path == "/reset":
            state.reset()
            self._reply(200, b"{}")
            return
        if self.path != "/v1/chat/completions":
            self._reply(404, b'{"error": "not found"}')
            return
        if not self._authorised():
            return
        behaviour = state.begin(body)
        try:
            time.sleep(state.args.latency)
            self._answer(behaviour, body)
        finally:
            state.end()

    def _answer(self, behaviour: str, body: bytes) -> None:
        args = self.server.state.args
        try:
            request = json.loads(body)
            prompt = "\n".join(part["text"] for part in request["messages"][0]["content"] if part["type"] == "text")
        except (ValueError, KeyError, TypeError, IndexError):
            self._reply(400, b'{"error": {"message": "bad request body"}}')
            return
        if behaviour == "hang":
            time.sleep(args.hang_s)
            behaviour = "good"
        if behaviour == "good":
            self._reply(200, _completion(good_answer(prompt), model=args.model))
        elif behaviour.startswith("http_"):
            status = int(behaviour.removeprefix("http_"))
            self._reply(status, json.dumps({"error": {"message": f"scripted {status}"}}).encode(),
                        {"Retry-After": "0"} if status == 429 else None)
        elif behaviour == "malformed":
            self._reply(200, b'{"choices": [{"message": {"content": "<think>cut')
        elif behaviour == "truncated":
            self._reply(200, _completion(good_answer(prompt)[:40], finish="length", model=args.model))
        elif behaviour == "offformat":
            self._reply(200, _completion("Sure! The robot should simply keep moving.", model=args.model))
        else:
            self._reply(200, _completion("", model=args.model))


class _Server(ThreadingHTTPServer):
    daemon_threads = True
    state: _State

    def handle_error(self, request: Any, client_address: Any) -> None:
        pass  # a client that gave up on a hung answer closes its socket; nothing to report


def serve(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--port", type=int, default=0, help="0 picks a free port (printed on the first line)")
    parser.add_argument("--mode", choices=(*BEHAVIOURS, "mix"), default="good")
    parser.add_argument("--mix", default="good:1", help="weights for --mode mix, e.g. good:6,http_500:1")
    parser.add_argument("--transient", type=int, default=0,
                        help="failures last only for a body's first N attempts (0: for every attempt)")
    parser.add_argument("--latency", type=float, default=0.0, help="seconds before every chat answer")
    parser.add_argument("--hang-s", type=float, default=5.0, help="how long a hang lasts")
    parser.add_argument("--model", default="test-vlm", help="the model id /v1/models lists")
    parser.add_argument("--api-key-env", default=None, help="require the key held in this environment variable")
    parser.add_argument("--lifetime-s", type=float, default=900.0, help="exit by itself after this long")
    args = parser.parse_args(argv)
    server = _Server(("127.0.0.1", args.port), _Handler)
    server.state = _State(args)
    print(server.server_address[1], flush=True)
    timer = threading.Timer(args.lifetime_s, server.shutdown)
    timer.daemon = True
    timer.start()
    server.serve_forever()


class VLMServer:
    """The server as a subprocess: `with VLMServer("--mode", "mix", "--mix", "good:1,http_500:1") as s: s.url`."""

    def __init__(self, *args: str, port: int = 0, env: dict[str, str] | None = None) -> None:
        self.process = subprocess.Popen([sys.executable, __file__, "--port", str(port), *args],
                                        stdout=subprocess.PIPE, text=True, env=env)
        line = self.process.stdout.readline() if self.process.stdout else ""
        if not line.strip().isdigit():
            self.close()
            raise RuntimeError(f"vlm_server did not start (printed {line!r})")
        self.port = int(line)
        self.url = f"http://127.0.0.1:{self.port}/v1"

    def stats(self) -> dict[str, Any]:
        with urllib.request.urlopen(f"http://127.0.0.1:{self.port}/stats", timeout=10) as reply:
            return json.loads(reply.read())

    def reset(self) -> None:
        urllib.request.urlopen(urllib.request.Request(f"http://127.0.0.1:{self.port}/reset", data=b"{}"),
                               timeout=10).close()

    def close(self) -> None:
        self.process.terminate()
        self.process.wait(timeout=10)
        if self.process.stdout:
            self.process.stdout.close()

    def __enter__(self) -> VLMServer:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


if __name__ == "__main__":
    serve()
