"""AllocationPrompt(facts=True) (format ap3): the conflict facts are right on hand-made states,
rows without a conflict read as in the shipped ap2 prompt, and the prompt never states the answer.
No language model needed."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pytest

from sb3_qmix.planners.allocation import AllocationPrompt
from sb3_qmix.planners.greedy import hungarian_assignment
from sb3_qmix.planners.llm import default_prompt
from sb3_qmix.planners.tasks import WorldView

pytestmark = pytest.mark.usefixtures("no_network")

#: landmarks 1 (0,0), 2 (1,0), 3 (0,1)
LANDMARKS = [[0.0, 0.0], [1.0, 0.0], [0.0, 1.0]]


def world(agents: list[list[float]], landmarks: list[list[float]] = LANDMARKS) -> WorldView:
    """A one-environment world view of agents at rest."""
    pos = np.asarray([agents], dtype=np.float64)
    return WorldView(pos, np.zeros_like(pos), np.asarray([landmarks], dtype=np.float64))


# agents 1 and 2 both have landmark 1 nearest; landmark 3 is nobody's nearest. In A, agent 1's
# detour to 3 is the dearer one (+90 against +74), so agent 1 keeps 1; in B the numbers swap.
STATE_A = [[0.1, 0.0], [-0.3, 0.0], [1.0, 0.2]]
STATE_B = [[0.3, 0.0], [-0.1, 0.0], [1.0, 0.2]]


def test_conflict_rows_state_sharers_and_detours() -> None:
    text = AllocationPrompt(facts=True).describe(world(STATE_A), 0)
    assert text.splitlines() == [
        "1: 1=10 2=90 3=100; shares 1 with agent 2; to 3: agent 1 +90, agent 2 +74",
        "2: 1=30 3=104 2=130; shares 1 with agent 1; to 3: agent 2 +74, agent 1 +90",
        "3: 2=20 1=102 3=128",
    ]


def test_rows_without_conflict_and_the_default_prompt_are_unchanged() -> None:
    view = world([[0.1, 0.0], [0.9, 0.1], [0.0, 0.8]])  # every agent has its own nearest landmark
    assert AllocationPrompt(facts=True).describe(view, 0) == AllocationPrompt().describe(view, 0)
    conflict = world(STATE_A)
    assert (
        AllocationPrompt(facts=True).describe(conflict, 0).splitlines()[2]
        == AllocationPrompt().describe(conflict, 0).splitlines()[2]
    )
    shipped = AllocationPrompt()
    assert shipped.version == "ap2" and not shipped.facts and "shares" not in shipped.describe(conflict, 0)
    assert "nearest for other agents" not in shipped.instructions(3, 3)


def test_conflict_facts_of_three_sharers_and_of_too_few_landmarks() -> None:
    everyone = AllocationPrompt.conflict_facts(np.array([[10, 50, 60], [20, 40, 90], [30, 80, 35]]))
    assert everyone[0] == {"nearest": 0, "shared_with": [1, 2], "detour_to": 1, "extra": {0: 40, 1: 20, 2: 50}}
    assert everyone[2] == {"nearest": 0, "shared_with": [0, 1], "detour_to": 2, "extra": {2: 5, 0: 50, 1: 70}}
    crowded = AllocationPrompt.conflict_facts(np.array([[1, 5], [2, 6], [9, 3]]))  # 3 agents, 2 landmarks
    assert crowded[0] == {"nearest": 0, "shared_with": [1], "detour_to": None, "extra": {}} and crowded[2] is None
    view = world([[0.0, 0.1], [0.0, -0.2], [1.0, 0.1]], LANDMARKS[:2])
    assert AllocationPrompt(facts=True).describe(view, 0).splitlines()[0] == "1: 1=10 2=100; shares 1 with agent 2"
    assert "agents 2 3" in AllocationPrompt(facts=True).describe(world([[0.0, 0.1], [0.0, -0.2], [0.1, 0.0]]), 0)


def test_the_answer_is_never_in_the_prompt() -> None:
    prompt = AllocationPrompt(facts=True)
    texts, answers = [], []
    for state in (STATE_A, STATE_B):
        view = world(state)
        texts.append(prompt.render(view, 0).text)
        answers.append(hungarian_assignment(view.agent_pos, view.landmark_pos)[0])
    assert answers[0].tolist() == [0, 2, 1] and answers[1].tolist() == [2, 0, 1]  # the conflict goes either way
    # with the numbers masked the two prompts are the same text: only the distances carry the answer
    assert re.sub(r"\d+", "#", texts[0]) == re.sub(r"\d+", "#", texts[1])
    for text, answer in zip(texts, answers, strict=True):
        state = text.split("\n", 1)[1]
        assert prompt.format_answer(answer) not in text
        assert re.search(r"agent \d+:", state) is None  # no answer lines
        assert not re.search(r"keeps|yield|takes|assign|should", state)  # no verdict on the conflict


def test_version_config_and_round_trip_through_an_adapter_record() -> None:
    facts = AllocationPrompt(facts=True)
    assert facts.version == "ap3" and facts.config() == {"scale": 100.0, "ranked": True, "facts": True}
    rebuilt = default_prompt("allocate", facts.config())
    assert rebuilt.version == "ap3" and rebuilt.describe(world(STATE_A), 0) == facts.describe(world(STATE_A), 0)
    assert default_prompt("allocate", {"scale": 100.0, "ranked": True}).version == "ap2"  # adapters from before
    with pytest.raises(ValueError, match="ranked=True"):
        AllocationPrompt(ranked=False, facts=True)


def test_dataset_records_carry_the_prompt_they_were_written_with(tmp_path: Path) -> None:
    from sb3_qmix.finetune import collect_expert_dataset, read_dataset
    from sb3_qmix.finetune.lora import _records_prompt_config
    from sb3_qmix.planners import AStarPlanner

    prompt = AllocationPrompt(facts=True)
    path = collect_expert_dataset("simple_spread_v3", n_samples=40, path=tmp_path / "d.jsonl", mode="allocate",
                                  prompt=prompt, env_kwargs={"N": 3}, progress=False)  # fmt: skip
    records, task = read_dataset(path), AStarPlanner().task
    for record in records:
        assert record["format"] == "ap3" and record["prompt_config"] == prompt.config()
        assert record["prompt"] == prompt.render(task.parse(np.asarray(record["obs"])[None]), 0).text
    assert any("shares" in r["prompt"] for r in records)  # the rollouts hold conflict states
    assert _records_prompt_config("allocate", records) == prompt.config()  # what finetune_planner rebuilds
    mixed = records[:2] + [dict(records[0], prompt_config=AllocationPrompt().config())]
    with pytest.raises(ValueError, match="different prompt settings"):
        _records_prompt_config("allocate", mixed)
