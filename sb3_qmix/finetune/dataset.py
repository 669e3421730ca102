"""Expert rollouts -> JSONL records of planning prompt and answer, for fine-tuning an LLM planner.

Each line is one environment step::

    {"prompt": "<PlanningPrompt text>", "answer": "agent 1: 2\\nagent 2: 4\\nagent 3: 0",
     "actions": [2, 4, 0], "action_mask": [[1, 1, 1, 1, 1], ...], "obs": [[...], ...],
     "n_agents": 3, "n_landmarks": 3, "n_actions": 5, "task": "simple_spread", "format": "pp1"}

``prompt`` and ``answer`` are exactly what :class:`~sb3_qmix.planners.LLMPlanner` asks and
parses (the paper's dataset ``{(F(o_t), a_t)}``, with ``F`` the prompt function); ``obs`` is
kept so a dataset can be re-rendered with another prompt later.

In allocation mode (``mode="allocate"``) a record holds the
:class:`~sb3_qmix.planners.allocation.AllocationPrompt` and the optimal (Hungarian) allocation
of the state instead of the expert's moves::

    {"prompt": "...", "answer": "agent 1: 3\nagent 2: 1\nagent 3: 2", "allocation": [2, 0, 1],
     "obs": [[...], ...], "n_agents": 3, "n_landmarks": 3, "task": "simple_spread",
     "mode": "allocate", "format": "ap2", "prompt_config": {"scale": 100.0, "ranked": true, "facts": false}}
"""

from __future__ import annotations

import json
import os
from collections.abc import Iterable, Iterator
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
from stable_baselines3.common.vec_env import DummyVecEnv, VecEnv

from sb3_qmix.planners.allocation import AllocationPrompt
from sb3_qmix.planners.base import BasePlanner
from sb3_qmix.planners.greedy import hungarian_assignment
from sb3_qmix.planners.prompts import PlanningPrompt
from sb3_qmix.planners.tasks import TaskAdapter, get_task

MODES = ("actions", "allocate")


def _as_vec_env(env: Any, n_envs: int, seed: int, env_kwargs: dict[str, Any] | None) -> VecEnv:
    """Accept an env name, a PettingZoo ParallelEnv, a ParallelEnvAdapter or an SB3 VecEnv."""
    from sb3_qmix.envs import ParallelEnvAdapter, make_ma_vec_env

    if isinstance(env, VecEnv):
        return env
    if isinstance(env, str):
        return make_ma_vec_env(env, n_envs=n_envs, seed=seed, env_kwargs=env_kwargs)
    if isinstance(env, gym.Env):
        vec = DummyVecEnv([lambda: env])
    elif hasattr(env, "possible_agents"):
        adapter = ParallelEnvAdapter(env)
        vec = DummyVecEnv([lambda: adapter])
    else:
        raise TypeError(
            f"collect_expert_dataset needs an env name, a PettingZoo ParallelEnv, a ParallelEnvAdapter or an SB3 "
            f"VecEnv of them, got {type(env).__name__}."
        )
    vec.seed(seed)
    return vec


def make_record(
    prompt: PlanningPrompt, task: TaskAdapter, obs: np.ndarray, action_mask: np.ndarray, actions: np.ndarray
) -> dict[str, Any]:
    """One dataset record for one environment step.

    :param prompt: the prompt format
    :param task: the task adapter that reads the observation
    :param obs: per-agent observations, shape (n_agents, obs_dim)
    :param action_mask: available actions, shape (n_agents, n_actions)
    :param actions: the expert's joint action, shape (n_agents,)
    :return: the record (JSON-serialisable)
    """
    view = task.parse(np.asarray(obs)[None])
    n_actions = int(np.asarray(action_mask).shape[-1])
    rendered = prompt.render(view, 0, n_actions)
    actions = np.asarray(actions, dtype=np.int64)
    return {
        "prompt": rendered.text,
        "answer": prompt.format_answer(actions),
        "actions": actions.tolist(),
        "action_mask": np.asarray(action_mask, dtype=np.int64).tolist(),
        "obs": np.round(np.asarray(obs, dtype=np.float64), 6).tolist(),
        "n_agents": int(view.n_agents),
        "n_landmarks": int(view.landmark_pos.shape[1]),
        "n_actions": n_actions,
        "task": task.name,
        "mode": "actions",
        "format": prompt.version,
    }


def make_allocation_record(prompt: AllocationPrompt, task: TaskAdapter, obs: np.ndarray) -> dict[str, Any]:
    """One allocation-mode record: the allocation prompt and the optimal (Hungarian) allocation.

    :param prompt: the allocation prompt format
    :param task: the task adapter that reads the observation
    :param obs: per-agent observations, shape (n_agents, obs_dim)
    :return: the record (JSON-serialisable)
    """
    view = task.parse(np.asarray(obs)[None])
    allocation = hungarian_assignment(view.agent_pos, view.landmark_pos)[0]
    return {
        "prompt": prompt.render(view, 0).text,
        "answer": prompt.format_answer(allocation),
        "allocation": allocation.tolist(),
        "obs": np.round(np.asarray(obs, dtype=np.float64), 6).tolist(),
        "n_agents": int(view.n_agents),
        "n_landmarks": int(view.landmark_pos.shape[1]),
        "task": task.name,
        "mode": "allocate",
        "format": prompt.version,
        "prompt_config": prompt.config(),  # so finetune_planner rebuilds the same prompt (e.g. facts=True)
    }


def collect_expert_dataset(
    env: Any = "simple_spread_v3",
    planner: BasePlanner | None = None,
    n_samples: int = 1000,
    path: str | os.PathLike = "expert_dataset.jsonl",
    seed: int = 0,
    *,
    mode: str = "actions",
    prompt: PlanningPrompt | AllocationPrompt | None = None,
    explore: float = 0.1,
    n_envs: int = 1,
    env_kwargs: dict[str, Any] | None = None,
    progress: bool = True,
) -> Path:
    """Roll out an expert and write one prompt/answer record per environment step.

    :param env: an env name (``"simple_spread_v3"``, built with ``env_kwargs``), a PettingZoo
        ParallelEnv, a :class:`~sb3_qmix.envs.ParallelEnvAdapter` or an SB3 VecEnv of them
    :param planner: the expert; :class:`~sb3_qmix.planners.AStarPlanner` for the env's task
        when None
    :param n_samples: number of records (environment steps) to write
    :param path: the JSONL file to write (replaced)
    :param seed: seeds the environments and the exploration
    :param mode: ``"actions"``: records of the expert's joint action under
        :class:`~sb3_qmix.planners.PlanningPrompt`; ``"allocate"``: records of the optimal
        (Hungarian) allocation of each state under
        :class:`~sb3_qmix.planners.allocation.AllocationPrompt` (the expert only drives the env)
    :param prompt: the prompt format; the planner's own (``planner.prompt``, if of this mode)
        or the mode's default prompt when None
    :param explore: probability that an agent executes a random available action instead of
        the expert's, while the record keeps the expert's label; a learner asks the expert in
        states the expert itself would not visit, so the dataset should cover some of them
    :param n_envs: environments stepped together (only for an env name)
    :param env_kwargs: keyword arguments of the env factory (e.g. ``{"N": 3}``)
    :param progress: show a progress bar
    :return: ``path``
    """
    from tqdm.auto import tqdm

    from sb3_qmix.planners.astar import AStarPlanner

    if n_samples < 1:
        raise ValueError(f"n_samples must be >= 1, got {n_samples}")
    if not 0.0 <= explore <= 1.0:
        raise ValueError(f"explore must be in [0, 1], got {explore}")
    vec = _as_vec_env(env, n_envs, seed, env_kwargs)
    try:
        task = get_task(vec)
    except ValueError:
        task = planner.task if planner is not None else get_task("simple_spread")
    if mode not in MODES:
        raise ValueError(f"mode must be one of {MODES}, got {mode!r}")
    planner = planner if planner is not None else AStarPlanner(task=task)
    prompt = _record_prompt(prompt, planner, mode)
    rng = np.random.default_rng(seed)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    written = 0
    obs: Any = vec.reset()  # the adapter's Dict observation, batched
    with open(path, "w", encoding="utf-8") as out, tqdm(total=n_samples, desc="expert records", disable=not progress) as bar:
        while written < n_samples:
            actions, _ = planner.predict(obs, deterministic=True)
            for e in range(min(vec.num_envs, n_samples - written)):
                out.write(json.dumps(_step_record(mode, prompt, task, obs, actions, e)) + "\n")
                written += 1
                bar.update()
            obs, _, _, _ = vec.step(_explored(actions, obs["action_mask"], explore, rng))
    return path


def _record_prompt(prompt: Any, planner: BasePlanner, mode: str) -> PlanningPrompt | AllocationPrompt:
    """The records' prompt: as given, else (None) the planner's own if it is of this mode, else the mode's default."""
    if prompt is None:
        own = getattr(planner, "prompt", None)
        prompt = own if getattr(own, "mode", None) == mode else (PlanningPrompt() if mode == "actions" else AllocationPrompt())
    if getattr(prompt, "mode", "actions") != mode:
        raise ValueError(f"prompt {type(prompt).__name__} is for mode={prompt.mode!r}, not mode={mode!r}")
    return prompt


def _step_record(mode: str, prompt: Any, task: TaskAdapter, obs: Any, actions: np.ndarray, e: int) -> dict[str, Any]:
    """The record of environment ``e``'s state: the optimal allocation, or the expert's joint action."""
    if mode == "allocate":
        return make_allocation_record(prompt, task, obs["obs"][e])
    return make_record(prompt, task, obs["obs"][e], obs["action_mask"][e], actions[e])


def _explored(actions: np.ndarray, action_mask: np.ndarray, explore: float, rng: np.random.Generator) -> np.ndarray:
    """The actions executed: the expert's, each agent's replaced by a random available one with probability ``explore``."""
    executed = np.array(actions, copy=True)
    mask = action_mask.astype(bool)
    flip = rng.random(executed.shape) < explore
    for e, i in zip(*np.nonzero(flip), strict=True):
        executed[e, i] = rng.choice(np.flatnonzero(mask[e, i]))
    return executed


def read_dataset(path_or_records: str | os.PathLike | Iterable[dict[str, Any]]) -> list[dict[str, Any]]:
    """Load records written by :func:`collect_expert_dataset`.

    :param path_or_records: a JSONL file, or records already in memory
    :return: the records
    :raises ValueError: naming the first line that is not a record with ``prompt`` and ``answer``
    """
    if isinstance(path_or_records, (str, os.PathLike)):
        records = list(_read_jsonl(Path(path_or_records)))
    else:
        records = list(path_or_records)
    for i, record in enumerate(records):
        if not isinstance(record, dict) or not {"prompt", "answer", "n_agents"} <= set(record):
            raise ValueError(
                f"record {i} is not a planner record (needs 'prompt', 'answer', 'n_agents'); "
                "write datasets with sb3_qmix.finetune.collect_expert_dataset."
            )
    return records


def _read_jsonl(path: Path) -> Iterator[dict[str, Any]]:
    with open(path, encoding="utf-8") as lines:
        for number, line in enumerate(lines, 1):
            if line.strip():
                try:
                    yield json.loads(line)
                except json.JSONDecodeError as err:
                    raise ValueError(f"{path}:{number} is not JSON ({err.msg})") from None
