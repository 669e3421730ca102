"""LLMPlanner in allocation mode, the persistent answer cache and adapter records, on a tiny random
Gemma 3 built in the test (no model file, no network)."""

from __future__ import annotations

import copy
import json
import sys
import warnings
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

pytest.importorskip("transformers", reason="the LLM extra is not installed (pip install 'sb3_qmix[llm]')")
import torch  # noqa: E402

from sb3_qmix.planners import AStarPlanner, LLMPlanner  # noqa: E402
from sb3_qmix.planners.allocation import AllocationPrompt  # noqa: E402
from sb3_qmix.planners.llm import PLANNER_CONFIG_FILE, tiny_random_llm  # noqa: E402

sys.path.insert(0, str(Path(__file__).parent))
from test_llm_planner import rollout_obs  # noqa: E402

pytestmark = pytest.mark.usefixtures("no_network")


@pytest.fixture(scope="module")
def tiny() -> tuple:
    return tiny_random_llm(seed=0)


@pytest.mark.parametrize("n_agents", [3, 5, 8])
def test_allocation_mode_plans_with_astar_for_n_agents(tiny: tuple, n_agents: int) -> None:
    model, tokenizer = tiny
    planner = LLMPlanner(model, tokenizer, mode="allocate", dtype="float32")
    obs = rollout_obs(n_agents, n_envs=2)
    actions, _ = planner.predict(obs)
    allocation = planner.allocator.last_allocation
    assert all(sorted(row) == list(range(n_agents)) for row in allocation.tolist())
    np.testing.assert_array_equal(actions, AStarPlanner().plan_assigned(obs["obs"], obs["action_mask"], allocation))
    assert planner.invalid_rate == 0.0 and planner.stats["decisions"] == 2 * n_agents


def test_constrained_local_path_cannot_answer_an_invalid_allocation(tiny: tuple, monkeypatch: pytest.MonkeyPatch) -> None:
    """Even a model that puts every agent on landmark 1 with certainty yields distinct landmarks."""
    model, tokenizer = tiny
    for decoding in ("sequential", "joint"):
        planner = LLMPlanner(model, tokenizer, mode="allocate", dtype="float32", decoding=decoding)

        def greedy_model(prompts: list, n_agents: int, n_labels: int) -> torch.Tensor:
            logits = torch.zeros(len(prompts), n_agents, n_labels)
            logits[..., 0] = 50.0  # all agents: landmark 1
            return logits

        monkeypatch.setattr(planner, "score_prompts", greedy_model)
        obs = rollout_obs(5, n_envs=3)
        for deterministic in (True, False):
            planner.predict(obs, deterministic=deterministic)
            assert all(sorted(row) == list(range(5)) for row in planner.allocator.last_allocation.tolist())
            planner.allocator.reset()
        assert planner.invalid_rate == 0.0


def test_allocation_scores_are_over_landmark_tokens(tiny: tuple) -> None:
    model, tokenizer = tiny
    planner = LLMPlanner(model, tokenizer, mode="allocate", dtype="float32")
    obs = rollout_obs(4, n_envs=2)
    logits = planner.action_logits(obs)
    assert logits.shape == (2, 4, 4) and np.isfinite(logits).all()
    tokens = planner.action_token_ids(4, 4)
    assert [tokenizer.decode([t]) for t in tokens.tolist()] == ["1", "2", "3", "4"]


def test_mode_and_prompt_must_agree(tiny: tuple) -> None:
    model, tokenizer = tiny
    with pytest.raises(ValueError, match="mode must be one of"):
        LLMPlanner(model, tokenizer, mode="plan")
    with pytest.raises(ValueError, match="serves mode='allocate'"):
        LLMPlanner(model, tokenizer, mode="actions", prompt=AllocationPrompt())
    assert LLMPlanner(model, tokenizer, prompt=AllocationPrompt()).mode == "allocate"


# -- the persistent answer cache ------------------------------------------------------------


@pytest.mark.parametrize("mode", ["actions", "allocate"])
def test_cached_rerun_asks_nothing_and_is_identical(tiny: tuple, tmp_path: Path, mode: str) -> None:
    model, tokenizer = tiny
    path = tmp_path / "answers.jsonl"
    observations = [rollout_obs(3, n_envs=2, seed=s) for s in range(3)]
    first = LLMPlanner(model, tokenizer, mode=mode, dtype="float32", cache=path)
    answers = [first.predict(o)[0] for o in observations]
    assert first.cache_misses == 6 and first.cache_hits == 0

    rerun = LLMPlanner(model, tokenizer, mode=mode, dtype="float32", cache=path)

    def no_model(*args: object, **kwargs: object) -> None:
        raise AssertionError("the model was asked although every answer is cached")

    rerun.score_prompts = no_model  # type: ignore[method-assign]
    again = [rerun.predict(o)[0] for o in observations]
    for a, b in zip(answers, again, strict=True):
        np.testing.assert_array_equal(a, b)
    assert rerun.cache_hits == 6 and rerun.cache_misses == 0
    # another mode, prompt or model is another key: each varied alone, each misses every answer
    other_mode = "actions" if mode == "allocate" else "allocate"
    other_model = tiny_random_llm(seed=1)[0]
    for name, kwargs in [
        ("prompt", {"prompt": type(first.prompt)(scale=10)}),
        ("mode", {"mode": other_mode}),
        ("model", {"model": other_model}),
    ]:
        settings = {"model": model, "tokenizer": tokenizer, "mode": mode, "dtype": "float32", "cache": path, **kwargs}
        other = LLMPlanner(**settings)
        other.predict(observations[0])
        assert other.cache_hits == 0 and other.cache_misses == 2, f"another {name} must be another key"


@pytest.mark.parametrize("damage", ["truncate", "garbage", "header"])
def test_corrupt_cache_is_reported_once_and_ignored(tiny: tuple, tmp_path: Path, damage: str) -> None:
    model, tokenizer = tiny
    path = tmp_path / "answers.jsonl"
    obs = rollout_obs(3, n_envs=2)
    expected = LLMPlanner(model, tokenizer, dtype="float32", cache=path).predict(obs)[0]
    text = path.read_text()
    path.write_text({"truncate": text[:-7], "garbage": text + "{not json\n", "header": text.split("\n", 1)[1]}[damage])
    with pytest.warns(RuntimeWarning, match="cannot be read") as caught:
        planner = LLMPlanner(model, tokenizer, dtype="float32", cache=path)
    assert len(caught) == 1
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # reported once, not at every answer
        np.testing.assert_array_equal(planner.predict(obs)[0], expected)
        planner.predict(obs)
    assert planner.cache_misses == 2 and planner.cache_hits == 2
    reread = LLMPlanner(model, tokenizer, dtype="float32", cache=path)  # started afresh: readable again
    reread.predict(obs)
    assert reread.cache_hits == 2


def test_callback_logs_cache_counters(tiny: tuple, tmp_path: Path) -> None:
    from stable_baselines3.common.logger import Logger

    from sb3_qmix.common.callbacks import ExpertExplorationCallback

    model, tokenizer = tiny
    planner = LLMPlanner(model, tokenizer, dtype="float32", cache=tmp_path / "c.jsonl")
    planner.predict(rollout_obs(3, n_envs=1))
    callback = ExpertExplorationCallback(planner)
    recorded: dict = {}

    class Recorder(Logger):
        def record(self, key: str, value: object, exclude: object = None) -> None:
            recorded[key] = value

    callback.locals, callback.globals = {}, {}
    callback.model = SimpleNamespace(logger=Recorder(folder=None, output_formats=[]))  # what BaseCallback.logger reads
    callback._on_step()
    assert recorded["expert/cache_misses"] == 1 and recorded["expert/cache_hits"] == 0


# -- adapters record mode, prompt version and chat template ---------------------------------------


@pytest.fixture(scope="module")
def allocation_adapter(tiny: tuple, tmp_path_factory: pytest.TempPathFactory) -> Path:
    pytest.importorskip("peft")
    from sb3_qmix.finetune import collect_expert_dataset, finetune_planner

    model, tokenizer = tiny
    root = tmp_path_factory.mktemp("alloc")
    data = collect_expert_dataset("simple_spread_v3", n_samples=12, path=root / "d.jsonl", mode="allocate",
                                  env_kwargs={"N": 3}, progress=False)  # fmt: skip
    finetune_planner(data, copy.deepcopy(model), root / "lora", tokenizer=tokenizer, max_steps=2, batch_size=4,
                     eval_fraction=0.0, chat_template="plain", progress=False)  # fmt: skip
    return root / "lora"


def test_facts_prompt_trains_and_plans_with_the_prompt_of_its_records(tiny: tuple, tmp_path: Path) -> None:
    """Records of AllocationPrompt(facts=True) fine-tune, with prompt=None, an ap3 adapter that plans with that prompt."""
    pytest.importorskip("peft")
    from sb3_qmix.finetune import collect_expert_dataset, finetune_planner

    model, tokenizer = tiny
    data = collect_expert_dataset("simple_spread_v3", n_samples=12, path=tmp_path / "d.jsonl", mode="allocate",
                                  prompt=AllocationPrompt(facts=True), env_kwargs={"N": 3}, progress=False)  # fmt: skip
    finetune_planner(data, copy.deepcopy(model), tmp_path / "lora", tokenizer=tokenizer, max_steps=1, batch_size=4,
                     eval_fraction=0.0, chat_template="plain", progress=False)  # fmt: skip
    record = json.loads((tmp_path / "lora" / PLANNER_CONFIG_FILE).read_text())
    assert record["prompt_format"] == "ap3" and record["prompt"]["facts"] is True
    planner = LLMPlanner(copy.deepcopy(model), tokenizer, adapter=tmp_path / "lora", dtype="float32")
    assert planner.prompt.facts and planner.prompt.version == "ap3"
    planner.predict(rollout_obs(3, n_envs=1))
    with pytest.raises(ValueError, match="prompt format 'ap3'"):
        LLMPlanner(copy.deepcopy(model), tokenizer, adapter=tmp_path / "lora", prompt=AllocationPrompt())


def test_facts_prompt_is_another_cache_key(tiny: tuple, tmp_path: Path) -> None:
    model, tokenizer = tiny
    path, obs = tmp_path / "answers.jsonl", rollout_obs(3, n_envs=2)
    LLMPlanner(model, tokenizer, mode="allocate", dtype="float32", cache=path).predict(obs)
    facts = LLMPlanner(model, tokenizer, prompt=AllocationPrompt(facts=True), dtype="float32", cache=path)
    facts.predict(obs)
    assert facts.cache_hits == 0 and facts.cache_misses == 2


def test_allocation_dataset_holds_the_optimal_allocation(tmp_path: Path) -> None:
    from sb3_qmix.finetune import collect_expert_dataset, read_dataset
    from sb3_qmix.planners.greedy import hungarian_assignment

    data = collect_expert_dataset("simple_spread_v3", n_samples=8, path=tmp_path / "d.jsonl", mode="allocate",
                                  env_kwargs={"N": 3}, progress=False)  # fmt: skip
    prompt, task = AllocationPrompt(), AStarPlanner().task
    for record in read_dataset(data):
        view = task.parse(np.asarray(record["obs"])[None])
        assert record["allocation"] == hungarian_assignment(view.agent_pos, view.landmark_pos)[0].tolist()
        assert prompt.parse_answer(record["answer"], 3, 3).tolist() == record["allocation"]
        assert record["prompt"] == prompt.render(view, 0).text and record["mode"] == "allocate"


def test_adapter_records_mode_prompt_and_template(tiny: tuple, allocation_adapter: Path) -> None:
    model, tokenizer = tiny
    record = json.loads((allocation_adapter / PLANNER_CONFIG_FILE).read_text())
    assert record["mode"] == "allocate" and record["prompt_format"] == AllocationPrompt().version == "ap2"
    assert record["chat_template"] == {"before": "", "after": "\n\n"}  # the custom template, saved
    planner = LLMPlanner(copy.deepcopy(model), tokenizer, adapter=allocation_adapter, dtype="float32")
    assert planner.mode == "allocate" and tuple(planner.conversation) == ("", "\n\n")
    planner.predict(rollout_obs(3, n_envs=1))


def test_adapter_under_another_mode_or_prompt_is_refused(tiny: tuple, allocation_adapter: Path) -> None:
    model, tokenizer = tiny
    with pytest.raises(ValueError, match="fine-tuned for mode='allocate', not mode='actions'"):
        LLMPlanner(copy.deepcopy(model), tokenizer, adapter=allocation_adapter, mode="actions")

    other = AllocationPrompt()
    other.version = "ap-other"  # a prompt of another format version
    with pytest.raises(ValueError, match="prompt format 'ap2'"):
        LLMPlanner(copy.deepcopy(model), tokenizer, adapter=allocation_adapter, prompt=other)
    with pytest.raises(ValueError, match="chat template"):
        LLMPlanner(copy.deepcopy(model), tokenizer, adapter=allocation_adapter, chat_template="gemma")
