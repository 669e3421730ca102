"""The ``sb3-qmix`` command line: ``--help`` of every subcommand, exit codes on bad input, ``eval`` and its GIF."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest

from sb3_qmix.cli import main

SUBCOMMANDS = {
    "train": ["CONFIG.yaml", "--total-timesteps", "--seed", "--log-dir", "--progress", "--set"],
    "eval": ["MODEL.zip", "--env", "--episodes", "--render", "--expert", "--threshold"],
    "benchmark": ["SUITE.yaml", "--seeds", "--workers", "--runs-dir", "--experiments"],
    "plot": ["RUNS_DIR", "--out", "--random", "--scripted"],
    "collect": ["--output", "--planner"],
    "finetune": ["dataset", "--output-dir"],
}


@pytest.mark.parametrize("command", sorted(SUBCOMMANDS))
def test_subcommand_help(command, capsys):
    with pytest.raises(SystemExit) as exc:
        main([command, "--help"])
    assert exc.value.code == 0
    out = capsys.readouterr().out
    for option in SUBCOMMANDS[command]:
        assert option in out, f"{command} --help does not mention {option}"


def _subparsers():
    import argparse

    from sb3_qmix.cli import build_parser

    action = next(a for a in build_parser()._actions if isinstance(a, argparse._SubParsersAction))
    return action.choices


@pytest.mark.parametrize("command", sorted(SUBCOMMANDS))
def test_every_option_has_help_and_shows_its_default(command):
    parser = _subparsers()[command]
    text = " ".join(parser.format_help().split())  # argparse wraps long lines
    for action in parser._actions:
        assert action.help, f"{command} {action.option_strings or action.dest} has no help text"
        if action.option_strings and action.default not in (None, False, [], "==SUPPRESS=="):
            assert f"default: {action.default}" in text or "default" in action.help.lower(), (
                f"{command} --help shows no default for {action.option_strings}"
            )


def test_defaults_the_review_found_missing_are_shown():
    parsers = _subparsers()
    for command, shown in [("eval", "(default: 10)"), ("train", "(default: runs/qmix)"),
                           ("collect", "(default: expert_dataset.jsonl)"), ("collect", "(default: 1000)"),
                           ("finetune", "LoRA rank (width of the low-rank update) (default: 16)")]:  # fmt: skip
        assert shown in " ".join(parsers[command].format_help().split()), (command, shown)


def test_eval_expert_choices_are_the_planner_registry():
    from sb3_qmix.experiments.settings import PLANNERS

    action = next(a for a in _subparsers()["eval"]._actions if "--expert" in a.option_strings)
    assert list(action.choices) == list(PLANNERS) and {"lbf", "rware"} <= set(action.choices)


def test_top_level_help_and_no_command(capsys):
    with pytest.raises(SystemExit) as exc:
        main(["--help"])
    assert exc.value.code == 0
    out = capsys.readouterr().out
    assert all(name in out for name in SUBCOMMANDS)
    assert main([]) == 2  # no subcommand: usage on stderr
    assert "usage: sb3-qmix" in capsys.readouterr().err
    with pytest.raises(SystemExit) as exc:
        main(["nope"])
    assert exc.value.code == 2


def test_python_dash_m_entry_point():
    result = subprocess.run([sys.executable, "-m", "sb3_qmix", "plot", "--help"], capture_output=True, text=True, timeout=120)
    assert result.returncode == 0 and "RUNS_DIR" in result.stdout


def test_closed_output_pipe_ends_quietly():
    # `sb3-qmix benchmark --dry-run | head`: the reader leaves before the listing is written.
    command = [sys.executable, "-m", "sb3_qmix", "benchmark", "examples/configs/real_envs_suite.yaml", "--dry-run"]
    process = subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    assert process.stdout is not None and process.stderr is not None
    process.stdout.close()
    err = process.stderr.read().decode()
    assert process.wait(timeout=120) == 141 and "Traceback" not in err and "BrokenPipeError" not in err, err


def test_train_bad_config_exit_code(tmp_path, capsys):
    bad = tmp_path / "bad.yaml"
    bad.write_text("algorithm: {learning_rat: 1e-3}\n")
    assert main(["train", str(bad), "--log-dir", str(tmp_path / "log")]) == 2
    err = capsys.readouterr().err
    assert str(bad) in err and "'algorithm.learning_rat'" in err and "Did you mean 'learning_rate'" in err
    assert main(["train", str(tmp_path / "missing.yaml")]) == 2
    assert "no such file" in capsys.readouterr().err
    assert main(["train", "--set", "algorithm.gama=0.9"]) == 2
    assert "Did you mean 'gamma'" in capsys.readouterr().err
    assert main(["train", "--set", "novalue"]) == 2
    assert not (tmp_path / "log").exists()  # nothing was trained


@pytest.fixture(scope="module")
def ensemble_model(tmp_path_factory):
    """A tiny QMIX with a mixer ensemble (so it has an uncertainty), trained for a few hundred steps."""
    from sb3_qmix import QMIX

    path = tmp_path_factory.mktemp("model") / "model.zip"
    model = QMIX("MlpPolicy", "simple_spread_v3", learning_starts=100, buffer_size=2000, ensemble_size=2,
                 policy_kwargs=dict(hidden_dim=8), seed=0)  # fmt: skip
    model.learn(400)
    model.save(path)
    return path


def test_eval_prints_returns_and_renders_gif_marking_expert_steps(ensemble_model, tmp_path, capsys):
    from PIL import Image

    from sb3_qmix import QMIX
    from sb3_qmix.envs import make_ma_vec_env

    # A threshold between the smallest and largest uncertainty of the episode: some steps go to the expert.
    model = QMIX.load(ensemble_model)
    env = make_ma_vec_env("simple_spread_v3", n_envs=1, seed=10_000, env_kwargs=dict(N=3))
    obs, values = env.reset(), []
    for _ in range(25):
        values.append(float(model.predict_uncertainty(obs)[0]))
        obs, *_ = env.step(model.predict(obs, deterministic=True)[0])
    threshold = float(np.median(values))

    gif = tmp_path / "episode.gif"
    code = main(["eval", str(ensemble_model), "--episodes", "2", "--render", str(gif), "--expert", "hungarian",
                 "--threshold", str(threshold)])  # fmt: skip
    assert code == 0
    out = capsys.readouterr().out
    assert "QMIX: team return" in out and "over 2 episodes of simple_spread_v3" in out
    assert "QMIX + hungarian expert above uncertainty" in out and "expert acted at" in out
    line = next(line for line in out.splitlines() if line.startswith("wrote "))
    assert "26 frames" in line  # 25 steps and the last state
    marked = [int(s) for s in line.split("expert steps [")[1].split("]")[0].split(", ")]
    assert 0 < len(marked) < 25

    image = Image.open(gif)
    assert image.n_frames == 26
    red = (220, 30, 30)
    for index in range(25):
        image.seek(index)
        corner = image.convert("RGB").getpixel((image.width - 2, image.height - 2))  # the border, if drawn
        assert (corner == red) == (index in marked), f"frame {index}: border {corner}, expert steps {marked}"


def test_eval_bad_input_exit_codes(ensemble_model, tmp_path, capsys):
    assert main(["eval", str(tmp_path / "missing.zip")]) == 2
    assert "no such file" in capsys.readouterr().err
    assert main(["eval", str(ensemble_model), "--expert", "astar"]) == 2
    assert "--expert needs --threshold" in capsys.readouterr().err
    assert main(["eval", str(ensemble_model), "--n-agents", "5"]) == 2
    err = capsys.readouterr().err
    assert "do not match the model's" in err
    assert "Fix: --n-agents 3 (the model has 3 agents" in err and "--n-agents asked for 5" in err  # not another env
    (tmp_path / "junk.zip").write_bytes(b"not a zip")
    assert main(["eval", str(tmp_path / "junk.zip")]) == 2
    assert "cannot load a QMIX model" in capsys.readouterr().err


def test_eval_of_a_model_that_does_not_record_its_env_says_what_the_model_has(tmp_path, capsys):
    pytest.importorskip("lbforaging")
    from sb3_qmix import QMIX
    from sb3_qmix.envs import make_ma_vec_env

    lbf = "lbforaging:Foraging-8x8-2p-2f-coop-v3"
    path = tmp_path / "lbf.zip"  # saved through the Python API from a built env: no config.yaml, no env name
    QMIX("MlpPolicy", make_ma_vec_env(lbf), policy_kwargs=dict(hidden_dim=8)).save(path)
    assert main(["eval", str(path)]) == 2
    err = capsys.readouterr().err
    assert "simple_spread_v3 is only the default" in err and "--env as in training" in err
    assert "the model has 2 agents" in err and "6 actions" in err
    named = tmp_path / "named.zip"  # built from the env's name: the model records it, and eval finds it
    QMIX("MlpPolicy", lbf, policy_kwargs=dict(hidden_dim=8)).save(named)
    assert main(["eval", str(named), "--episodes", "2"]) == 0
    assert f"env {lbf} (from the model)" in capsys.readouterr().out


def test_collect_then_finetune_from_the_command_line(tmp_path):
    pytest.importorskip("peft")
    from sb3_qmix.planners.llm import tiny_random_llm

    model, tokenizer = tiny_random_llm()
    model.save_pretrained(tmp_path / "tiny")
    tokenizer.save_pretrained(tmp_path / "tiny")
    data = tmp_path / "astar.jsonl"
    assert main(["collect", "-o", str(data), "--n-samples", "12", "--n-agents", "2", "--no-progress"]) == 0
    assert len(data.read_text().splitlines()) == 12
    out = tmp_path / "lora"
    code = main([
        "finetune", str(data), "-o", str(out), "--base-model", str(tmp_path / "tiny"), "--max-steps", "2",
        "--batch-size", "4", "--eval-fraction", "0.25", "--loss-on", "actions", "--no-progress", "--threads", "1",
    ])  # fmt: skip
    assert code == 0 and (out / "adapter_config.json").exists()


def test_gif_caption_sits_above_the_arena_and_names_no_uncertainty_without_an_ensemble(tmp_path):
    from PIL import Image

    from sb3_qmix import QMIX
    from sb3_qmix.envs import ParallelEnvAdapter, make_parallel_env
    from sb3_qmix.experiments.rendering import UncertaintyGatedPolicy, caption_height, record_episode_gif

    model = QMIX("MlpPolicy", "simple_spread_v3", n_envs=1, env_kwargs=dict(N=2), policy_kwargs=dict(hidden_dim=8))
    gif = tmp_path / "plain.gif"
    recording = record_episode_gif(UncertaintyGatedPolicy(model), "simple_spread_v3", gif, env_kwargs=dict(N=2), seed=3)
    assert recording.uncertainty == [], "no ensemble: no uncertainty to show"
    adapter = ParallelEnvAdapter(make_parallel_env("simple_spread_v3", dict(N=2, render_mode="rgb_array")))
    adapter.reset(seed=3)
    arena = adapter.render()  # the first frame, before any action
    image = Image.open(gif).convert("RGB")
    band = caption_height(arena.shape[0])
    assert image.size == (arena.shape[1], arena.shape[0] + band), "the band is added, not drawn over the arena"
    np.testing.assert_array_equal(np.asarray(image)[band:], arena[..., :3])


@pytest.mark.parametrize("facts", [False, True])
def test_collect_then_finetune_in_allocation_mode(tmp_path, facts):
    pytest.importorskip("peft")
    import json

    from sb3_qmix.planners.llm import PLANNER_CONFIG_FILE, tiny_random_llm

    model, tokenizer = tiny_random_llm()
    model.save_pretrained(tmp_path / "tiny")
    tokenizer.save_pretrained(tmp_path / "tiny")
    data = tmp_path / "alloc.jsonl"
    flags = ["--facts"] if facts else []
    assert main(["collect", "-o", str(data), "--mode", "allocate", "--n-samples", "8", "--no-progress", *flags]) == 0
    assert json.loads(data.read_text().splitlines()[0])["mode"] == "allocate"
    out = tmp_path / "lora"
    code = main([
        "finetune", str(data), "-o", str(out), "--base-model", str(tmp_path / "tiny"), "--max-steps", "1",
        "--batch-size", "4", "--eval-fraction", "0", "--no-progress", "--threads", "1",
    ])  # fmt: skip
    record = json.loads((out / PLANNER_CONFIG_FILE).read_text())
    assert code == 0 and record["mode"] == "allocate"
    assert record["prompt_format"] == ("ap3" if facts else "ap2")  # the prompt the records were collected with
