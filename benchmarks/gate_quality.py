"""Does the uncertainty gate look at the right states? ROC-AUC of the ensemble's std for expert-worthy states.

    python benchmarks/gate_quality.py                                   # MlpPolicy, 200k steps, both ensembles
    python benchmarks/gate_quality.py --policy AttnPolicy --steps 100000 --checkpoints 20000 50000 100000

For each ``--ensembles`` type it trains one plain ``QMIX(policy, "simple_spread_v3",
ensemble_size=K, ensemble_type=type, seed=seed)`` at QMIX's defaults (no expert). The ensemble
trains on detached inputs with its own generator, so every type sees the same learner (tested in
tests/test_expert.py). At each checkpoint it plays ``--worlds`` greedy episodes of the learner on
VecSimpleSpread (``--worlds x 25`` states, seeded the same at every checkpoint) and, per state:

- ``uncertainty``: ``model.predict_uncertainty`` (what the gate thresholds);
- ``differs``: some agent's greedy action differs from :class:`~sb3_qmix.planners.AStarPlanner`'s;
- ``regret``: return to the episode's end when A* drives the next ``--expert-steps`` steps and the
  learner the rest, minus the return when the learner drives from there (rollouts from a copy of
  the world's exact state: positive where handing the state to the expert pays).

It prints, per checkpoint and ensemble, the ROC-AUC of the uncertainty for ``differs``, for
``regret > 0`` and for the top quartile of regret (a random gate scores 0.5), and the Spearman
correlation of uncertainty and regret. ``--json`` writes the table.

``--task lbf`` scores checkpoints of the LBF expert arm instead (issue 20, part 2; on
simple_spread A* beats the learner almost everywhere, so the answer says little), with the
helper ``benchmarks/lbf_gate.py``: the label is the regret of handing ``--expert-steps`` steps
to :class:`~sb3_qmix.planners.LbfPlanner` from an exact copy of the env, and the signals are the
ensemble std, the max per-agent std, grid-cell novelty counted on the checkpoint's replay buffer,
and a learned expert-advantage model (held-out folds). Train the learners, then score them::

    sb3-qmix benchmark benchmarks/configs/lbf_gate_suite.yaml --seeds 1 --total-timesteps 150000 --runs-dir runs/lbf_gate
    python benchmarks/gate_quality.py --task lbf --episodes 100 --json runs/lbf_gate/gate_quality.json --models \\
        runs/ckpt/lbf_qmix_expert/step_000000125000 runs/ckpt/lbf_qmix_expert_heads/step_000000125002

(The runner keeps only a run's latest checkpoint and removes it when the run ends: copy the
``checkpoints/step_<n>/`` folders aside while it trains, as ``runs/ckpt/`` above.) A ``--models``
entry is a checkpoint folder (``model.zip``, ``replay_buffer.pkl``) or a ``model.zip``
(with a ``replay_buffer.pkl`` beside it for the novelty rows). ``--json`` also writes the per-state
arrays of the ``i``-th model (regret, signals, features) to ``<json stem>.<i>.npz``.
"""

from __future__ import annotations

import argparse
import concurrent.futures
import json
import multiprocessing
import sys
import time
from pathlib import Path

import numpy as np
import torch as th
from scipy.stats import spearmanr
from stable_baselines3.common.callbacks import BaseCallback

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))  # this checkout's sb3_qmix, and benchmarks/ for lbf_gate

from sb3_qmix import QMIX  # noqa: E402
from sb3_qmix.envs import VecSimpleSpread  # noqa: E402
from sb3_qmix.expert.signals import roc_auc  # noqa: E402
from sb3_qmix.planners import AStarPlanner  # noqa: E402


def load_worlds(env: VecSimpleSpread, states: list[dict]) -> dict[str, np.ndarray]:
    """Put every world of ``env`` into one recorded state (set_state's arrays, for all worlds at once)."""
    env._agent_pos[:] = np.stack([s["agent_pos"] for s in states])
    env._agent_vel[:] = np.stack([s["agent_vel"] for s in states])
    env._landmark_pos[:] = np.stack([s["landmark_pos"] for s in states])
    env._steps[:] = [s["steps"] for s in states]
    return env._observe()


def rollout_return(
    model: QMIX, planner: AStarPlanner | None, states: list[dict], expert_steps: int, n_agents: int
) -> np.ndarray:
    """Return from each state to its episode's end: the planner for ``expert_steps`` steps (if given), then the learner."""
    env = VecSimpleSpread(n_envs=len(states), N=n_agents, seed=0)
    obs = load_worlds(env, states)
    remaining = env.max_cycles - np.array([s["steps"] for s in states])
    total = np.zeros(len(states))
    for t in range(int(remaining.max())):
        if planner is not None and t < expert_steps:
            actions, _ = planner.predict(obs)
        else:
            actions, _ = model.predict(obs, deterministic=True)
        obs, rewards, _, _ = env.step(actions)
        total += np.where(t < remaining, rewards, 0.0)  # a world that finished auto-resets: stop counting it
    return total


def gate_metrics(model: QMIX, planner: AStarPlanner, worlds: int, expert_steps: int, n_agents: int) -> dict:
    """Collect the learner's greedy states and score the uncertainty against expert-worthiness labels."""
    env = VecSimpleSpread(n_envs=worlds, N=n_agents, seed=12_345)
    obs = env.reset()
    states, uncertainty, differs = [], [], []
    for _ in range(env.max_cycles):
        states += [env.get_state(i) for i in range(worlds)]
        uncertainty.append(model.predict_uncertainty(obs))
        learner, _ = model.predict(obs, deterministic=True)
        expert, _ = planner.predict(obs)
        differs.append((learner != expert).any(axis=1))
        obs, _, _, _ = env.step(learner)
    u, d = np.concatenate(uncertainty), np.concatenate(differs)
    regret = rollout_return(model, planner, states, expert_steps, n_agents) - rollout_return(
        model, None, states, expert_steps, n_agents
    )
    top = regret >= np.quantile(regret, 0.75)
    return dict(
        n_states=int(u.size),
        frac_differs=float(d.mean()),
        frac_regret_pos=float((regret > 0).mean()),
        mean_regret=float(regret.mean()),
        auc_differs=roc_auc(u, d),
        auc_regret_pos=roc_auc(u, regret > 0),
        auc_regret_top25=roc_auc(u, top),
        spearman_regret=float(spearmanr(u, regret).statistic),
    )


class Checkpoints(BaseCallback):
    """Score the gate whenever training passes a checkpoint (scoring time is not training time)."""

    def __init__(self, steps: list[int], args: argparse.Namespace) -> None:
        super().__init__()
        self.steps, self.args, self.rows = sorted(steps), args, []
        self.planner = AStarPlanner()

    def _on_step(self) -> bool:
        while self.steps and self.num_timesteps >= self.steps[0]:
            step = self.steps.pop(0)
            start = time.perf_counter()
            row = gate_metrics(self.model, self.planner, self.args.worlds, self.args.expert_steps, self.args.n_agents)
            row.update(step=step, seconds=time.perf_counter() - start)
            self.rows.append(row)
        return True


def run(args: argparse.Namespace, ensemble_type: str) -> list[dict]:
    th.set_num_threads(1)
    model = QMIX(
        args.policy,
        "simple_spread_v3",
        env_kwargs=dict(N=args.n_agents),
        ensemble_size=args.ensemble_size,
        ensemble_type=ensemble_type,
        seed=args.seed,
    )
    callback = Checkpoints(args.checkpoints, args)
    model.learn(max(args.checkpoints), callback=callback)
    return [dict(row, ensemble=ensemble_type) for row in callback.rows]


def main_lbf(args: argparse.Namespace) -> None:
    """``--task lbf``: score every signal on each checkpoint of ``--models`` (see the module docstring)."""
    sys.path.insert(0, str(Path(__file__).resolve().parent))
    from lbf_gate import markdown, measure

    th.set_num_threads(1)
    if not args.models:
        raise SystemExit("--task lbf needs --models: checkpoint folders or model.zip files of the LBF expert arm.")
    results = []
    for entry in args.models:
        path = Path(entry)
        if path.is_dir():
            model_path, buffer_path = path / "model.zip", path / "replay_buffer.pkl"
        else:
            model_path, buffer_path = path, path.with_name("replay_buffer.pkl")
        if not model_path.is_file():
            raise SystemExit(f"{model_path} does not exist. Fix: pass a checkpoint folder (step_<n>/) or a model.zip.")
        result = measure(
            model_path,
            buffer_path if buffer_path.is_file() else None,
            episodes=args.episodes,
            expert_steps=args.expert_steps,
            seed=args.eval_seed,
        )
        arrays = result.pop("arrays")
        results.append(result)
        print(markdown(result) + f"\n({result['seconds']:.0f} s)\n", flush=True)
        if args.json:
            with open(args.json, "w") as f:
                json.dump(results, f, indent=1)
            np.savez_compressed(Path(args.json).with_suffix(f".{len(results) - 1}.npz"), **arrays)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--task", default="simple_spread", choices=["simple_spread", "lbf"])
    parser.add_argument("--models", nargs="*", default=[], help="lbf: checkpoint folders or model.zip files")
    parser.add_argument("--episodes", type=int, default=100, help="lbf: greedy episodes per model")
    parser.add_argument("--eval-seed", type=int, default=50_000, help="lbf: seed of the first greedy episode")
    parser.add_argument("--policy", default="MlpPolicy")
    parser.add_argument("--checkpoints", type=int, nargs="+", default=[20_000, 50_000, 100_000, 200_000])
    parser.add_argument("--ensembles", nargs="+", default=["mixers", "heads"], choices=["mixers", "heads"])
    parser.add_argument("--ensemble-size", type=int, default=5)
    parser.add_argument("--n-agents", type=int, default=3)
    parser.add_argument("--worlds", type=int, default=100, help="greedy episodes per checkpoint (x 25 states)")
    parser.add_argument(
        "--expert-steps", type=int, default=5, help="steps the expert (A*, LbfPlanner) drives in the regret rollouts"
    )
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--workers", type=int, default=2, help="one process per ensemble type, at most this many")
    parser.add_argument("--json", default=None, help="write the rows here")
    args = parser.parse_args()
    if args.task == "lbf":
        main_lbf(args)
        return
    ctx = multiprocessing.get_context("spawn")
    with concurrent.futures.ProcessPoolExecutor(min(args.workers, len(args.ensembles)), mp_context=ctx) as pool:
        rows = [row for rows in pool.map(run, [args] * len(args.ensembles), args.ensembles) for row in rows]
    rows.sort(key=lambda r: (r["step"], r["ensemble"]))
    print(
        f"\n{args.policy}, ensemble {args.ensemble_size}, seed {args.seed}, {args.worlds * 25} greedy states per checkpoint, "
        f"regret = A* for {args.expert_steps} steps then learner, minus learner (random gate: AUC 0.5)\n"
    )
    print("| step | ensemble | AUC differs | AUC regret>0 | AUC regret top 25% | Spearman(u, regret) | differs | regret>0 |")
    print("|---|---|---|---|---|---|---|---|")
    for r in rows:
        print(
            f"| {r['step']:,} | {r['ensemble']} | {r['auc_differs']:.3f} | {r['auc_regret_pos']:.3f} | "
            f"{r['auc_regret_top25']:.3f} | {r['spearman_regret']:+.3f} | {r['frac_differs']:.2f} | "
            f"{r['frac_regret_pos']:.2f} |"
        )
    if args.json:
        with open(args.json, "w") as f:
            json.dump(rows, f, indent=1)


if __name__ == "__main__":
    main()
