"""Plan through an OpenAI-compatible chat-completions server (vLLM, llama.cpp, Ollama).

    python examples/openai_server.py                        # against a stand-in server started here
    python examples/openai_server.py --base-url http://127.0.0.1:8080/v1 --model default   # llama.cpp
    python examples/openai_server.py --base-url http://127.0.0.1:11434/v1 --model gemma3:270m  # Ollama

Without ``--base-url`` the script starts a small stand-in server on 127.0.0.1 that reads the
planning prompt and sends every agent towards its nearest landmark, so the client side
(prompt, request, strict answer parsing, retries) runs without any model.
"""

from __future__ import annotations

import argparse
import json
import re
import threading
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer

from stable_baselines3.common.evaluation import evaluate_policy

from sb3_qmix.envs import make_ma_vec_env
from sb3_qmix.planners import OpenAIPlanner

_AGENT_LINE = re.compile(r"agent (\d+) at \S+ velocity \S+; landmarks ([-\d, ]+)")


def nearest_landmark_answer(prompt: str) -> str:
    """What the stand-in server answers: each agent moves along the larger axis to its nearest landmark."""
    lines = []
    for agent, landmarks in _AGENT_LINE.findall(prompt):
        rel = [tuple(int(v) for v in pair.split(",")) for pair in landmarks.split()]
        dx, dy = min(rel, key=lambda p: p[0] ** 2 + p[1] ** 2)
        if max(abs(dx), abs(dy)) <= 1:
            action = 0  # stay
        elif abs(dx) >= abs(dy):
            action = 2 if dx > 0 else 1  # right / left
        else:
            action = 4 if dy > 0 else 3  # up / down
        lines.append(f"agent {agent}: {action}")
    return "\n".join(lines)


class StandInHandler(BaseHTTPRequestHandler):
    """``POST /v1/chat/completions`` answered by :func:`nearest_landmark_answer`."""

    def log_message(self, *args: object) -> None:
        pass

    def do_POST(self) -> None:  # noqa: N802 (http.server's naming)
        body = json.loads(self.rfile.read(int(self.headers.get("Content-Length", 0))))
        answer = nearest_landmark_answer(body["messages"][-1]["content"])
        payload = json.dumps({"choices": [{"message": {"role": "assistant", "content": answer}}]}).encode()
        self.send_response(200)
        self.send_header("Content-Type", "application/json")
        self.send_header("Content-Length", str(len(payload)))
        self.end_headers()
        self.wfile.write(payload)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--base-url", default=None, help="the server's OpenAI API root; a stand-in server when omitted")
    parser.add_argument("--model", default="default", help="model name the server knows")
    parser.add_argument("--n-envs", type=int, default=2, help="envs per batch (requests are sent concurrently)")
    parser.add_argument("--n-eval-episodes", type=int, default=2)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)

    server = None
    base_url = args.base_url
    if base_url is None:
        server = ThreadingHTTPServer(("127.0.0.1", 0), StandInHandler)  # port 0: any free port
        threading.Thread(target=server.serve_forever, daemon=True).start()
        base_url = f"http://127.0.0.1:{server.server_address[1]}/v1"

    planner = OpenAIPlanner(base_url, model=args.model, timeout=10.0, max_retries=2)
    env = make_ma_vec_env("simple_spread_v3", n_envs=args.n_envs, seed=args.seed)
    try:
        mean_return, std_return = evaluate_policy(planner, env, n_eval_episodes=args.n_eval_episodes)  # type: ignore[arg-type]
    finally:
        if server is not None:
            server.shutdown()
            server.server_close()
    print(f"{base_url}: mean team return {mean_return:.2f} +/- {std_return:.2f} over {args.n_eval_episodes} episodes")
    stats = planner.stats
    print(
        f"requests {stats['requests']}, retries {stats['retries']}, invalid {stats['invalid']}, failures {stats['failures']}"
    )


if __name__ == "__main__":
    main()
