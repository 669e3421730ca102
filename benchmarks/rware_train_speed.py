"""Training speed of QMIX on RWARE: updates, env steps/s and the cost of one update, for long episodes.

    python benchmarks/rware_train_speed.py                                  # 1M steps, VecRware x 16, MlpPolicy
    python benchmarks/rware_train_speed.py --total-timesteps 200000 --original --n-envs 1   # rware itself
    python benchmarks/rware_train_speed.py --set sequence_length=500        # whole 500-step episodes
    python benchmarks/rware_train_speed.py --expert                         # + ExpertExplorationCallback(RwarePlanner())

RWARE's episodes last 500 steps. QMIX stores them as windows of ``sequence_length`` steps (default
100) and makes one update of ``batch_size`` windows per window collected, so the number of updates
follows env steps: 10,000 updates per 1M env steps at the defaults. The run trains one process on
one torch thread and prints where its time went: the env's ``step`` (the VecEnv's own time), the
updates (``QMIX.train``) and the rest (acting, the ensemble's uncertainty, storing, the callback).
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

import torch as th
from common import parse_overrides
from stable_baselines3.common.vec_env import VecEnvWrapper

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from sb3_qmix import QMIX, ExpertExplorationCallback  # noqa: E402
from sb3_qmix.envs import make_ma_vec_env  # noqa: E402


class TimedVecEnv(VecEnvWrapper):
    """Counts the wall seconds spent inside the wrapped VecEnv's ``step``."""

    def __init__(self, venv: Any) -> None:
        super().__init__(venv)
        self.seconds = 0.0

    def reset(self) -> Any:
        return self.venv.reset()

    def step_wait(self) -> Any:
        start = time.perf_counter()
        out = self.venv.step_wait()
        self.seconds += time.perf_counter() - start
        return out


def timed_train(model: QMIX) -> dict[str, float]:
    """Wrap ``model.train`` to add up its wall and CPU seconds; :return: the running totals."""
    totals = {"wall": 0.0, "cpu": 0.0, "calls": 0}
    train = model.train

    def wrapper(gradient_steps: int, batch_size: int = 32) -> None:
        wall, cpu = time.perf_counter(), time.process_time()
        train(gradient_steps, batch_size)
        totals["wall"] += time.perf_counter() - wall
        totals["cpu"] += time.process_time() - cpu
        totals["calls"] += 1

    model.train = wrapper  # type: ignore[method-assign]
    return totals


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--env", default="rware:rware-tiny-2ag-v2")
    parser.add_argument("--total-timesteps", type=int, default=1_000_000)
    parser.add_argument("--n-envs", type=int, default=16)
    parser.add_argument("--policy", default="MlpPolicy")
    parser.add_argument("--original", action="store_true", help="step rware itself (vectorized=False), not VecRware")
    parser.add_argument("--expert", action="store_true", help="add ExpertExplorationCallback(RwarePlanner()), ensemble 5")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--set", nargs="*", default=[], metavar="KEY=VALUE", help="QMIX keyword arguments")
    parser.add_argument("--json", default=None, help="also write the figures to this file")
    args = parser.parse_args()
    th.set_num_threads(1)

    env = make_ma_vec_env(args.env, n_envs=args.n_envs, seed=args.seed, vectorized=False if args.original else None)
    timed_env = TimedVecEnv(env)
    kwargs: dict[str, Any] = dict(gamma=0.99, seed=args.seed)
    if args.expert:
        kwargs["ensemble_size"] = 5
    kwargs.update(parse_overrides(args.set))
    model = QMIX(args.policy, timed_env, **kwargs)
    train = timed_train(model)
    callback = None
    if args.expert:
        from sb3_qmix.planners import RwarePlanner

        callback = ExpertExplorationCallback(RwarePlanner())
    start_wall, start_cpu = time.perf_counter(), time.process_time()
    model.learn(args.total_timesteps, callback=callback)
    wall, cpu = time.perf_counter() - start_wall, time.process_time() - start_cpu
    updates = int(model._n_updates)
    out = {
        "env": args.env,
        "port": not args.original,
        "n_envs": args.n_envs,
        "policy": args.policy,
        "expert": args.expert,
        "qmix": {k: v for k, v in kwargs.items() if isinstance(v, (int, float, str, bool, type(None)))},
        "sequence_length": model.sequence_length,
        "batch_size": model.batch_size,
        "env_steps": int(model.num_timesteps),
        "updates": updates,
        "wall_s": round(wall, 1),
        "cpu_s": round(cpu, 1),
        "env_steps_per_s": round(model.num_timesteps / wall),
        "ms_per_update_wall": round(1e3 * train["wall"] / max(updates, 1), 1),
        "ms_per_update_cpu": round(1e3 * train["cpu"] / max(updates, 1), 1),
        "share_updates": round(train["wall"] / wall, 3),
        "share_env_step": round(timed_env.seconds / wall, 3),
        "share_rest": round(1 - (train["wall"] + timed_env.seconds) / wall, 3),
        "cpu_capability": th.backends.cpu.get_cpu_capability(),
        "processor": platform.processor() or platform.machine(),
        "load_average_after": [round(x, 2) for x in os.getloadavg()],
        "torch_threads": th.get_num_threads(),
    }
    if callback is not None:
        out["expert_steps"] = int(callback.n_expert_steps)
        out["planner_s"] = round(callback.planner_seconds, 1)
    print(json.dumps(out, indent=1))
    if args.json:
        Path(args.json).write_text(json.dumps(out, indent=1))


if __name__ == "__main__":
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    main()
