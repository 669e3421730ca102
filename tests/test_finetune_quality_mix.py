"""benchmarks/finetune_quality.py: the allocation training mixes, the episode-start records, the wall-clock guard."""

from __future__ import annotations

import argparse

import numpy as np
import pytest
from benchmark_scripts import load_benchmark

from sb3_qmix.finetune import collect_expert_dataset, read_dataset
from sb3_qmix.planners.allocation import AllocationPrompt


@pytest.fixture(scope="module")
def quality():
    return load_benchmark("finetune_quality")


def test_interleave_keeps_each_order_and_the_share_in_every_prefix(quality):
    first, rest = [("a", k) for k in range(30)], [("b", k) for k in range(100)]
    out = quality.interleave(first, rest, 0.4)
    assert sorted(out) == sorted(first + rest)
    assert [x for x in out if x[0] == "a"] == first and [x for x in out if x[0] == "b"] == rest
    for n in range(1, 76):  # while ``first`` lasts, every prefix holds about 40% of it
        assert abs(sum(x[0] == "a" for x in out[:n]) - 0.4 * n) <= 1
    assert out[75:] == rest[45:]  # then the rest, in order


def test_start_records_are_episode_resets_with_more_conflicts_than_rollouts(quality, tmp_path):
    args = argparse.Namespace(n_agents=3)
    prompt = AllocationPrompt(facts=True)
    starts = quality.collect_start_records(args, tmp_path / "starts.jsonl", prompt, 120, seed=5)
    rollouts = read_dataset(collect_expert_dataset("simple_spread_v3", n_samples=120, path=tmp_path / "roll.jsonl",
                                                   seed=5, mode="allocate", prompt=prompt, env_kwargs={"N": 3},
                                                   progress=False))  # fmt: skip
    start_obs, roll_obs = (quality.allocation_records_obs(r) for r in (starts, rollouts))
    assert len(starts) == 120 and start_obs.shape == roll_obs.shape
    assert np.all(start_obs[:, :, :2] == 0)  # every agent at rest: a reset state, never a moved one
    assert np.mean(np.any(roll_obs[:, :, :2] != 0, axis=(1, 2))) > 0.9
    assert len({tuple(o.ravel().round(4)) for o in start_obs}) == 120  # each a fresh reset
    assert quality.nearest_conflicts(starts).mean() > quality.nearest_conflicts(rollouts).mean() + 0.3
    assert quality.collect_start_records(args, tmp_path / "none.jsonl", prompt, 0, seed=5) == []


def test_conflict_share_prefix_and_start_mix(quality, tmp_path):
    prompt = AllocationPrompt()
    records = read_dataset(collect_expert_dataset("simple_spread_v3", n_samples=300, path=tmp_path / "pool.jsonl",
                                                  seed=1, mode="allocate", prompt=prompt, env_kwargs={"N": 3},
                                                  progress=False))  # fmt: skip
    conflicts = quality.nearest_conflicts(records)
    assert 0.1 < conflicts.mean() < 0.5  # the rollout pool: mostly easy states
    ordered = quality.with_conflict_share(records, 0.75, seed=0)
    n_hard = int(conflicts.sum())
    prefix = int(n_hard / 0.75)
    assert abs(quality.nearest_conflicts(ordered[:prefix]).mean() - 0.75) < 0.02
    starts = [dict(r, start=True) for r in records[:40]]
    mixed = quality.interleave(starts, ordered, 0.4)[:100]
    assert sum("start" in r for r in mixed) == 40
    rollout_part = [r for r in mixed if "start" not in r]
    assert rollout_part == ordered[:60]  # the rollout part keeps its conflict-share order


def test_extra_distance_is_zero_for_the_optimum_and_the_cost_of_a_swap(quality, tmp_path):
    args = argparse.Namespace(n_agents=3)
    records = quality.collect_start_records(args, tmp_path / "starts.jsonl", AllocationPrompt(), 20, seed=2)
    optimal = np.array([r["allocation"] for r in records])
    assert np.allclose(quality.extra_distance(records, optimal), 0.0)
    swapped = optimal[:, [1, 0, 2]]  # agents 1 and 2 exchange landmarks
    extra = quality.extra_distance(records, swapped)
    obs = quality.allocation_records_obs(records)
    # simple_spread's own observation: landmark k relative to the agent at obs[4 + 2k : 6 + 2k]
    rel = obs[:, :, 4:10].reshape(len(records), 3, 3, 2)
    dist = np.linalg.norm(rel, axis=-1)
    env, agent = np.arange(len(records))[:, None], np.arange(3)[None, :]
    expected = dist[env, agent, swapped].sum(axis=1) - dist[env, agent, optimal].sum(axis=1)
    assert np.allclose(extra, expected, atol=1e-5) and np.all(extra >= -1e-6) and np.any(extra > 0.01)


def test_agreement_reports_how_often_the_allocator_is_the_facts_rule(quality, tmp_path):
    args = argparse.Namespace(n_agents=3)
    records = quality.collect_start_records(args, tmp_path / "starts.jsonl", AllocationPrompt(), 40, seed=4)
    rule = quality.allocation_references(seed=0)["rule on the conflict facts (facts prompt)"]
    assert quality.allocation_agreement(rule, records)["state_same_as_facts_rule"] == 1.0
    optimal = np.array([r["allocation"] for r in records])
    ruled = quality.facts_rule_allocations(records)
    assert 0 < (ruled != optimal).any(axis=1).sum() < len(records)  # starts: the rule is sometimes wrong
    row = quality.allocation_agreement(lambda obs: optimal[: len(obs)], records, batch=len(records))
    assert row["same_as_facts_rule"] == (ruled == optimal).mean() < 1.0
    assert row["state_same_as_facts_rule"] == (ruled == optimal).all(axis=1).mean()


def test_wall_clock_limit_stops_training_and_says_at_which_step(quality):
    """``--max-minutes`` guards both modes' fine-tunes: past the limit the trainer is told to stop and
    the step is recorded; within it, nothing happens; without it, no guard."""
    import transformers

    for minutes, stops in ((0.0, True), (60.0, False)):
        record: dict = {}
        (guard,) = quality.wall_clock_limit(minutes, record)
        control, state = transformers.TrainerControl(), transformers.TrainerState(global_step=7)
        guard.on_train_begin(None, state, control)
        guard.on_step_end(None, state, control)
        assert control.should_training_stop is stops
        assert record == ({"stopped_by_wall_clock_at_step": 7} if stops else {})
    assert quality.wall_clock_limit(None, {}) == []  # no --max-minutes in allocate mode: no guard


def test_max_minutes_defaults_to_the_actions_budget_only(quality, monkeypatch):
    """Actions mode keeps its 30-minute budget by default; allocation runs are not cut unless asked."""
    for argv, minutes in ((["--mode", "actions"], 29.0), (["--mode", "allocate"], None),
                          (["--mode", "allocate", "--max-minutes", "5"], 5.0)):  # fmt: skip
        monkeypatch.setattr("sys.argv", ["finetune_quality.py", *argv, "--dtype", "float32"])
        assert quality.parse_args().max_minutes == minutes
