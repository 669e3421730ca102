"""The LLM path's contract: answer parsing, the answer cache's key and file, backend choice, and allocate's input.

Runs on a tiny random Gemma 3 built in the test (no model file, no network, no llama.cpp).
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("transformers", reason="the LLM extra is not installed (pip install 'sb3_qmix[llm]')")
import torch  # noqa: E402

from sb3_qmix.planners import LLMPlanner, OpenAIPlanner, PlannerError  # noqa: E402
from sb3_qmix.planners.allocation import AllocationPrompt  # noqa: E402
from sb3_qmix.planners.answer_cache import AnswerCache  # noqa: E402
from sb3_qmix.planners.llm import tiny_random_llm  # noqa: E402
from sb3_qmix.planners.prompts import AnswerParseError, PlanningPrompt  # noqa: E402

sys.path.insert(0, str(Path(__file__).parent))
from test_llm_planner import rollout_obs  # noqa: E402

pytestmark = pytest.mark.usefixtures("no_network")

MALFORMED = {
    "empty": "",
    "blank": "  \n ",
    "int64 overflow (JSON)": "[99999999999999999999999, 1, 1]",
    "int64 overflow (lines)": "agent 1: 99999999999999999999999\nagent 2: 1\nagent 3: 1",
    "more than 4300 digits (JSON)": "[" + "1" * 5000 + ", 1, 1]",
    "more than 4300 digits (lines)": "agent 1: " + "1" * 5000 + "\nagent 2: 1\nagent 3: 1",
    "huge agent number": "agent 99999999999999999999999: 1\nagent 2: 1\nagent 3: 1",
    "deep nesting": "[" * 100_000,
    "floats": "[1.5, 2, 3]",
    "booleans": "[true, 1, 2]",
}


@pytest.fixture(scope="module")
def tiny() -> tuple:
    return tiny_random_llm(seed=0)


@pytest.mark.parametrize("prompt", [PlanningPrompt(), AllocationPrompt()], ids=["actions", "allocate"])
@pytest.mark.parametrize("name", sorted(MALFORMED))
def test_every_malformed_answer_is_an_answer_parse_error(prompt: object, name: str) -> None:
    with pytest.raises(AnswerParseError) as caught:
        prompt.parse_answer(MALFORMED[name], 3, 5 if isinstance(prompt, AllocationPrompt) else None)  # type: ignore[attr-defined]
    if name in ("empty", "blank"):
        assert "empty" in str(caught.value) and "JSON" not in str(caught.value)


def test_one_parser_serves_both_modes() -> None:
    from sb3_qmix.planners.prompts import parse_labelled_answer

    texts = ["agent 1: 2\nagent 2: 3\nagent 3: 1", "```json\n[2, 3, 1]\n```", "[2, 3]", "agent 1: 2\nagent 1: 3\nagent 3: 1"]
    for text in texts:
        try:
            shared = parse_labelled_answer(text, 3)
        except AnswerParseError:
            with pytest.raises(AnswerParseError):
                PlanningPrompt().parse_answer(text, 3)
            with pytest.raises(AnswerParseError):
                AllocationPrompt().parse_answer(text, 3, 5)
            continue
        assert PlanningPrompt().parse_answer(text, 3).tolist() == shared
        assert (AllocationPrompt().parse_answer(text, 3, 5) + 1).tolist() == shared


@pytest.mark.parametrize("mode", ["actions", "allocate"])
@pytest.mark.parametrize("name", ["empty", "int64 overflow (JSON)", "more than 4300 digits (JSON)"])
def test_server_counts_and_retries_malformed_answers(monkeypatch: pytest.MonkeyPatch, mode: str, name: str) -> None:
    planner = OpenAIPlanner("http://127.0.0.1:9/v1", mode=mode, max_retries=2, backoff=0.0)
    monkeypatch.setattr(planner, "_post", lambda body: MALFORMED[name])
    with pytest.raises(PlannerError, match="gave up after 3 attempts"):
        planner.predict(rollout_obs(3, n_envs=1))
    assert planner.stats["invalid"] == 3 and planner.stats["retries"] == 2 and planner.stats["failures"] == 1


def test_cache_folder_is_refused_at_construction(tiny: tuple, tmp_path: Path) -> None:
    model, tokenizer = tiny
    with pytest.raises(ValueError, match="is a folder.*Fix: cache="):
        AnswerCache(tmp_path)
    with pytest.raises(ValueError, match="is a folder"):
        LLMPlanner(model, tokenizer, dtype="float32", cache=tmp_path)


def test_unwritable_cache_warns_once_and_planning_goes_on(tiny: tuple, tmp_path: Path) -> None:
    model, tokenizer = tiny
    blocker = tmp_path / "file"
    blocker.write_text("")
    planner = LLMPlanner(model, tokenizer, dtype="float32", cache=blocker / "answers.jsonl")  # its folder is a file
    with pytest.warns(RuntimeWarning, match="cannot be written") as caught:
        for seed in range(3):
            planner.predict(rollout_obs(3, n_envs=1, seed=seed))
    assert len(caught) == 1 and planner.stats["queries"] == 3


def test_two_writers_of_one_new_file_keep_each_others_entries(tmp_path: Path) -> None:
    path = tmp_path / "answers.jsonl"
    first, second = AnswerCache(path), AnswerCache(path)  # both saw no file
    first.put({"a": [1, 2]})
    second.put({"b": [3, 4]})
    first.put({"c": [5, 6]})
    reread = AnswerCache(path)
    assert reread.get("a") == [1, 2] and reread.get("b") == [3, 4] and reread.get("c") == [5, 6]
    assert path.read_text().count("sb3_qmix-answer-cache") == 1


def _answers(planner: LLMPlanner, observations: list) -> list[np.ndarray]:
    return [planner.predict(o)[0] for o in observations]


def test_cache_key_follows_the_base_weights_not_only_the_path(tmp_path: Path) -> None:
    folder, path = tmp_path / "model", tmp_path / "answers.jsonl"
    observations = [rollout_obs(3, n_envs=2, seed=s) for s in range(2)]
    model, tokenizer = tiny_random_llm(seed=0)
    model.save_pretrained(folder)
    tokenizer.save_pretrained(folder)
    first = LLMPlanner(str(folder), dtype="float32", cache=path)
    _answers(first, observations)
    assert first.cache_misses == 4
    other, _ = tiny_random_llm(seed=1)
    other.save_pretrained(folder)  # new weights under the same name
    second = LLMPlanner(str(folder), dtype="float32", cache=path)
    _answers(second, observations)
    assert second.cache_hits == 0 and second.cache_misses == 4


def test_cache_key_follows_dtype_and_adapter_config(tiny: tuple, tmp_path: Path) -> None:
    peft = pytest.importorskip("peft")
    model, tokenizer = tiny_random_llm(seed=0)
    path = tmp_path / "answers.jsonl"
    obs = rollout_obs(3, n_envs=2)
    LLMPlanner(model, tokenizer, dtype="float32", cache=path).predict(obs)
    bf16 = LLMPlanner(tiny_random_llm(seed=0)[0], tokenizer, dtype="bfloat16", cache=path)
    bf16.predict(obs)
    assert bf16.cache_hits == 0
    adapter = tmp_path / "adapter"
    config = peft.LoraConfig(r=2, lora_alpha=4, target_modules=["q_proj", "v_proj"], init_lora_weights=False)
    peft.get_peft_model(tiny_random_llm(seed=0)[0], config).save_pretrained(adapter)
    LLMPlanner(tiny_random_llm(seed=0)[0], tokenizer, adapter=adapter, dtype="float32", cache=path).predict(obs)
    record = json.loads((adapter / "adapter_config.json").read_text())
    record["lora_alpha"] = 64  # the same weights, another scale: other answers
    (adapter / "adapter_config.json").write_text(json.dumps(record))
    rescaled = LLMPlanner(tiny_random_llm(seed=0)[0], tokenizer, adapter=adapter, dtype="float32", cache=path)
    rescaled.predict(obs)
    assert rescaled.cache_hits == 0 and rescaled.cache_misses == 2


def test_reset_cache_retires_answers_of_the_old_weights(tmp_path: Path) -> None:
    model, tokenizer = tiny_random_llm(seed=0)
    observations = [rollout_obs(3, n_envs=2, seed=s) for s in range(4)]
    planner = LLMPlanner(model, tokenizer, dtype="float32", cache=tmp_path / "answers.jsonl")
    stale = _answers(planner, observations)
    with torch.no_grad():  # change the weights in place, as fine-tuning does
        model.load_state_dict(tiny_random_llm(seed=3)[0].state_dict())
    planner.reset_cache()
    fresh = _answers(LLMPlanner(model, tokenizer, dtype="float32"), observations)
    assert any(not np.array_equal(a, b) for a, b in zip(stale, fresh, strict=True)), "the change must matter"
    for a, b in zip(_answers(planner, observations), fresh, strict=True):
        np.testing.assert_array_equal(a, b)


def test_answers_are_not_re_parsed_per_query(tiny: tuple, monkeypatch: pytest.MonkeyPatch) -> None:
    model, tokenizer = tiny
    for mode in ("actions", "allocate"):
        planner = LLMPlanner(model, tokenizer, mode=mode, dtype="float32")

        def no_parse(*args: object, **kwargs: object) -> None:
            raise AssertionError("a constrained answer was decoded and parsed again")

        monkeypatch.setattr(planner.prompt, "parse_answer", no_parse)
        monkeypatch.setattr(planner.prompt, "format_answer", no_parse)
        planner.predict(rollout_obs(3, n_envs=2))
        assert planner.stats["answers"] == 2 and planner.invalid_rate == 0.0


def test_allocate_takes_the_dict_observation(tiny: tuple) -> None:
    model, tokenizer = tiny
    planner = LLMPlanner(model, tokenizer, mode="allocate", dtype="float32")
    obs = rollout_obs(3, n_envs=2)
    np.testing.assert_array_equal(planner.allocate(obs), planner.allocate(obs["obs"]))
    single = {k: v[0] for k, v in obs.items()}
    np.testing.assert_array_equal(planner.allocate(single), planner.allocate(obs["obs"][:1]))
    with pytest.raises(TypeError, match="'obs' entry"):
        planner.allocate({"action_mask": obs["action_mask"]})


def test_server_allocate_takes_the_dict_observation(monkeypatch: pytest.MonkeyPatch) -> None:
    planner = OpenAIPlanner("http://127.0.0.1:9/v1", mode="allocate")
    monkeypatch.setattr(planner, "_post", lambda body: "agent 1: 2\nagent 2: 3\nagent 3: 1")
    assert planner.allocate(rollout_obs(3, n_envs=1)).tolist() == [[1, 2, 0]]


def test_backend_choice_and_its_errors(tiny: tuple, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    model, tokenizer = tiny
    assert LLMPlanner(model, tokenizer, dtype="float32", backend="auto").backend == "torch"  # a ready model
    with pytest.raises(ValueError, match="backend must be one of"):
        LLMPlanner(model, tokenizer, backend="onnx")
    with pytest.raises(ValueError, match="runs GGUF files.*backend='torch'"):
        LLMPlanner(model, tokenizer, backend="llama.cpp")
    fake = tmp_path / "model.gguf"
    fake.write_bytes(b"GGUF")
    monkeypatch.setitem(sys.modules, "llama_cpp", None)  # as if not installed
    with pytest.raises(ImportError, match=r"sb3_qmix\[llamacpp\].*10 minutes"):
        LLMPlanner(str(fake), backend="llama.cpp", device="cpu")
    with pytest.raises(ValueError, match="load_in_8bit"):
        LLMPlanner(str(fake), backend="llama.cpp", load_in_8bit=True)
