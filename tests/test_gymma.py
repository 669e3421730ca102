"""Envs as they come: gymnasium multi-agent envs (RWARE, LBF), time limits, look-alikes, seeding."""

from __future__ import annotations

import warnings

import gymnasium as gym
import numpy as np
import pytest
from pettingzoo.test import parallel_api_test

from sb3_qmix import QMIX
from sb3_qmix.envs import ParallelEnvAdapter, make_ma_vec_env
from sb3_qmix.envs.adapter import find_episode_limit, is_parallel_env
from sb3_qmix.envs.grid_states import lbf_layout, rware_layout
from sb3_qmix.envs.gymma import GymmaParallelEnv, make_gymma
from sb3_qmix.envs.make import env_factory

pytest.importorskip("rware")
pytest.importorskip("lbforaging")

RWARE = "rware:rware-tiny-2ag-v2"
LBF = "lbforaging:Foraging-8x8-2p-2f-coop-v3"


def _run_to_end(adapter: ParallelEnvAdapter, seed: int = 0) -> tuple[int, bool, bool]:
    adapter.reset(seed=seed)
    for t in range(1, 10_000):
        _, _, terminated, truncated, _ = adapter.step(adapter.action_space.sample())
        if terminated or truncated:
            return t, terminated, truncated
    raise AssertionError("episode never ended")


def test_rware_builds_by_module_and_gym_id_with_env_kwargs():
    vec = make_ma_vec_env(RWARE, n_envs=2, seed=0, env_kwargs=dict(max_steps=30))
    adapter = vec.envs[0].env
    assert adapter.n_agents == 2 and adapter.n_actions == 5
    assert adapter.observation_space["obs"].shape == (2, 71)
    assert adapter.max_episode_length == 30  # read from Warehouse.max_steps, passed through env_kwargs
    assert adapter.parallel_env.metadata["name"] == "rware"
    obs = vec.reset()
    n_rows, n_cols, agents, layers = rware_layout(obs["state"][0], 2)
    assert (n_rows, n_cols) == (11, 10)
    warehouse = adapter.parallel_env.env.unwrapped
    assert [(a.x, a.y) for a in warehouse.agents] == [tuple(map(int, a[:2])) for a in agents]
    assert layers[1].sum() == len(warehouse.request_queue)  # requested shelves
    assert layers[3].sum() == len(warehouse.goals)


def test_rware_time_limit_is_a_truncation_though_the_env_says_done():
    raw = gym.make("rware-tiny-2ag-v2", max_steps=12, disable_env_checker=True)
    raw.reset(seed=0)
    for _ in range(12):
        _, _, done, truncated, _ = raw.step(raw.action_space.sample())
    assert done and not truncated  # what RWARE itself reports
    adapter = ParallelEnvAdapter(make_gymma(RWARE, max_steps=12))
    assert _run_to_end(adapter) == (12, False, True)


def test_rware_inactivity_cut_is_a_truncation():
    adapter = ParallelEnvAdapter(make_gymma(RWARE, max_steps=100, max_inactivity_steps=7))
    assert adapter.max_episode_length == 100  # the inactivity cut is not an episode length
    assert _run_to_end(adapter) == (7, False, True)


def test_gymnasium_time_limit_wrapper_truncates_first():
    adapter = ParallelEnvAdapter(make_gymma(RWARE, max_episode_steps=9))
    assert adapter.max_episode_length == 9
    assert _run_to_end(adapter) == (9, False, True)


def test_lbf_time_limit_truncates_and_collecting_all_food_terminates():
    adapter = ParallelEnvAdapter(make_gymma(LBF))
    assert adapter.max_episode_length == 50
    adapter.reset(seed=0)
    for _ in range(49):  # never load: the food stays
        _, _, terminated, truncated, _ = adapter.step(np.zeros(2, dtype=np.int64))
        assert not (terminated or truncated)
    _, _, terminated, truncated, _ = adapter.step(np.zeros(2, dtype=np.int64))
    assert (terminated, truncated) == (False, True)

    # On the last step, the last food collected: the task is finished, a real termination.
    parallel = make_gymma(LBF)
    adapter = ParallelEnvAdapter(parallel)
    adapter.reset(seed=1)
    env = parallel.env.unwrapped
    for _ in range(49):
        adapter.step(np.zeros(2, dtype=np.int64))
    env.field[:] = 0
    env.field[3, 3] = 1
    env.players[0].position, env.players[1].position = (3, 2), (3, 4)
    env._gen_valid_moves()
    _, reward, terminated, truncated, _ = adapter.step(np.array([5, 5]))  # both LOAD
    assert reward > 0 and (terminated, truncated) == (True, False)


def test_lbf_state_matches_full_sight_observation_and_reset_seed_replays():
    parallel = make_gymma(LBF)
    adapter = ParallelEnvAdapter(parallel)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # LBF's spawn depends on the last episode unless the wrapper fixes it
        obs, _ = adapter.reset(seed=5)
    assert adapter.ignores_seed is False
    n_rows, n_cols, foods, players = lbf_layout(obs["state"], 2)
    assert (n_rows, n_cols) == (8, 8)
    # full sight: agent 0 observes the foods then itself then the other player, as the state lists them
    np.testing.assert_array_equal(obs["obs"][0], np.concatenate([foods.reshape(-1), players.reshape(-1)]))
    for _ in range(20):
        adapter.step(adapter.action_space.sample())
    again, _ = adapter.reset(seed=5)
    np.testing.assert_array_equal(again["state"], obs["state"])


def test_gymma_passes_pettingzoo_parallel_api_test():
    parallel_api_test(make_gymma(LBF), num_cycles=60)


def test_env_factory_names_gym_ids_and_errors():
    assert callable(env_factory(RWARE)) and callable(env_factory("rware-tiny-2ag-v2"))
    with pytest.raises(ValueError, match="sb3_qmix\\[rware\\]|Cannot import"):
        env_factory("not_a_module_xyz:rware-tiny-2ag-v2")
    with pytest.raises(ValueError, match="Cannot import env factory"):
        env_factory("rware:no-such-env-v0")
    with pytest.raises(TypeError, match="Tuple observation"):
        GymmaParallelEnv(gym.make("CartPole-v1"))


def test_yaml_config_accepts_gymma_names_and_env_kwargs():
    from sb3_qmix.experiments.config import config_from_dict

    config = config_from_dict({"env": RWARE, "env_kwargs": {"max_steps": 40}, "n_envs": 1})
    assert config.env == RWARE and config.env_kwargs == {"max_steps": 40}
    config = config_from_dict({"env": LBF})
    assert config.env == LBF


def test_qmix_learns_a_few_steps_on_both_envs():
    for key, kwargs in ((RWARE, {"max_steps": 25}), (LBF, {})):
        model = QMIX("MlpPolicy", key, env_kwargs=kwargs, learning_starts=30, batch_size=2, seed=0,
                     policy_kwargs=dict(hidden_dim=16))  # fmt: skip
        assert model.max_episode_length == (25 if key == RWARE else 50)
        model.learn(total_timesteps=80)


# ---------------------------------------------------------------------------- look-alikes


class LookAlike:
    """The ParallelEnv interface without subclassing it (like POGEMA's PogemaParallel)."""

    def __init__(self, limit_in_config: bool = True, honour_seed: bool = True) -> None:
        self.possible_agents = ["a", "b"]
        self.agents: list[str] = []
        self.config = {"max_episode_steps": 7} if limit_in_config else {}
        self.honour_seed = honour_seed
        self._rng = np.random.default_rng(0)
        self._t = 0

    def observation_space(self, agent: str) -> gym.spaces.Box:
        return gym.spaces.Box(-1.0, 1.0, (3,), np.float32)

    def action_space(self, agent: str) -> gym.spaces.Discrete:
        return gym.spaces.Discrete(2)

    def _obs(self) -> dict[str, np.ndarray]:
        return {a: self._rng.uniform(-1, 1, 3).astype(np.float32) for a in self.agents}

    def reset(self, seed: int | None = None, options: dict | None = None):
        if seed is not None and self.honour_seed:
            self._rng = np.random.default_rng(seed)
        self.agents, self._t = list(self.possible_agents), 0
        return self._obs(), {a: {} for a in self.agents}

    def step(self, actions):
        self._t += 1
        cut = self._t >= 7
        obs = self._obs()
        agents = self.agents
        out = obs, {a: 1.0 for a in agents}, {a: False for a in agents}, {a: cut for a in agents}, {a: {} for a in agents}
        if cut:
            self.agents = []
        return out


def test_look_alike_is_accepted_by_adapter_make_ma_vec_env_and_qmix():
    env = LookAlike()
    assert is_parallel_env(env) and not is_parallel_env(ParallelEnvAdapter(LookAlike()))
    assert find_episode_limit(env) == 7  # from its config dict
    assert ParallelEnvAdapter(env).max_episode_length == 7
    vec = make_ma_vec_env(LookAlike(), seed=0)
    assert vec.observation_space["obs"].shape == (2, 3)
    model = QMIX("MlpPolicy", LookAlike(), learning_starts=10, batch_size=2, seed=0, policy_kwargs=dict(hidden_dim=8))
    assert model.max_episode_length == 7
    model.learn(total_timesteps=30)


def test_episode_limit_found_in_a_wrapped_envs_config_object():
    class GridConfig:  # like POGEMA: PogemaParallel.env.grid_config.max_episode_steps
        max_episode_steps = 64

    class Inner:
        grid_config = GridConfig()

    env = LookAlike(limit_in_config=False)
    env.env = Inner()
    assert find_episode_limit(env) == 64
    assert find_episode_limit(LookAlike(limit_in_config=False)) is None


def test_episode_limit_fallback_warns():
    with pytest.warns(UserWarning, match="declares no time limit"):
        model = QMIX("MlpPolicy", LookAlike(limit_in_config=False), learning_starts=10, seed=0)
    assert model.max_episode_length == 100


def test_env_ignoring_reset_seed_is_detected():
    adapter = ParallelEnvAdapter(LookAlike(honour_seed=False))
    with pytest.warns(UserWarning, match="ignores reset\\(seed=...\\)"):
        adapter.reset(seed=0)
    assert adapter.ignores_seed is True
    honest = ParallelEnvAdapter(LookAlike())
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        honest.reset(seed=0)
    assert honest.ignores_seed is False
