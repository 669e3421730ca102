"""benchmarks/allocation_errors.py: the conflict margin and the agreement binned by it."""

from __future__ import annotations

import numpy as np
import pytest
from benchmark_scripts import load_benchmark

from sb3_qmix.finetune import collect_expert_dataset, read_dataset
from sb3_qmix.planners.allocation import AllocationPrompt


@pytest.fixture(scope="module")
def errors():
    return load_benchmark("allocation_errors")


def test_conflict_margin_is_the_gap_between_the_two_largest_stated_detours(errors):
    # agents 1 and 2 share landmark 1; landmark 3 is free: detours 88 - 53 = 35 and 60 - 40 = 20
    costs = np.array([[53, 120, 88], [40, 90, 60], [60, 18, 72]])
    assert errors.conflict_margin(costs) == 15.0
    assert errors.conflict_margin(np.array([[1, 5, 9], [5, 1, 9], [9, 5, 1]])) is None  # no conflict


@pytest.fixture(scope="module")
def records(tmp_path_factory):
    path = tmp_path_factory.mktemp("alloc") / "roll.jsonl"
    return read_dataset(collect_expert_dataset("simple_spread_v3", n_samples=200, path=path, seed=3, mode="allocate",
                                               prompt=AllocationPrompt(facts=True), env_kwargs={"N": 3},
                                               progress=False))  # fmt: skip


def test_bins_cover_every_conflict_and_score_the_rule_and_the_optimum(errors, records):
    quality = load_benchmark("finetune_quality")
    optimal = np.array([r["allocation"] for r in records])
    rule = quality.facts_rule_allocate(quality.allocation_records_obs(records))
    n_conflicts = int(quality.nearest_conflicts(records).sum())
    assert n_conflicts > 10
    for chosen, agreement in ((optimal, 1.0), (rule, None)):
        rows = errors.errors_by_margin(records, chosen)
        assert sum(r["n"] for r in rows) == n_conflicts
        for r in (r for r in rows if r["n"]):
            assert r["agreement"] == (r["facts_rule_agreement"] if agreement is None else agreement)
    rows = errors.errors_by_margin(records, rule)
    assert all(r["same_as_facts_rule"] == 1.0 for r in rows if r["n"])
    # the optimum with agents 1 and 2 swapped is never right: they hold different landmarks in it
    swapped = optimal[:, [1, 0, 2]]
    assert all(r["agreement"] == 0.0 for r in errors.errors_by_margin(records, swapped) if r["n"])
