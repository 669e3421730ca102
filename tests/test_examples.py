"""Run every script in examples/ with tiny budgets: it must exit cleanly and print its results.

The docs take their code blocks from these scripts, so this file also checks the docs' code.
Scripts run in this process (runpy) to avoid one interpreter start and torch import per script.
"""

from __future__ import annotations

import re
import runpy
import sys
from pathlib import Path

import pytest

EXAMPLES = Path(__file__).resolve().parent.parent / "examples"
NUMBER = r"-?\d+(?:\.\d+)?"

# script -> (tiny-budget arguments, regexes its output must contain, files it must write)
CASES: dict[str, tuple[str, list[str], list[str]]] = {
    "train_simple_spread.py": (
        "--total-timesteps 400 --learning-starts 50 --n-eval-episodes 1 --embed-dim 8 --save-path model",
        [
            rf"mean team return over 1 episodes: {NUMBER} \+/- {NUMBER}",
            r"saved to .*model\.zip \(policy AttnPolicy\)",
            rf"loaded model: actions shape \(1, 3\), return over 25 steps {NUMBER}",
        ],
        ["model.zip"],
    ),
    "fast_preset.py": (
        "--total-timesteps 3200 --learning-starts 1600 --n-eval-episodes 1",
        [rf"trained 3200 env steps in {NUMBER} s", rf"mean team return over 1 episodes: {NUMBER} \+/- {NUMBER}"],
        [],
    ),
    "two_step_game.py": (
        "--total-timesteps 1000",
        # The docs quote this output (guide/mixers.md); tests/test_two_step_learning.py covers more seeds.
        [r"optimal return 8; best additive \(VDN\) return 7", r"qmix: greedy return 8\n", r"vdn: greedy return 7\n"],
        [],
    ),
    "recurrent_lstm.py": (
        "--total-timesteps 75 --learning-starts 50 --hidden-dim 8 --n-eval-episodes 1",
        # LSTM state [h | c]: (n_envs, n_agents, 2 * hidden_dim)
        [rf"hidden state shape \(1, 3, 16\); one episode's team return {NUMBER}", r"mean team return over 1 episodes"],
        [],
    ),
    "callbacks.py": (
        "--total-timesteps 100 --learning-starts 50 --eval-freq 50 --save-freq 50 --n-eval-episodes 1 --log-dir logs",
        [rf"best mean eval return: {NUMBER}", r"checkpoints: \['qmix_100_steps\.zip', 'qmix_50_steps\.zip'\]"],
        ["logs/best/best_model.zip", "logs/eval/evaluations.npz"],
    ),
    "grid_envs.py": (
        "--total-timesteps 120 --learning-starts 60 --rware-steps 60",
        [
            r"rware: obs \(2, 71\), state \(456,\), 5 actions, episode limit 60",
            r"lbf: obs \(2, 12\), state \(14,\), 6 actions, episode limit 50",
            r"RwarePlanner: \d+ deliveries in 60 steps",
            r"LbfPlanner: return 1\.00 in \d+ steps",
            r"the expert acted at \d+ of \d+ env steps",
        ],
        [],
    ),
    "pettingzoo_api.py": (
        "--total-timesteps 75 --learning-starts 50 --episodes 1",
        [rf"episode 0: actions for \['agent_0', 'agent_1', 'agent_2'\]; team return {NUMBER}"],
        [],
    ),
    "vec_envs.py": (
        "--total-timesteps 200 --learning-starts 100 --n-envs 4",
        [
            r"action space: MultiDiscrete\(\[5 5 5\]\)",
            r"episode limit: 25",
            r"DummyVecEnv: obs \(2, 3, 18\), state \(2, 54\), mask \(2, 3, 5\)",
            r"trained 200 env steps on 4 VecSimpleSpread worlds",
        ],
        [],
    ),
    "astar_planner.py": (
        "--n-eval-episodes 1",
        [
            rf"AStarPlanner: mean team return {NUMBER} \+/- {NUMBER} over 1 episodes",
            rf"HungarianPlanner: mean team return {NUMBER} \+/- {NUMBER} over 1 episodes",
        ],
        [],
    ),
    "llm_planner.py": (
        "--n-eval-episodes 1",
        [
            r"prompt:\nYou control 3 agents in a 2D world with 3 landmarks",
            r"joint action \[\d, \d, \d\], answer text:\nagent 1 ?: \d",
            rf"mean team return {NUMBER} \+/- {NUMBER} over 1 episodes",
            r"queries 26, invalid answer rate 0\.000",
        ],
        [],
    ),
    "openai_server.py": (
        "--n-envs 2 --n-eval-episodes 2",
        [
            rf"http://127\.0\.0\.1:\d+/v1: mean team return {NUMBER} \+/- {NUMBER} over 2 episodes",
            r"requests 50, retries 0, invalid 0, failures 0",
        ],
        [],
    ),
    "expert_exploration.py": (
        "--total-timesteps 1200 --learning-starts 200 --warmup-steps 400 --n-eval-episodes 1",
        [
            r"expert queries [1-9]\d* of 1200 env steps \(rate 0\.\d+\), expert transitions [1-9]\d*, failures 0",
            rf"ensemble uncertainty at reset: mean {NUMBER} over 8 envs",
            rf"mean team return over 1 episodes: {NUMBER}",
        ],
        [],
    ),
    "finetune_planner.py": (
        "--n-samples 40 --max-steps 5 --output-dir lora",
        [
            r"wrote 40 records to lora/expert_dataset\.jsonl; first answer:\nagent 1: \d\nagent 2: \d\nagent 3: \d",
            rf"5 steps, train loss {NUMBER}, held-out action accuracy {NUMBER} -> {NUMBER}; adapter in lora",
            rf"fine-tuned planner: mean team return {NUMBER}",
        ],
        ["lora/expert_dataset.jsonl", "lora/adapter_config.json", "lora/sb3_qmix_planner.json"],
    ),
}
# optional dependencies (extras) an example needs; its test is skipped without them
REQUIRES = {"llm_planner.py": "transformers", "finetune_planner.py": "peft"}


def run_example(name: str, args: str, monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    monkeypatch.chdir(tmp_path)  # files the script writes land in tmp_path
    monkeypatch.setattr(sys, "argv", [str(EXAMPLES / name), *args.split()])
    try:
        runpy.run_path(str(EXAMPLES / name), run_name="__main__")
    except SystemExit as exc:  # argparse errors and sys.exit(...)
        assert exc.code in (0, None), f"{name} exited with {exc.code}"


def test_every_example_is_tested():
    assert sorted(p.name for p in EXAMPLES.glob("*.py")) == sorted(CASES)


@pytest.mark.parametrize("name", sorted(CASES))
def test_example_runs(name, monkeypatch, tmp_path, capsys):
    if name in REQUIRES:
        pytest.importorskip(REQUIRES[name], reason=f"{name} needs the llm extra (pip install -e .[llm])")
    args, patterns, files = CASES[name]
    run_example(name, args, monkeypatch, tmp_path)
    out = capsys.readouterr().out
    for pattern in patterns:
        assert re.search(pattern, out), f"{name}: no match for {pattern!r} in output:\n{out}"
    for file in files:
        assert (tmp_path / file).is_file(), f"{name} did not write {file}"
