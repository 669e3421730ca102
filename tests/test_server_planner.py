"""OpenAIPlanner: parsing, retries, timeouts and HTTP errors against an in-process fake server
on 127.0.0.1; the real llama.cpp server test is ``slow``. Only loopback addresses are used."""

from __future__ import annotations

import contextlib
import json
import os
import socket
import subprocess
import sys
import threading
import time
import urllib.request
from collections.abc import Iterator
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path

import numpy as np
import pytest

from sb3_qmix.planners import AnswerParseError, OpenAIPlanner, PlannerError, PlanningPrompt

N = 3


def _obs(n_envs: int = 1, n_agents: int = N, seed: int = 0) -> dict[str, np.ndarray]:
    """simple_spread-shaped observations built directly (consistent positions, no env needed)."""
    rng = np.random.default_rng(seed)
    pos = rng.uniform(-1, 1, (n_envs, n_agents, 2))
    vel = rng.uniform(-0.5, 0.5, (n_envs, n_agents, 2))
    landmarks = rng.uniform(-1, 1, (n_envs, n_agents, 2))
    obs = []
    for e in range(n_envs):
        rows = []
        for i in range(n_agents):
            others = [j for j in range(n_agents) if j != i]
            rows.append(
                np.concatenate(
                    [vel[e, i], pos[e, i], (landmarks[e] - pos[e, i]).ravel(), (pos[e, others] - pos[e, i]).ravel()]
                    + [np.zeros(2 * (n_agents - 1))]
                )
            )
        obs.append(rows)
    return {"obs": np.asarray(obs, dtype=np.float32), "action_mask": np.ones((n_envs, n_agents, 5), dtype=np.int8)}


class FakeServer:
    """A scripted chat-completions server: each request pops the next behaviour."""

    def __init__(self) -> None:
        self.script: list[tuple] = []
        self.default: tuple = ("ok", "agent 1: 0\nagent 2: 0\nagent 3: 0")
        self.bodies: list[dict] = []
        lock = threading.Lock()
        outer = self

        class Handler(BaseHTTPRequestHandler):
            def log_message(self, *args: object) -> None:  # keep test output clean
                pass

            def do_POST(self) -> None:  # noqa: N802 (http.server's naming)
                length = int(self.headers.get("Content-Length", 0))
                body = json.loads(self.rfile.read(length))
                with lock:
                    outer.bodies.append(body)
                    kind, *args = outer.script.pop(0) if outer.script else outer.default
                if kind == "sleep":
                    time.sleep(args[0])
                    kind, args = "ok", args[1:]
                if kind == "status":
                    self.send_response(args[0])
                    self.end_headers()
                    self.wfile.write(b'{"error": "scripted"}')
                    return
                payload = (
                    args[0]
                    if kind == "raw"
                    else json.dumps({"choices": [{"message": {"role": "assistant", "content": args[0]}}]}).encode()
                )
                self.send_response(200)
                self.send_header("Content-Type", "application/json")
                self.send_header("Content-Length", str(len(payload)))
                self.end_headers()
                with contextlib.suppress(BrokenPipeError, ConnectionResetError):  # the client timed out first
                    self.wfile.write(payload)

        self.httpd = ThreadingHTTPServer(("127.0.0.1", 0), Handler)
        self.httpd.daemon_threads = True
        self.url = f"http://127.0.0.1:{self.httpd.server_address[1]}/v1"
        self.thread = threading.Thread(target=self.httpd.serve_forever, kwargs={"poll_interval": 0.02}, daemon=True)
        self.thread.start()

    def close(self) -> None:
        self.httpd.shutdown()
        self.httpd.server_close()


@pytest.fixture
def server() -> Iterator[FakeServer]:
    fake = FakeServer()
    yield fake
    fake.close()


def _planner(url: str, **kwargs: object) -> OpenAIPlanner:
    kwargs = {"timeout": 2.0, "max_retries": 2, "backoff": 0.01, **kwargs}
    return OpenAIPlanner(url, model="test-model", **kwargs)  # type: ignore[arg-type]


def test_valid_answer_and_request_body(server: FakeServer) -> None:
    server.script = [("ok", "agent 1: 2\nagent 2: 4\nagent 3: 0")]
    planner = _planner(server.url)
    actions, state = planner.predict(_obs())
    assert actions.tolist() == [[2, 4, 0]] and state is None
    body = server.bodies[0]
    assert body["model"] == "test-model" and body["temperature"] == 0.0
    user = body["messages"][-1]
    assert user["role"] == "user" and user["content"].startswith("You control 3 agents")
    assert "agent 3 at" in user["content"] and "response_format" not in body


def test_unbatched_observation(server: FakeServer) -> None:
    server.script = [("ok", "[1, 2, 3]")]
    obs = {k: v[0] for k, v in _obs().items()}
    actions, _ = _planner(server.url).predict(obs)
    assert actions.tolist() == [1, 2, 3]


def test_retries_500_then_succeeds(server: FakeServer) -> None:
    server.script = [("status", 500), ("status", 503), ("ok", "agent 1: 1\nagent 2: 1\nagent 3: 1")]
    planner = _planner(server.url)
    actions, _ = planner.predict(_obs())
    assert actions.tolist() == [[1, 1, 1]]
    assert planner.stats["retries"] == 2 and planner.stats["requests"] == 3 and planner.stats["failures"] == 0


def test_500s_exhaust_retries(server: FakeServer) -> None:
    server.default = ("status", 500)
    planner = _planner(server.url, max_retries=1)
    with pytest.raises(PlannerError, match="after 2 attempts.*HTTP 500"):
        planner.predict(_obs())
    assert planner.stats["requests"] == 2 and planner.stats["failures"] == 1


def test_client_error_is_not_retried(server: FakeServer) -> None:
    server.default = ("status", 404)
    planner = _planner(server.url)
    with pytest.raises(PlannerError, match="HTTP 404"):
        planner.predict(_obs())
    assert planner.stats["requests"] == 1


@pytest.mark.parametrize(
    "garbage",
    [
        ("raw", b"<html>not json</html>"),
        ("raw", b'{"choices": []}'),
        ("ok", "I think the agents should move left."),
        ("ok", "agent 1: 2\nagent 2: 4"),  # an agent missing
        ("ok", "agent 1: 2\nagent 2: 9\nagent 3: 0"),  # an action out of range
        ("ok", "__import__('os').system('echo pwned')"),  # never evaluated
    ],
)
def test_garbage_is_retried_then_recovers(server: FakeServer, garbage: tuple) -> None:
    server.script = [garbage, ("ok", "agent 1: 3\nagent 2: 3\nagent 3: 3")]
    planner = _planner(server.url)
    actions, _ = planner.predict(_obs())
    assert actions.tolist() == [[3, 3, 3]] and planner.stats["retries"] == 1


def test_masked_action_is_rejected(server: FakeServer) -> None:
    server.default = ("ok", "agent 1: 2\nagent 2: 4\nagent 3: 0")
    obs = _obs()
    obs["action_mask"][0, 1, 4] = 0  # agent 2 may not go up
    planner = _planner(server.url, max_retries=1)
    with pytest.raises(PlannerError, match="agent 2 is not available"):
        planner.predict(obs)
    assert planner.stats["invalid"] == 2


def test_timeout_is_bounded(server: FakeServer) -> None:
    server.default = ("sleep", 1.0, "agent 1: 0\nagent 2: 0\nagent 3: 0")
    planner = _planner(server.url, timeout=0.2, max_retries=1)
    start = time.perf_counter()
    with pytest.raises(PlannerError, match="within 0.2 s"):
        planner.predict(_obs())
    assert time.perf_counter() - start < 1.5  # two attempts of 0.2 s, not two of the server's 1 s


def test_timeout_then_recovers(server: FakeServer) -> None:
    server.script = [("sleep", 1.0, "agent 1: 0\nagent 2: 0\nagent 3: 0"), ("ok", "agent 1: 4\nagent 2: 4\nagent 3: 4")]
    actions, _ = _planner(server.url, timeout=0.3).predict(_obs())
    assert actions.tolist() == [[4, 4, 4]]


def test_connection_refused() -> None:
    with socket.socket() as sock:  # a loopback port nobody listens on
        sock.bind(("127.0.0.1", 0))
        port = sock.getsockname()[1]
    planner = _planner(f"http://127.0.0.1:{port}/v1", max_retries=1)
    with pytest.raises(PlannerError, match="cannot reach"):
        planner.predict(_obs())


def test_batch_is_sent_concurrently(server: FakeServer) -> None:
    server.default = ("sleep", 0.3, "agent 1: 2\nagent 2: 2\nagent 3: 2")
    planner = _planner(server.url, max_workers=4)
    start = time.perf_counter()
    actions, _ = planner.predict(_obs(n_envs=4))
    assert actions.shape == (4, 3) and (actions == 2).all()
    assert time.perf_counter() - start < 1.0  # 4 x 0.3 s in sequence would be 1.2 s
    assert len({b["messages"][-1]["content"] for b in server.bodies}) == 4


def test_json_schema_follows_the_mask(server: FakeServer) -> None:
    server.script = [("ok", '{"actions": [1, 0, 2]}')]
    obs = _obs()
    obs["action_mask"][0, 1] = [1, 0, 0, 0, 0]
    actions, _ = _planner(server.url, response_format="json_schema").predict(obs)
    assert actions.tolist() == [[1, 0, 2]]
    schema = server.bodies[0]["response_format"]["json_schema"]["schema"]["properties"]["actions"]
    assert schema["prefixItems"][1] == {"enum": [0]} and schema["minItems"] == schema["maxItems"] == 3


def test_bad_arguments() -> None:
    with pytest.raises(ValueError, match="http"):
        OpenAIPlanner("127.0.0.1:8080")
    with pytest.raises(ValueError, match="response_format"):
        OpenAIPlanner(response_format="yaml")


def test_parse_answer_formats() -> None:
    prompt = PlanningPrompt()
    assert prompt.parse_answer("agent 1: 2\nAgent 2 : 4\n\nagent 3:0", 3).tolist() == [2, 4, 0]
    assert prompt.parse_answer("```json\n[2, 4, 0]\n```", 3).tolist() == [2, 4, 0]
    assert prompt.parse_answer('{"actions": [2, 4, 0]}', 3).tolist() == [2, 4, 0]
    for bad in ["agent 1: 2\nagent 1: 3\nagent 3: 0", "[2, 4]", "[2, 4, true]", "{'actions': [1]}", "2 4 0", ""]:
        with pytest.raises(AnswerParseError):
            prompt.parse_answer(bad, 3)


# ---------------------------------------------------------------------------------------------
# a real server: llama-cpp-python serving the default model's GGUF file
# ---------------------------------------------------------------------------------------------


@pytest.mark.slow
def test_llama_cpp_server(tmp_path: Path) -> None:
    pytest.importorskip(
        "llama_cpp.server", reason="llama-cpp-python[server] is not installed (pip install 'llama-cpp-python[server]')"
    )
    gguf = pytest.importorskip("sb3_qmix.planners.llm").default_gguf_path()
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        port = sock.getsockname()[1]
    cmd = [sys.executable, "-m", "llama_cpp.server", "--model", str(gguf), "--host", "127.0.0.1", "--port", str(port),
           "--n_ctx", "1024", "--chat_format", "gemma", "--n_threads", "2"]  # fmt: skip
    log = open(tmp_path / "server.log", "wb")  # noqa: SIM115 (a pipe would fill up and block the server)
    proc = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, env={**os.environ, "NO_PROXY": "*"})
    try:
        base = f"http://127.0.0.1:{port}/v1"
        opener = urllib.request.build_opener(urllib.request.ProxyHandler({}))
        deadline = time.time() + 120
        while True:  # wait (bounded) for the server to come up
            if proc.poll() is not None:
                pytest.fail(f"llama_cpp.server exited: {(tmp_path / 'server.log').read_text()[-2000:]}")
            try:
                opener.open(base + "/models", timeout=2).read()
                break
            except OSError:
                if time.time() > deadline:
                    pytest.fail("llama_cpp.server did not come up within 120 s")
                time.sleep(1)
        # structured output: the server's grammar only allows the available actions
        obs = _obs(n_envs=2)
        obs["action_mask"][:, 0] = [1, 0, 0, 0, 0]
        planner = OpenAIPlanner(base, model=str(gguf), response_format="json_object", timeout=60, max_retries=1)
        actions, _ = planner.predict(obs)
        assert actions.shape == (2, 3) and (actions[:, 0] == 0).all() and planner.stats["invalid"] == 0
        # free text: the 270M model's own answer is parsed strictly; it may well be invalid
        text_planner = OpenAIPlanner(base, model=str(gguf), timeout=60, max_retries=0)
        try:
            text_planner.predict(_obs())
        except PlannerError as err:
            assert "gave up" in str(err)
        assert text_planner.stats["requests"] == 1
    finally:
        proc.terminate()
        try:
            proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            proc.kill()
        log.close()
