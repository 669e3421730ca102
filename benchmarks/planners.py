"""Scripted planners driving mpe2 ``simple_spread_v3``: team return, collisions, planning time.

Every policy plays the same seeded episodes (seed = episode index). Team return is the sum
over agents of the per-agent rewards over an episode (``local_ratio=0.5``). Collisions are
agent pairs closer than the sum of their sizes after each step (mpe2's ``is_collision``, as
in ``benchmark_data``, but each pair counted once), summed over the episode.

Planning time is the mean wall time of one ``predict`` call on a batch of ``--timing-envs``
envs, over observations recorded while the planner itself plays.

Usage::

    python benchmarks/planners.py --episodes 100

``--task rware`` / ``--task lbf`` instead plays the grid experts on RWARE / LBF (the env given by
``--env``) against uniform random actions, through ``ParallelEnvAdapter`` (time limits as
truncations) on seeds 0 .. episodes - 1: team return, deliveries (RWARE) or food items collected
(LBF) per episode, episodes with all food collected (LBF), collisions (agent-steps whose move was
stopped by another agent: the env left it in place though the target cell was on the grid and
open to it) and the mean wall time of one single-env ``predict`` call::

    python benchmarks/planners.py --task rware --episodes 20
    python benchmarks/planners.py --task lbf --episodes 200
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from collections.abc import Callable
from itertools import combinations

import numpy as np
import torch

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from sb3_qmix.envs.mpe2_versions import mpe2_module  # noqa: E402
from sb3_qmix.planners import AStarPlanner, BasePlanner, HungarianPlanner  # noqa: E402

simple_spread = mpe2_module("simple_spread")  # the installed mpe2 line's (v3 in mpe2 1.1, v4 in 1.2)

Policy = Callable[[np.ndarray, np.random.Generator], np.ndarray]  # (1, N, obs_dim) -> (N,)


def planner_policy(planner: BasePlanner) -> Policy:
    """:return: a policy that asks ``planner`` for the joint action"""
    return lambda obs, rng: planner.predict({"obs": obs})[0][0]


def random_policy(obs: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """:return: uniform random actions"""
    return np.asarray(rng.integers(0, 5, obs.shape[1]))


def evaluate(policy: Policy, episodes: int, n_agents: int, max_cycles: int) -> tuple[np.ndarray, np.ndarray]:
    """Play seeded episodes of the real environment.

    :param policy: maps stacked observations (1, N, obs_dim) and an rng to N actions
    :param episodes: number of episodes (seeds 0 .. episodes - 1)
    :param n_agents: ``N`` of simple_spread
    :param max_cycles: episode length
    :return: team return and collision count per episode, each shape (episodes,)
    """
    env = simple_spread.parallel_env(N=n_agents, max_cycles=max_cycles, local_ratio=0.5)
    returns, collisions = np.zeros(episodes), np.zeros(episodes)
    for ep in range(episodes):
        obs, _ = env.reset(seed=ep)
        rng = np.random.default_rng(ep)
        agents = env.possible_agents
        while env.agents:
            actions = policy(np.stack([obs[a] for a in agents])[None], rng)
            obs, rewards, _, _, _ = env.step({a: int(actions[i]) for i, a in enumerate(agents)})
            returns[ep] += sum(rewards.values())
            world = env.unwrapped.world
            collisions[ep] += sum(
                float(np.linalg.norm(a.state.p_pos - b.state.p_pos) < a.size + b.size)
                for a, b in combinations(world.agents, 2)
            )
    env.close()
    return returns, collisions


def planning_time_ms(planner: BasePlanner, n_envs: int, n_agents: int, max_cycles: int, episodes: int = 4) -> float:
    """Mean milliseconds per ``predict`` on a batch of ``n_envs`` envs.

    :param planner: the planner to time
    :param n_envs: batch size
    :param n_agents: ``N`` of simple_spread
    :param max_cycles: episode length
    :param episodes: batched episodes to record observations from
    :return: milliseconds per call
    """
    envs = [simple_spread.parallel_env(N=n_agents, max_cycles=max_cycles) for _ in range(n_envs)]
    batches = []
    for ep in range(episodes):
        obs = [env.reset(seed=1000 + ep * n_envs + i)[0] for i, env in enumerate(envs)]
        for _ in range(max_cycles):
            batch = np.stack([np.stack([o[a] for a in env.possible_agents]) for o, env in zip(obs, envs, strict=True)])
            batches.append(batch)  # (n_envs, N, obs_dim)
            actions = planner.predict({"obs": batch})[0]
            obs = [
                env.step({a: int(actions[i, j]) for j, a in enumerate(env.possible_agents)})[0] for i, env in enumerate(envs)
            ]
    planner.predict({"obs": batches[0]})  # warm-up
    start = time.perf_counter()
    for batch in batches:
        planner.predict({"obs": batch})
    return (time.perf_counter() - start) / len(batches) * 1e3


GRID_ENVS = {"rware": "rware:rware-tiny-2ag-v2", "lbf": "lbforaging:Foraging-8x8-2p-2f-coop-v3"}


def _blocked_moves(task: str, env: object, before: list, actions: np.ndarray) -> int:
    """Agent-steps whose move another agent stopped (see the module docstring); ``env`` is unwrapped."""
    count = 0
    if task == "rware":
        shelves = env.grid[1]  # type: ignore[attr-defined]
        carried = {(a.x, a.y) for a in env.agents if a.carrying_shelf is not None}  # type: ignore[attr-defined]
        for i, agent in enumerate(env.agents):  # type: ignore[attr-defined]
            x, y, d, loaded = before[i]
            dx, dy = {0: (0, -1), 1: (0, 1), 2: (-1, 0), 3: (1, 0)}[d]
            tx, ty = x + dx, y + dy
            n_rows, n_cols = env.grid_size  # type: ignore[attr-defined]
            if actions[i] != 1 or not (0 <= tx < n_cols and 0 <= ty < n_rows):
                continue
            if loaded and shelves[ty, tx] and (tx, ty) not in carried:
                continue  # a standing shelf, not an agent, is in the way
            count += (agent.x, agent.y) == (x, y)
    else:
        field = env.field  # type: ignore[attr-defined]
        moves = {1: (-1, 0), 2: (1, 0), 3: (0, -1), 4: (0, 1)}
        for i, player in enumerate(env.players):  # type: ignore[attr-defined]
            if int(actions[i]) not in moves:
                continue
            r, c = before[i]
            tr, tc = r + moves[int(actions[i])][0], c + moves[int(actions[i])][1]
            if 0 <= tr < field.shape[0] and 0 <= tc < field.shape[1] and not field[tr, tc]:
                count += tuple(player.position) == (r, c)
    return count


def evaluate_grid(
    task: str, env_id: str, planner: object, episodes: int, env_kwargs: dict | None = None
) -> dict[str, np.ndarray | float]:
    """Play seeded episodes of RWARE or LBF with ``planner`` (``predict`` on the adapter's Dict).

    :param env_kwargs: keyword arguments of the gym id (e.g. ``{"max_num_food": 5}``)

    :return: per-episode ``return``, ``items`` (deliveries / food collected), ``solved`` (LBF: all
        food), ``collisions``, and ``ms`` (mean milliseconds per predict call)
    """
    from sb3_qmix.envs import ParallelEnvAdapter
    from sb3_qmix.envs.gymma import make_gymma

    out = {key: np.zeros(episodes) for key in ("return", "items", "solved", "collisions")}
    plan_time, calls = 0.0, 0
    for ep in range(episodes):
        parallel = make_gymma(env_id, **(env_kwargs or {}))
        adapter = ParallelEnvAdapter(parallel, check_seeding=False)
        obs, _ = adapter.reset(seed=ep)
        env = parallel.env.unwrapped
        food_start = int(np.count_nonzero(env.field)) if task == "lbf" else 0
        while True:
            if task == "rware":
                before = [(a.x, a.y, a.dir.value, a.carrying_shelf is not None) for a in env.agents]
            else:
                before = [tuple(p.position) for p in env.players]
            start = time.perf_counter()
            actions, _ = planner.predict(obs)  # type: ignore[attr-defined]
            plan_time += time.perf_counter() - start
            calls += 1
            obs, reward, terminated, truncated, info = adapter.step(actions)
            out["return"][ep] += reward
            if task == "rware":
                out["items"][ep] += float(np.count_nonzero(info["agent_rewards"]))
            out["collisions"][ep] += _blocked_moves(task, env, before, actions)
            if terminated or truncated:
                break
        if task == "lbf":
            left = int(np.count_nonzero(env.field))
            out["items"][ep] = food_start - left
            out["solved"][ep] = float(left == 0)
        adapter.close()
    out["ms"] = plan_time / max(calls, 1) * 1e3  # type: ignore[assignment]
    return out  # type: ignore[return-value]


def main_grid(args: argparse.Namespace) -> None:
    """The RWARE / LBF table (see the module docstring)."""
    from sb3_qmix.planners import LbfPlanner, RandomPlanner, RwarePlanner

    env_id = args.env or GRID_ENVS[args.task]
    expert = RwarePlanner() if args.task == "rware" else LbfPlanner()
    items = "deliveries" if args.task == "rware" else "food collected"
    print(
        f"{env_id}, {args.episodes} episodes (seeds 0..{args.episodes - 1}); "
        f"{platform.processor() or platform.machine()}, {os.cpu_count()} cores, "
        f"torch CPU capability {torch.backends.cpu.get_cpu_capability()}\n"
    )
    print(f"| policy | team return (mean ± std) | {items} / episode | all food collected | collisions / episode ", end="")
    print("| predict ms |")
    print("|---|---|---|---|---|---|")
    for name, planner in (("random", RandomPlanner(seed=0)), (type(expert).__name__, expert)):
        res = evaluate_grid(args.task, env_id, planner, args.episodes, json.loads(args.env_kwargs))
        solved = f"{100 * res['solved'].mean():.0f}%" if args.task == "lbf" else "-"  # type: ignore[union-attr]
        print(
            f"| {name} | {res['return'].mean():.3f} ± {res['return'].std():.3f} | {res['items'].mean():.2f} | "  # type: ignore[union-attr]
            f"{solved} | {res['collisions'].mean():.2f} | {res['ms']:.2f} |",  # type: ignore[union-attr]
            flush=True,
        )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--task", choices=["simple_spread", "rware", "lbf"], default="simple_spread")
    parser.add_argument("--env", default=None, help="rware / lbf: the 'module:gym_id' to play (default: the tiny task)")
    parser.add_argument("--episodes", type=int, default=100)
    parser.add_argument("--n-agents", type=int, default=3)
    parser.add_argument("--max-cycles", type=int, default=25)
    parser.add_argument(
        "--env-kwargs", default="{}", help="rware / lbf: the gym id's keyword arguments as JSON, e.g. '{\"max_num_food\": 5}'"
    )
    parser.add_argument("--timing-envs", type=int, default=8)
    args = parser.parse_args()
    if args.task != "simple_spread":
        main_grid(args)
        return

    planners: dict[str, BasePlanner] = {
        "Hungarian, no velocity lead": HungarianPlanner(velocity_lead=False),
        "Hungarian, velocity lead": HungarianPlanner(velocity_lead=True),
        "A* (prioritised space-time)": AStarPlanner(),
        "A*, single-agent (paper: nearest landmark, blind to others)": AStarPlanner(coordinated=False),
    }
    policies: dict[str, tuple[Policy, BasePlanner | None]] = {"random": (random_policy, None)}
    policies.update({name: (planner_policy(planner), planner) for name, planner in planners.items()})

    print(
        f"simple_spread_v3 N={args.n_agents} max_cycles={args.max_cycles} local_ratio=0.5, "
        f"{args.episodes} episodes (seeds 0..{args.episodes - 1}); {platform.processor() or platform.machine()}, "
        f"{os.cpu_count()} cores\n"
    )
    timing_header = f"predict ms ({args.timing_envs} envs x {args.n_agents} agents)"
    print(f"| policy | team return (mean ± std) | collisions / episode | {timing_header} |")
    print("|---|---|---|---|")
    for name, (policy, maybe_planner) in policies.items():
        returns, collisions = evaluate(policy, args.episodes, args.n_agents, args.max_cycles)
        timing = "-"
        if maybe_planner is not None:
            timing = f"{planning_time_ms(maybe_planner, args.timing_envs, args.n_agents, args.max_cycles):.2f}"
        print(f"| {name} | {returns.mean():.2f} ± {returns.std():.2f} | {collisions.mean():.2f} | {timing} |", flush=True)


if __name__ == "__main__":
    main()
