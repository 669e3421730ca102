"""How well a LoRA-fine-tuned LLM planner imitates A* on simple_spread, and what that is worth in the env.

Steps (all on CPU, the default model Gemma 3 270M from PyPI, converted into the cache on first use):

1. collect ``--n-samples`` A* records (``collect_expert_dataset``, seed ``--seed``) for training and
   ``--n-heldout`` records from other seeds for evaluation; both with the same exploration
   (allocation mode: ``--start-share`` adds episode starts to the training set and
   ``--n-heldout-starts`` a held-out set of them, the states an allocator asked once per episode sees);
2. per-agent agreement with A* on the held-out states of the base model (shipped prompt, and the
   fine-tuning prompt if it differs), and of non-LLM references: random, the Hungarian policy,
   and A* itself run on the state rounded to the prompt's resolution (what the prompt tells the
   model: an estimate of how learnable the labels are from the prompt);
3. fine-tune (``finetune_planner``), timed; a wall-clock guard (``--max-minutes``) stops training;
4. the same agreement for the fine-tuned planner (``LLMPlanner(adapter=...)``, as shipped: prefix
   cache, dtype auto), and team return over ``--episodes`` episodes of the real env driven by
   random, A*, the Hungarian policy, the base and the fine-tuned planner.

Agreement is measured the way the planner acts: argmax over the available action tokens.
Team return is the sum over agents of the per-agent rewards over a 25-step episode.

Usage (the figures in the docs)::

    nice -n 5 python benchmarks/finetune_quality.py --threads 1 --output-dir runs/finetune

Writes ``summary.json`` and ``summary.md`` into ``--output-dir`` (the adapter into
``OUTPUT_DIR/gemma-lora``) and, with ``--results``, a copy of the JSON there.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from common import team_returns  # noqa: E402

#: seeds of the allocation mode's episode-start records: training ones at START_SEED + --seed, held-out ones at
#: START_SEED - 1 (apart from the rollout seeds --seed and --heldout-seed and the team-return episodes)
START_SEED = 3_000_000


def load_avg() -> list[float]:
    """:return: the 1, 5 and 15 minute load averages"""
    return [round(x, 2) for x in os.getloadavg()] if hasattr(os, "getloadavg") else []


def start_run(args: argparse.Namespace) -> tuple[Path, dict[str, Any]]:
    """Set the torch threads, make the output folder and start the summary (command, machine, load); print its head.

    :return: the output folder and the summary (its ``command`` is the command line)
    """
    import torch

    torch.set_num_threads(args.threads)
    out = Path(args.output_dir)
    out.mkdir(parents=True, exist_ok=True)
    command = "python benchmarks/finetune_quality.py " + " ".join(sys.argv[1:])
    summary: dict[str, Any] = {
        "command": command,
        "machine": f"{platform.processor() or platform.machine()}, {os.cpu_count()} cores, torch threads {args.threads}, "
        f"CPU capability {torch.backends.cpu.get_cpu_capability()}",
        "settings": vars(args),
        "load_before": load_avg(),
        "cpu_capability": torch.backends.cpu.get_cpu_capability(),
    }
    print(f"# {command}\n# {summary['machine']}; load average {summary['load_before']}", flush=True)
    return out, summary


def wall_clock_limit(minutes: float | None, record: dict[str, Any]) -> list[Any]:
    """:return: the trainer callbacks for ``--max-minutes``: one that stops training once ``minutes``
    have passed, noting the step in ``record["stopped_by_wall_clock_at_step"]`` (a run stopped early
    says so); none for ``None``."""
    if minutes is None:
        return []
    import transformers

    class WallClockLimit(transformers.TrainerCallback):  # type: ignore[misc]
        def on_train_begin(self, *a: Any, **k: Any) -> None:
            self.start = time.perf_counter()

        def on_step_end(self, args_: Any, state: Any, control: Any, **k: Any) -> Any:
            if time.perf_counter() - self.start > 60 * minutes:
                control.should_training_stop = True
                record["stopped_by_wall_clock_at_step"] = int(state.global_step)
            return control

    return [WallClockLimit()]


def batched(records: list[dict[str, Any]], size: int) -> Any:
    """Observation Dicts of ``size`` records at a time, with the records' expert actions."""
    for start in range(0, len(records), size):
        chunk = records[start : start + size]
        yield (
            {
                "obs": np.array([r["obs"] for r in chunk], dtype=np.float32),
                "action_mask": np.array([r["action_mask"] for r in chunk], dtype=np.int8),
            },
            np.array([r["actions"] for r in chunk]),
        )


def agreement(predict: Any, records: list[dict[str, Any]], batch: int = 25) -> dict[str, Any]:
    """Per-agent agreement of ``predict(obs_dict) -> actions`` with the records' A* actions.

    :return: agreement, agreement per action label, the confusion matrix and the time taken
    """
    hits, chosen_all, expert_all = 0, [], []
    start = time.perf_counter()
    for obs, expert in batched(records, batch):
        chosen = np.asarray(predict(obs))
        hits += int((chosen == expert).sum())
        chosen_all.append(chosen.ravel())
        expert_all.append(expert.ravel())
    chosen, expert = np.concatenate(chosen_all), np.concatenate(expert_all)
    confusion = np.zeros((5, 5), dtype=int)
    np.add.at(confusion, (expert, chosen), 1)
    return {
        "agreement": hits / expert.size,
        "n_decisions": int(expert.size),
        "chosen_distribution": (np.bincount(chosen, minlength=5) / chosen.size).round(3).tolist(),
        "confusion_expert_by_chosen": confusion.tolist(),
        "seconds": round(time.perf_counter() - start, 1),
    }


def rounded_astar(scale: float) -> Any:
    """A* that sees only what a prompt of resolution ``1 / scale`` says about the world."""
    from sb3_qmix.planners import AStarPlanner
    from sb3_qmix.planners.tasks import WorldView

    planner = AStarPlanner()
    parse = planner.task.parse

    def rounded(obs: np.ndarray) -> WorldView:
        view = parse(obs)
        r = lambda x: np.rint(np.asarray(x) * scale) / scale  # noqa: E731
        return WorldView(r(view.agent_pos), r(view.agent_vel), r(view.landmark_pos))

    planner.task = _TaskWithParse(planner.task, rounded)
    return planner


def prompt_features(records: list[dict[str, Any]], scale: float) -> np.ndarray:
    """Per-agent inputs of the MLP reference: the prompt's numbers (rounded as the prompt writes them).

    For agent ``i``: its own line (position, velocity, landmarks and agents relative to it), then
    every agent's line, then a one-hot of ``i``; shape (n_records * n_agents, features).
    """
    from sb3_qmix.planners.tasks import get_task

    view = get_task("simple_spread").parse(np.array([r["obs"] for r in records], dtype=np.float64))
    r = lambda x: np.rint(x * scale) / scale  # noqa: E731
    pos, vel, lm = view.agent_pos, view.agent_vel, view.landmark_pos
    n = pos.shape[1]
    lines = []
    for i in range(n):
        parts = [r(pos[:, i]), r(vel[:, i])] + [r(lm[:, k] - pos[:, i]) for k in range(lm.shape[1])]
        lines.append(np.concatenate(parts + [r(pos[:, j] - pos[:, i]) for j in range(n) if j != i], -1))
    own = np.stack(lines, 1)  # (E, N, F)
    every = np.repeat(own.reshape(len(records), 1, -1), n, axis=1)
    onehot = np.broadcast_to(np.eye(n), (len(records), n, n))
    return np.concatenate([own, every, onehot], -1).reshape(len(records) * n, -1).astype(np.float32)


def mlp_reference(train: list[dict[str, Any]], heldout: list[dict[str, Any]], scale: float, seed: int) -> dict[str, Any]:
    """A non-LLM learner on the same records: a 2x256 MLP on the prompt's numbers (Adam, 60 epochs)."""
    import torch

    torch.manual_seed(seed)
    x, y = torch.tensor(prompt_features(train, scale)), torch.tensor(np.array([r["actions"] for r in train]).ravel())
    xt, yt = torch.tensor(prompt_features(heldout, scale)), np.array([r["actions"] for r in heldout]).ravel()
    mean, std = x.mean(0), x.std(0) + 1e-6
    net = torch.nn.Sequential(torch.nn.Linear(x.shape[1], 256), torch.nn.ReLU(), torch.nn.Linear(256, 256),
                              torch.nn.ReLU(), torch.nn.Linear(256, 5))  # fmt: skip
    opt = torch.optim.Adam(net.parameters(), 1e-3, weight_decay=1e-4)
    start = time.perf_counter()
    for _ in range(60):
        for idx in torch.randperm(len(x)).split(128):
            loss = torch.nn.functional.cross_entropy(net((x[idx] - mean) / std), y[idx])
            opt.zero_grad()
            loss.backward()
            opt.step()
    with torch.no_grad():
        chosen = net((xt - mean) / std).argmax(-1).numpy()
    return {"agreement": float((chosen == yt).mean()), "n_decisions": int(yt.size),
            "seconds": round(time.perf_counter() - start, 1)}  # fmt: skip


class _TaskWithParse:
    """A task adapter whose ``parse`` is replaced (everything else delegated)."""

    def __init__(self, task: Any, parse: Any) -> None:
        self._task, self.parse = task, parse

    def __getattr__(self, name: str) -> Any:
        return getattr(self._task, name)


def allocation_records_obs(records: list[dict[str, Any]]) -> np.ndarray:
    """:return: the records' observations, shape (n_records, n_agents, obs_dim)"""
    return np.array([r["obs"] for r in records], dtype=np.float32)


def allocations(allocate: Any, records: list[dict[str, Any]], batch: int = 25) -> np.ndarray:
    """:return: ``allocate(obs) -> (n, n_agents)`` on the records' states, ``batch`` at a time, shape (n_records, n_agents)"""
    obs = allocation_records_obs(records)
    return np.concatenate([np.asarray(allocate(obs[begin : begin + batch])) for begin in range(0, len(obs), batch)])


def allocation_agreement(allocate: Any, records: list[dict[str, Any]], batch: int = 25) -> dict[str, Any]:
    """Agreement of ``allocate(obs) -> (n, n_agents)`` with the records' optimal (Hungarian) allocations.

    :return: per-agent agreement, per-state agreement (the whole allocation right), the latter
        split into conflict states (:func:`nearest_conflicts`) and the others, the mean extra
        distance of the chosen allocation over the optimal one (what a wrong answer costs), how
        often it is the facts rule's (:func:`facts_rule`; per agent and per state), and the time taken
    """
    start = time.perf_counter()
    chosen = allocations(allocate, records, batch)
    optimal = np.array([r["allocation"] for r in records])
    right, conflict = (chosen == optimal).all(axis=1), nearest_conflicts(records)
    as_rule = chosen == facts_rule_allocations(records)
    return {
        "agreement": float((chosen == optimal).mean()),
        "extra_distance": float(extra_distance(records, chosen).mean()),
        "same_as_facts_rule": float(as_rule.mean()),
        "state_same_as_facts_rule": float(as_rule.all(axis=1).mean()),
        "state_agreement": float(right.mean()),
        "state_agreement_on_conflicts": float(right[conflict].mean()) if conflict.any() else None,
        "state_agreement_elsewhere": float(right[~conflict].mean()) if (~conflict).any() else None,
        "n_states": len(records),
        "valid": float(np.mean([len(set(row)) == len(row) for row in chosen.tolist()])),
        "seconds": round(time.perf_counter() - start, 1),
    }


def extra_distance(records: list[dict[str, Any]], chosen: np.ndarray) -> np.ndarray:
    """Summed agent-to-landmark distance of each chosen allocation minus that of the record's optimal one.

    True distances of the state (env units; the prompt shows hundredths of them). 0 where the
    allocation is optimal or as cheap.

    :param chosen: landmark index of each agent, shape (n_records, n_agents)
    :return: shape (n_records,)
    """
    from sb3_qmix.planners.tasks import get_task

    view = get_task("simple_spread").parse(allocation_records_obs(records))
    dist = np.linalg.norm(view.agent_pos[:, :, None, :] - view.landmark_pos[:, None, :, :], axis=-1)  # (R, N, L)

    def total(allocation: np.ndarray) -> np.ndarray:
        return np.take_along_axis(dist, allocation[..., None], axis=2)[..., 0].sum(axis=1)

    return total(np.asarray(chosen)) - total(np.array([r["allocation"] for r in records]))


def nearest_conflicts(records: list[dict[str, Any]]) -> np.ndarray:
    """Which records are conflict states: two agents' nearest landmarks coincide.

    Elsewhere every agent's nearest landmark is the optimal allocation, which a ranked prompt
    states outright; the conflicts are what the model must learn to resolve.

    :return: bool, shape (n_records,)
    """
    from sb3_qmix.planners.allocation import AllocationPrompt
    from sb3_qmix.planners.tasks import get_task

    view, prompt = get_task("simple_spread").parse(allocation_records_obs(records)), AllocationPrompt()
    nearest = np.stack([prompt.costs(view, e).argmin(-1) for e in range(view.n_envs)])
    return np.array([len(set(row)) < len(row) for row in nearest.tolist()])


def with_conflict_share(records: list[dict[str, Any]], share: float, seed: int) -> list[dict[str, Any]]:
    """The records shuffled so that every prefix holds about ``share`` conflict states, while they last."""
    conflict = nearest_conflicts(records)
    rng = np.random.default_rng(seed)
    hard = [records[i] for i in rng.permutation(np.flatnonzero(conflict))]
    easy = [records[i] for i in rng.permutation(np.flatnonzero(~conflict))]
    return interleave(hard[::-1], easy[::-1], share)  # reversed: the order of the earlier sessions' runs


def interleave(first: list[dict[str, Any]], rest: list[dict[str, Any]], share: float) -> list[dict[str, Any]]:
    """``first`` and ``rest`` merged, each in its own order, so that every prefix holds about ``share`` of
    ``first`` while it lasts."""
    out: list[dict[str, Any]] = []
    i = j = 0
    while i < len(first) or j < len(rest):
        if i < len(first) and (j == len(rest) or i < share * (len(out) + 1)):
            out.append(first[i])
            i += 1
        else:
            out.append(rest[j])
            j += 1
    return out


def stated_costs(obs: np.ndarray) -> np.ndarray:
    """:return: the agent-to-landmark distances the allocation prompt states (hundredths), shape (n, agents, landmarks)"""
    from sb3_qmix.planners.allocation import AllocationPrompt
    from sb3_qmix.planners.tasks import get_task

    view, prompt = get_task("simple_spread").parse(obs), AllocationPrompt()
    return np.stack([prompt.costs(view, e) for e in range(view.n_envs)]).astype(np.float64)


def facts_rule_allocate(obs: np.ndarray) -> np.ndarray:
    """The facts rule as an allocator: :func:`facts_rule` on each state's stated distances, shape (n, n_agents)."""
    return np.stack([facts_rule(c) for c in stated_costs(obs)])


def facts_rule_allocations(records: list[dict[str, Any]]) -> np.ndarray:
    """:return: :func:`facts_rule_allocate` on the records' states, shape (n_records, n_agents)"""
    return facts_rule_allocate(allocation_records_obs(records))


def facts_rule(costs: np.ndarray) -> np.ndarray:
    """The allocation a rule reads off ``AllocationPrompt(facts=True)``'s conflict facts alone.

    Agents without a conflict keep their nearest landmark; in each conflict the sharer with the
    largest stated detour keeps it, and the others, in that order, take their nearest free
    landmark. What the facts make a comparison of two numbers: how far a model could get by
    reading them, not a bound on it.

    :param costs: the stated distances, shape (n_agents, n_landmarks)
    :return: landmark index of each agent
    """
    from sb3_qmix.planners.allocation import AllocationPrompt

    facts = AllocationPrompt.conflict_facts(costs)
    # the larger the detour an agent would pay, the earlier it chooses; no conflict: first
    priority = [np.inf if f is None else f["extra"].get(i, 0) for i, f in enumerate(facts)]
    out, free = np.empty(len(costs), dtype=np.int64), set(range(costs.shape[1]))
    for i in np.argsort(-np.asarray(priority, dtype=np.float64), kind="stable"):
        out[i] = min(free, key=lambda k: (costs[i, k], k)) if free else int(np.argmin(costs[i]))
        free.discard(int(out[i]))
    return out


def allocation_references(seed: int) -> dict[str, Any]:
    """Non-LLM allocators on the same states: random, nearest landmark in agent order, the facts rule, Hungarian."""
    from scipy.optimize import linear_sum_assignment

    from sb3_qmix.planners.allocation import decode_allocation

    rng = np.random.default_rng(seed)

    def rounded_hungarian(obs: np.ndarray) -> np.ndarray:
        return np.stack([linear_sum_assignment(c)[1] for c in stated_costs(obs)])

    return {
        "random allocation": lambda obs: np.stack([rng.permutation(obs.shape[1]) for _ in range(len(obs))]),
        "nearest free landmark, agents in order": lambda obs: decode_allocation(-stated_costs(obs), "sequential"),
        "rule on the conflict facts (facts prompt)": facts_rule_allocate,
        "Hungarian on the prompt's numbers (hundredths)": rounded_hungarian,
    }


def allocation_main(args: argparse.Namespace) -> None:
    """Allocation mode: agreement with the optimal allocation against training samples, fine-tune time, team return."""
    from sb3_qmix.planners import AStarPlanner
    from sb3_qmix.planners.allocation import AllocationPrompt

    out, summary = start_run(args)
    sweep = sorted(int(n) for n in args.sweep.split(",") if n.strip())  # empty: the base model and references only
    # one prompt for the records, the fine-tune and (through the adapter's record) the tuned planner
    prompt = AllocationPrompt(facts=args.alloc_prompt == "facts")
    summary["prompt_format"] = prompt.version
    train, heldout = collect_allocation_records(args, out, prompt, sweep, summary)
    for name, fn in allocation_references(args.seed).items():
        measure_agreement(summary, name, fn, heldout)
    if args.references_only:  # no model, no team return
        save_summary(args, out, summary)
        return
    summary["team_return"] = {}
    drive_allocation(args, out, summary, "A*", AStarPlanner())
    if not args.skip_base:
        measure_base_allocation(args, out, prompt, heldout, summary)
    summary["finetunes"] = []
    for n in sweep:
        allocation_sweep_point(args, out, prompt, train, heldout, summary, n)
    summary["load_after"] = load_avg()
    save_summary(args, out, summary)


def collect_allocation_records(
    args: argparse.Namespace, out: Path, prompt: Any, sweep: list[int], summary: dict[str, Any]
) -> tuple[list[dict[str, Any]], dict[str, list[dict[str, Any]]]]:
    """Collect the optimal-allocation records (OUT/train.jsonl, OUT/heldout.jsonl); note their conflict shares.

    :return: the training records (reordered to ``--conflict-share`` and mixed with
        ``--start-share`` episode starts when given) and the held-out sets by summary key:
        ``"agreement"``, the rollout records, ``"agreement_starts"``, ``--n-heldout-starts``
        episode starts (when > 0), and ``"agreement_train"``, the first ``--n-train-check`` training
        records (when > 0; at most the smallest ``--sweep`` count, so every adapter was trained on them)
    """
    from sb3_qmix.finetune import collect_expert_dataset, read_dataset

    env_kwargs = {"N": args.n_agents}
    n_train = max(sweep + [args.pool or 0, 1])
    train_path = collect_expert_dataset("simple_spread_v3", n_samples=n_train, path=out / "train.jsonl",
                                        seed=args.seed, mode="allocate", prompt=prompt, explore=args.explore,
                                        env_kwargs=env_kwargs, progress=False)  # fmt: skip
    heldout_path = collect_expert_dataset("simple_spread_v3", n_samples=args.n_heldout, path=out / "heldout.jsonl",
                                          seed=args.heldout_seed, mode="allocate", prompt=prompt, explore=args.explore,
                                          env_kwargs=env_kwargs, progress=False)  # fmt: skip
    train, heldout = read_dataset(train_path), read_dataset(heldout_path)
    summary["conflict_share"] = {
        "train": float(nearest_conflicts(train).mean()),
        "heldout": float(nearest_conflicts(heldout).mean()),
    }
    if args.conflict_share is not None:
        train = with_conflict_share(train, args.conflict_share, args.seed)
    if args.start_share:
        starts = collect_start_records(args, out / "train_starts.jsonl", prompt, round(args.start_share * max(sweep)),
                                       START_SEED + args.seed)  # fmt: skip
        summary["conflict_share"]["train_starts"] = float(nearest_conflicts(starts).mean())
        train = interleave(starts, train, args.start_share)
    if args.conflict_share is not None or args.start_share:
        summary["conflict_share"]["train_used"] = [float(nearest_conflicts(train[:n]).mean()) for n in sweep]
    held = {"agreement": heldout}
    if args.n_train_check > 0:  # a prefix every sweep point trains on: how well each fits it, beside how it generalises
        held["agreement_train"] = train[: min(args.n_train_check, *sweep)]
    if args.n_heldout_starts > 0:
        held["agreement_starts"] = collect_start_records(args, out / "heldout_starts.jsonl", prompt,
                                                         args.n_heldout_starts, START_SEED - 1)  # fmt: skip
        summary["conflict_share"]["heldout_starts"] = float(nearest_conflicts(held["agreement_starts"]).mean())
    print(f"  conflict states (two agents' nearest landmarks coincide): {summary['conflict_share']}", flush=True)
    return train, held


def measure_agreement(summary: dict[str, Any], name: str, allocate: Any, held: dict[str, list[dict[str, Any]]]) -> dict:
    """Agreement of ``allocate`` on each held-out set, into the summary under the set's key, printed.

    :return: its agreement on the rollout records
    """
    for key, records in held.items():
        summary.setdefault(key, {})[name] = allocation_agreement(allocate, records)
        report_allocation(summary, name, key)
    return summary["agreement"][name]


def collect_start_records(args: argparse.Namespace, path: Path, prompt: Any, n: int, seed: int) -> list[dict[str, Any]]:
    """``n`` optimal-allocation records of episode starts (one-step episodes, so every state is a reset).

    These are the states an allocator asked once per episode sees: agents far from the landmarks,
    about 80% of them conflicts, against about 25% along A*'s rollouts.
    """
    from sb3_qmix.finetune import collect_expert_dataset, read_dataset

    if n < 1:
        return []
    return read_dataset(collect_expert_dataset("simple_spread_v3", n_samples=n, path=path, seed=seed, mode="allocate",
                                               prompt=prompt, explore=0.0,
                                               env_kwargs={"N": args.n_agents, "max_cycles": 1}, progress=False))  # fmt: skip


def report_allocation(summary: dict[str, Any], name: str, key: str = "agreement") -> None:
    """Print the summary's allocation agreement ``name`` (on the episode starts: ``key="agreement_starts"``):
    per agent, per state, on conflict states and elsewhere."""
    v = summary[key][name]
    keys = ("state_agreement_on_conflicts", "state_agreement_elsewhere")
    hard, easy = ("-" if v[k] is None else f"{v[k]:.3f}" for k in keys)
    where = {"agreement_starts": " on episode starts", "agreement_train": " on training states"}.get(key, "")
    print(f"  {name}{where}: per agent {v['agreement']:.3f}, per state {v['state_agreement']:.3f} "
          f"(conflict states {hard}, others {easy}), extra distance {v['extra_distance']:.4f}, "
          f"the facts rule's allocation {v['state_same_as_facts_rule']:.3f} of states", flush=True)  # fmt: skip


def save_summary(args: argparse.Namespace, out: Path, summary: dict[str, Any]) -> None:
    """Write OUT/summary.json (and ``--results``).

    Allocation mode saves after every measurement: a run stopped early keeps what it measured.
    """
    (out / "summary.json").write_text(json.dumps(summary, indent=2))
    if args.results:
        Path(args.results).parent.mkdir(parents=True, exist_ok=True)
        Path(args.results).write_text(json.dumps(summary, indent=2))


def drive_allocation(args: argparse.Namespace, out: Path, summary: dict[str, Any], name: str, planner: Any) -> None:
    """Team return of ``planner`` over ``--episodes`` episodes (none with 0) into the summary, saved."""
    if args.episodes < 1:
        return
    summary["team_return"][name] = value = team_returns(planner, args.episodes, args.n_agents, args.episode_seed,
                                                         args.seed)  # fmt: skip
    print(f"  team return {name}: {value['mean']:.2f} ± {value['std']:.2f}", flush=True)
    save_summary(args, out, summary)


def measure_base_allocation(
    args: argparse.Namespace, out: Path, prompt: Any, heldout: dict[str, list[dict[str, Any]]], summary: dict[str, Any]
) -> None:
    """The base model's zero-shot agreement under both decodings, and its team return (sequential decoding)."""
    from sb3_qmix.planners import LLMPlanner

    base = LLMPlanner(mode="allocate", prompt=prompt, seed=args.seed, progress=False)
    for decoding in ("sequential", "joint"):
        base.decoding = decoding
        measure_agreement(summary, f"base Gemma 3 270M, zero-shot ({decoding})", base.allocate, heldout)
    base.decoding = "sequential"
    drive_allocation(args, out, summary, "base Gemma 3 270M + A* (sequential)", base)


def allocation_sweep_point(
    args: argparse.Namespace,
    out: Path,
    prompt: Any,
    train: list[dict[str, Any]],
    heldout: dict[str, list[dict[str, Any]]],
    summary: dict[str, Any],
    n: int,
) -> None:
    """One ``--sweep`` count: fine-tune on the first ``n`` records, measure agreement and team return; saved.

    With ``--reuse-adapters`` an adapter an earlier run left in OUTPUT_DIR/lora-N is measured
    instead (agreement only).
    """
    adapter = out / f"lora-{n}"
    if args.reuse_adapters and (adapter / "adapter_config.json").is_file():
        row = {"n_train": n, "adapter": str(adapter), "reused": True}  # trained by an earlier run: no times
        tuned_allocation_agreement(args, adapter, n, heldout, summary, row)
        summary["finetunes"].append(row)
        save_summary(args, out, summary)
        return
    result, row = finetune_allocation(args, prompt, train[:n], adapter, n)
    tuned = tuned_allocation_agreement(args, adapter, n, heldout, summary, row)
    summary["finetunes"].append(row)
    print(f"fine-tuned on {n}: {result.steps} steps, {row['seconds']} s wall, {row['cpu_seconds']} s CPU, "
          f"loss {result.train_loss:.3f} (last 50 steps {row['final_loss']})", flush=True)  # fmt: skip
    save_summary(args, out, summary)
    for decoding in args.drive_decodings.split(","):
        tuned.decoding = decoding
        drive_allocation(args, out, summary, f"fine-tuned on {n} + A* ({decoding})", tuned)


def finetune_allocation(
    args: argparse.Namespace, prompt: Any, train: list[dict[str, Any]], adapter: Path, n: int
) -> tuple[Any, dict[str, Any]]:
    """Fine-tune an allocation adapter on ``train``, timed.

    :return: the fine-tune's result and the sweep's row for it (steps, loss, load, wall and CPU seconds)
    """
    from sb3_qmix.finetune import finetune_planner

    load, start, cpu, stopped = load_avg(), time.perf_counter(), time.process_time(), {}
    result = finetune_planner(
        train, None, adapter, mode="allocate", prompt=prompt, lora_r=args.lora_r,
        lora_alpha=args.lora_alpha, lora_dropout=args.lora_dropout, epochs=args.epochs, max_steps=args.max_steps,
        learning_rate=args.lr, batch_size=args.batch_size, eval_fraction=0.0, seed=args.seed, dtype=args.dtype,
        lora_layers=args.lora_layers, callbacks=wall_clock_limit(args.max_minutes, stopped),
        training_args={"warmup_steps": args.warmup_ratio}, logging_steps=10, progress=False,
    )  # fmt: skip
    last = result.loss_history[-5:]  # the fit at the end: train_loss averages the whole run
    row = {"n_train": n, "steps": result.steps, "train_loss": round(result.train_loss, 4),
           "final_loss": round(float(np.mean(last)), 4) if last else None,
           "loss_history": [round(v, 4) for v in result.loss_history], **stopped, "load_before": load,
           "load_after": load_avg(),
           "seconds": round(time.perf_counter() - start, 1), "cpu_seconds": round(time.process_time() - cpu, 1),
           "adapter": str(adapter)}  # fmt: skip
    return result, row


def tuned_allocation_agreement(
    args: argparse.Namespace,
    adapter: Path,
    n: int,
    heldout: dict[str, list[dict[str, Any]]],
    summary: dict[str, Any],
    row: dict,
) -> Any:
    """Agreement of a fine-tuned adapter under both decodings, into the summary and ``row``; :return: its planner."""
    from sb3_qmix.planners import LLMPlanner

    tuned = LLMPlanner(adapter=adapter, seed=args.seed, progress=False)
    for decoding in ("sequential", "joint"):
        tuned.decoding = decoding
        name = f"fine-tuned on {n} ({decoding})"
        row[decoding] = measure_agreement(summary, name, tuned.allocate, heldout)
        for key, suffix in (("agreement_starts", "starts"), ("agreement_train", "train")):
            if key in heldout:
                row[f"{decoding}_{suffix}"] = summary[key][name]
    return tuned


def parse_args() -> argparse.Namespace:
    """:return: the command line."""
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument(
        "--mode",
        default="actions",
        choices=["actions", "allocate"],
        help="actions: imitate A*'s moves; allocate: learn the optimal allocation, A* executes it",
    )
    parser.add_argument("--sweep", default="250,500,1000,2000",
                        help="allocation mode: training sample counts, each fine-tuned from the base model "
                             "('': none, the base model and the references only)")  # fmt: skip
    parser.add_argument(
        "--alloc-prompt",
        default="ranked",
        choices=["ranked", "facts"],
        help="allocate mode: ranked: the shipped AllocationPrompt (ap2); facts: AllocationPrompt(facts=True) (ap3), "
        "which adds each conflict's sharers and detours",
    )
    parser.add_argument(
        "--conflict-share",
        type=float,
        default=None,
        help="allocate mode: share of conflict states (two agents' nearest landmarks coincide) in "
        "each training set, drawn from the collected pool; default: as collected (about 25%%)",
    )
    parser.add_argument(
        "--start-share",
        type=float,
        default=0.0,
        help="allocate mode: share of episode-start states (agents far from the landmarks, about 80%% conflicts) "
        "in each training set, collected apart from the rollout pool; the rest as --conflict-share draws it",
    )
    parser.add_argument(
        "--n-heldout-starts",
        type=int,
        default=0,
        help="allocate mode: held-out episode-start states, where an allocator asked once per episode is "
        "asked; agreement on them is reported beside the held-out rollout states",
    )
    parser.add_argument(
        "--n-train-check",
        type=int,
        default=0,
        help="allocate mode: also measure agreement (each adapter's and the references') on the first K training "
        "states, which every --sweep count trains on (summary key agreement_train): a miss there is underfitting",
    )
    parser.add_argument(
        "--reuse-adapters",
        action="store_true",
        help="allocate mode: evaluate the OUTPUT_DIR/lora-N adapters an earlier run left instead of "
        "training them again (with --episodes 0: agreement only)",
    )
    parser.add_argument(
        "--pool",
        type=int,
        default=None,
        help="allocate mode: training records collected (default: the largest --sweep count); "
        "--conflict-share draws its sets from them",
    )
    parser.add_argument("--n-samples", type=int, default=1800, help="A* training records (the target allows 2000)")
    parser.add_argument("--n-heldout", type=int, default=300, help="held-out A* records, from other seeds")
    parser.add_argument(
        "--episodes", type=int, default=20, help="env episodes per policy for the team return (allocate mode: 0 skips it)"
    )
    parser.add_argument("--n-agents", type=int, default=3)
    parser.add_argument("--scale", type=float, default=100.0,
                        help="prompt resolution of the fine-tuned planner (the shipped default prompt uses 10)")  # fmt: skip
    parser.add_argument("--epochs", type=float, default=1.0)
    parser.add_argument("--max-steps", type=int, default=-1)
    parser.add_argument("--lr", type=float, default=1e-3)
    parser.add_argument("--lora-r", type=int, default=16)
    parser.add_argument("--lora-layers", type=int, default=None, help="adapt only the last K decoder layers (default: all 18)")
    parser.add_argument("--drive-decodings", default="sequential,joint",
                        help="allocation mode: decodings whose LLM + A* team return is measured per adapter")  # fmt: skip
    parser.add_argument("--lora-alpha", type=int, default=32)
    parser.add_argument("--lora-dropout", type=float, default=0.0)
    parser.add_argument("--batch-size", type=int, default=8)
    parser.add_argument("--warmup-ratio", type=float, default=0.05, help="warm-up steps as a fraction of all steps")
    parser.add_argument("--loss-on", default="actions", choices=["actions", "vocab"])
    parser.add_argument("--dtype", default="auto",
                        help="base weights while training; auto: bfloat16 where the CPU has it natively "
                             "(AVX512-BF16, AMX), float32 elsewhere (the JSON records the one used)")  # fmt: skip
    parser.add_argument("--max-minutes", type=float, default=None,
                        help="wall-clock guard on each fine-tune itself (default: 29 in actions mode, the "
                             "30-minute budget; none in allocate mode, whose documented runs give it)")  # fmt: skip
    parser.add_argument("--explore", type=float, default=0.1, help="collect_expert_dataset's exploration")
    parser.add_argument("--threads", type=int, default=2, help="torch threads")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--heldout-seed", type=int, default=1_000_000)
    parser.add_argument("--episode-seed", type=int, default=2_000_000)
    parser.add_argument("--output-dir", default="runs/finetune")
    parser.add_argument("--results", default=None, help="also write the JSON summary here")
    parser.add_argument("--skip-base", action="store_true", help="do not evaluate the base model")
    parser.add_argument("--references-only", action="store_true", help="only the non-LLM agreement references")
    args = parser.parse_args()
    if args.max_minutes is None and args.mode == "actions":
        args.max_minutes = 29.0
    if not 0.0 <= args.start_share < 1.0:
        parser.error(f"--start-share must be in [0, 1), got {args.start_share}: it is the share of each training set")
    from sb3_qmix.planners.llm_loading import resolve_dtype

    args.dtype = str(resolve_dtype(args.dtype, "cpu")).removeprefix("torch.")  # emulated bfloat16 is several times slower
    return args


def main() -> None:
    args = parse_args()
    if args.mode == "allocate":
        allocation_main(args)
    else:
        actions_main(args)


def act(planner: Any) -> Any:
    """:return: ``obs -> actions`` of a planner (what :func:`agreement` calls)."""
    return lambda obs: planner.predict(obs)[0]


def actions_main(args: argparse.Namespace) -> None:
    """Action mode: collect A* records, measure the references and the base model, fine-tune, measure again."""
    from sb3_qmix.planners import AStarPlanner, HungarianPlanner, PlanningPrompt

    out, summary = start_run(args)
    prompt = PlanningPrompt(scale=args.scale)
    train, heldout = collect_records(args, out, prompt, summary)
    summary["agreement"] = reference_agreement(args, train, heldout)
    for name, value in summary["agreement"].items():
        print(f"  agreement {name}: {value['agreement']:.3f}", flush=True)
    if args.references_only:
        print(json.dumps(summary["agreement"], indent=1))
        return
    policies: dict[str, Any] = {"random": None, "A*": AStarPlanner(), "Hungarian, velocity lead": HungarianPlanner()}
    if not args.skip_base:
        policies["base Gemma 3 270M"] = measure_base(args, prompt, heldout, summary)
    result, tuned = finetune_and_measure(args, out, prompt, train, heldout, summary)
    policies["fine-tuned Gemma 3 270M"] = tuned
    summary["team_return"] = {}
    for name, planner in policies.items():
        summary["team_return"][name] = team_returns(planner, args.episodes, args.n_agents, args.episode_seed, args.seed)
        value = summary["team_return"][name]
        print(f"  team return {name}: {value['mean']:.2f} ± {value['std']:.2f}", flush=True)
    summary["load_after"] = load_avg()
    write_summary(args, out, summary, result, len(train), len(heldout))


def collect_records(
    args: argparse.Namespace, out: Path, prompt: Any, summary: dict[str, Any]
) -> tuple[list[dict[str, Any]], list[dict[str, Any]]]:
    """:return: the A* training and held-out records (written to OUT/train.jsonl and heldout.jsonl)."""
    from sb3_qmix.finetune import collect_expert_dataset, read_dataset

    env_kwargs = {"N": args.n_agents}
    start = time.perf_counter()
    train_path = collect_expert_dataset("simple_spread_v3", n_samples=args.n_samples, path=out / "train.jsonl",
                                        seed=args.seed, prompt=prompt, explore=args.explore, env_kwargs=env_kwargs,
                                        progress=False)  # fmt: skip
    heldout_path = collect_expert_dataset("simple_spread_v3", n_samples=args.n_heldout, path=out / "heldout.jsonl",
                                          seed=args.heldout_seed, prompt=prompt, explore=args.explore,
                                          env_kwargs=env_kwargs, progress=False)  # fmt: skip
    summary["collect_seconds"] = round(time.perf_counter() - start, 2)
    train, heldout = read_dataset(train_path), read_dataset(heldout_path)
    labels = np.array([r["actions"] for r in train]).ravel()
    summary["train_label_distribution"] = (np.bincount(labels, minlength=5) / labels.size).round(3).tolist()
    print(f"collected {len(train)} + {len(heldout)} records in {summary['collect_seconds']} s", flush=True)
    return train, heldout


def reference_agreement(args: argparse.Namespace, train: list[dict[str, Any]], heldout: list[dict[str, Any]]) -> dict:
    """:return: the per-agent agreement with A* of the non-LLM references on the held-out records."""
    from sb3_qmix.planners import HungarianPlanner

    rng = np.random.default_rng(args.seed)
    references = {
        "random": lambda obs: np.array([[rng.choice(np.flatnonzero(m)) for m in env] for env in obs["action_mask"]]),
        "Hungarian, velocity lead": act(HungarianPlanner()),
        "Hungarian, no velocity lead": act(HungarianPlanner(velocity_lead=False)),
        "A* on the state rounded to 1/10 (shipped prompt)": act(rounded_astar(10.0)),
        f"A* on the state rounded to 1/{args.scale:g} (fine-tuning prompt)": act(rounded_astar(args.scale)),
    }
    measured = {name: agreement(fn, heldout) for name, fn in references.items()}
    measured[f"MLP on the prompt's numbers (1/{args.scale:g}), {len(train)} records"] = mlp_reference(
        train, heldout, args.scale, args.seed
    )
    return measured


def measure_base(args: argparse.Namespace, prompt: Any, heldout: list[dict[str, Any]], summary: dict[str, Any]) -> Any:
    """Measure the base model's agreement (shipped prompt, and the fine-tuning prompt); :return: the base planner."""
    from sb3_qmix.planners import LLMPlanner

    base = LLMPlanner(seed=args.seed, progress=False, backend="torch")  # shipped default, scale-10 prompt; .model reused
    summary["agreement"]["base Gemma 3 270M (shipped prompt)"] = agreement(act(base), heldout)
    if args.scale != base.prompt.scale:
        base_scaled = LLMPlanner(base.model, base.tokenizer, prompt=prompt, seed=args.seed)
        summary["agreement"][f"base Gemma 3 270M (prompt 1/{args.scale:g})"] = agreement(act(base_scaled), heldout)
    for name in [k for k in summary["agreement"] if k.startswith("base")]:
        print(f"  agreement {name}: {summary['agreement'][name]['agreement']:.3f}", flush=True)
    return base


def finetune_and_measure(
    args: argparse.Namespace,
    out: Path,
    prompt: Any,
    train: list[dict[str, Any]],
    heldout: list[dict[str, Any]],
    summary: dict[str, Any],
) -> tuple[Any, Any]:
    """Fine-tune within ``--max-minutes`` and measure the tuned planner's agreement; :return: the result and planner."""
    from sb3_qmix.finetune import finetune_planner
    from sb3_qmix.planners import LLMPlanner

    adapter = out / "gemma-lora"
    summary["load_before_finetune"] = load_avg()
    start, cpu = time.perf_counter(), time.process_time()
    result = finetune_planner(
        train, None, adapter, prompt=prompt, lora_r=args.lora_r, lora_alpha=args.lora_alpha,
        lora_dropout=args.lora_dropout, epochs=args.epochs, max_steps=args.max_steps, learning_rate=args.lr,
        batch_size=args.batch_size, eval_fraction=0.0, seed=args.seed, dtype=args.dtype, loss_on=args.loss_on,
        training_args={"warmup_steps": args.warmup_ratio}, callbacks=wall_clock_limit(args.max_minutes, summary),
        logging_steps=10,
        progress=False,
    )  # fmt: skip
    summary["finetune_seconds"] = round(time.perf_counter() - start, 1)
    summary["finetune_cpu_seconds"] = round(time.process_time() - cpu, 1)
    summary["load_after_finetune"] = load_avg()
    summary["finetune"] = {"steps": result.steps, "n_train": result.n_train, "train_loss": result.train_loss,
                           "adapter": str(adapter)}  # fmt: skip
    print(f"fine-tuned {result.steps} steps on {result.n_train} records in {summary['finetune_seconds']} s "
          f"(train loss {result.train_loss:.3f})", flush=True)  # fmt: skip

    tuned = LLMPlanner(adapter=adapter, seed=args.seed, progress=False)
    summary["agreement"]["fine-tuned Gemma 3 270M"] = agreement(act(tuned), heldout)
    print(f"  agreement fine-tuned: {summary['agreement']['fine-tuned Gemma 3 270M']['agreement']:.3f}", flush=True)
    return result, tuned


def write_summary(
    args: argparse.Namespace, out: Path, summary: dict[str, Any], result: Any, n_train: int, n_heldout: int
) -> None:
    """Write OUT/summary.json (and ``--results``) and the Markdown tables OUT/summary.md, and print them."""
    save_summary(args, out, summary)
    lines = [
        f"`{summary['command']}`", "", f"{summary['machine']}; load average before {summary['load_before']}, "
        f"after {summary['load_after']}", "",
        f"- collection of {n_train} + {n_heldout} A* records: {summary['collect_seconds']} s",
        f"- fine-tune: {result.steps} steps on {result.n_train} records, {summary['finetune_seconds']} s wall "
        f"({summary['finetune_cpu_seconds']} s CPU), train loss {result.train_loss:.3f}", "",
        f"| policy | per-agent agreement with A* ({n_heldout} held-out states) |", "|---|---|",
    ]  # fmt: skip
    lines += [f"| {name} | {v['agreement']:.1%} |" for name, v in summary["agreement"].items()]
    lines += ["", f"| policy | team return ({args.episodes} episodes, mean ± std) |", "|---|---|"]
    lines += [f"| {name} | {v['mean']:.1f} ± {v['std']:.1f} |" for name, v in summary["team_return"].items()]
    (out / "summary.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
