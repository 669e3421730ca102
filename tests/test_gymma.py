"""Envs as they come: gymnasium multi-agent envs (RWARE, LBF), time limits, look-alikes, seeding."""

from __future__ import annotations

import os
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
    vec = make_ma_vec_env(RWARE, n_envs=2, seed=0, env_kwargs=dict(max_steps=30), vectorized=False)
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
    with pytest.raises(ValueError, match="'rware' registers no gymnasium env 'no-such-env-v0'"):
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


# ---------------------------------------------------------------------------- eval GIFs with the grid experts

RED = (220, 30, 30)  # sb3_qmix.experiments.rendering.EXPERT_COLOUR


@pytest.fixture(scope="module")
def rgb_rendering():
    """Skip when this machine cannot draw RWARE / LBF frames (no display and no EGL) or write GIFs."""
    pytest.importorskip("PIL")
    env = make_gymma(LBF, render_mode="rgb_array")
    env.reset(seed=0)
    try:
        frame = env.render()
    except RuntimeError as exc:
        pytest.skip(f"no rgb_array rendering here: {exc}")
    finally:
        env.close()
    assert isinstance(frame, np.ndarray) and frame.ndim == 3 and frame.std() > 0


def _tiny_model(tmp_path_factory, key: str, env_kwargs: dict, n_envs: int | None = None) -> str:
    """A QMIX with a 2-mixer ensemble (a non-zero uncertainty) after 200 steps, saved in a folder of its own."""
    path = tmp_path_factory.mktemp("model") / "model.zip"
    model = QMIX("MlpPolicy", key, env_kwargs=env_kwargs, learning_starts=100, buffer_size=2000, ensemble_size=2,
                 policy_kwargs=dict(hidden_dim=8), seed=0, n_envs=n_envs)  # fmt: skip
    model.learn(200)
    model.save(path)
    return str(path)


@pytest.fixture(scope="module")
def lbf_model(tmp_path_factory):
    # One field, the setting the eval test's threshold was tuned on (VecLbf replays the original's episodes).
    return _tiny_model(tmp_path_factory, LBF, {}, n_envs=1)


@pytest.fixture(scope="module")
def rware_run(tmp_path_factory):
    """A model in a run folder whose config.yaml records the env (as the benchmark runner's do)."""
    path = _tiny_model(tmp_path_factory, RWARE, {"max_steps": 30})
    with open(os.path.join(os.path.dirname(path), "config.yaml"), "w") as file:
        file.write(f"name: tiny\nenv: {RWARE}\nenv_kwargs: {{max_steps: 30}}\npolicy: MlpPolicy\n")
    return path


def _threshold(path: str, key: str, env_kwargs: dict, steps: int) -> float:
    """Halfway from the median to the top of the uncertainty in the model's own episode: the expert takes some steps.

    (Not the median: the states the expert leads to are new to these tiny models, so from there it would take all.)
    """
    model = QMIX.load(path)
    env = make_ma_vec_env(key, n_envs=1, seed=10_000, env_kwargs=env_kwargs)
    obs, values = env.reset(), []
    for _ in range(steps):
        values.append(float(model.predict_uncertainty(obs)[0]))
        obs, *_ = env.step(model.predict(obs, deterministic=True)[0])
    return float(np.median(values) + max(values)) / 2


def _check_gif(out: str, gif, key: str, env_kwargs: dict) -> list[int]:
    """The GIF has the printed frames, the env's own first frame under the caption, red borders on the expert's steps."""
    from PIL import Image

    from sb3_qmix.experiments.rendering import caption_height

    line = next(line for line in out.splitlines() if line.startswith("wrote "))
    n_frames = int(line.split(": ")[1].split(" frames")[0])
    marked = [int(s) for s in line.split("expert steps [")[1].split("]")[0].split(", ")] if "steps [" in line else []
    assert 0 < len(marked) < n_frames - 1, f"the expert should act at some steps, not all: {line}"
    env = make_gymma(key, render_mode="rgb_array", **env_kwargs)
    ParallelEnvAdapter(env).reset(seed=10_000)
    arena = env.render()  # the first frame, before any action
    env.close()
    image = Image.open(gif)
    assert image.n_frames == n_frames
    band = caption_height(arena.shape[0])
    assert image.size == (arena.shape[1], arena.shape[0] + band)
    first = np.asarray(image.convert("RGB"), dtype=np.int16)[band:]
    inner = (slice(8, -8), slice(8, -8))  # inside the expert border
    assert np.abs(first[inner] - arena[inner]).mean() < 4, "the GIF's first frame is the env's (up to GIF colours)"
    for index in range(n_frames - 1):
        image.seek(index)
        corner = image.convert("RGB").getpixel((image.width - 2, image.height - 2))
        assert (corner == RED) == (index in marked), f"frame {index}: border {corner}, expert steps {marked}"
    return marked


def test_eval_renders_lbf_with_the_lbf_expert_marked(rgb_rendering, lbf_model, tmp_path, capsys):
    from sb3_qmix.cli import main

    threshold = _threshold(lbf_model, LBF, {}, 50)
    gif = tmp_path / "lbf.gif"
    code = main(["eval", lbf_model, "--env", LBF, "--episodes", "1", "--render", str(gif), "--expert", "lbf",
                 "--threshold", str(threshold)])  # fmt: skip
    out = capsys.readouterr().out
    assert code == 0, out
    assert f"episodes of {LBF}" in out and "QMIX + lbf expert above uncertainty" in out
    assert "percentiles 50/80/90" in out
    _check_gif(out, gif, LBF, {})


def test_eval_renders_rware_from_the_run_config_with_the_rware_expert(rgb_rendering, rware_run, tmp_path, capsys):
    from sb3_qmix.cli import main

    threshold = _threshold(rware_run, RWARE, {"max_steps": 30}, 30)
    gif = tmp_path / "rware.gif"
    code = main(["eval", rware_run, "--episodes", "1", "--render", str(gif), "--render-steps", "20",
                 "--expert", "rware", "--threshold", str(threshold)])  # fmt: skip  # no --env: config.yaml says
    out = capsys.readouterr().out
    assert code == 0, out
    assert "config.yaml)" in out and f"episodes of {RWARE}" in out
    assert "wrote " in out and ": 21 frames" in out  # 20 steps of the 30 and the state after them
    _check_gif(out, gif, RWARE, {"max_steps": 30})


def test_eval_without_env_or_run_config_and_with_a_planner_for_another_env(lbf_model, tmp_path, capsys):
    from sb3_qmix.cli import main

    assert main(["eval", lbf_model, "--episodes", "1"]) == 0, "a model built by name records its env"
    assert f"env {LBF} (from the model)" in capsys.readouterr().out
    unnamed = QMIX.load(lbf_model)
    unnamed.env_name = None  # as a model built from a ready env
    unnamed.save(tmp_path / "unnamed.zip")
    assert main(["eval", str(tmp_path / "unnamed.zip")]) == 2  # simple_spread_v3, the default, does not fit
    err = capsys.readouterr().err
    assert "--env as in training" in err and "no config.yaml next to it" in err
    for expert, hint in (("rware", "RwarePlanner needs a RwareTask"), ("astar", "grid planner")):
        assert main(["eval", lbf_model, "--env", LBF, "--expert", expert, "--threshold", "0"]) == 2
        err = capsys.readouterr().err
        assert f"--expert {expert} cannot plan for {LBF}" in err and hint in err


def test_rgb_array_render_without_egl_says_what_to_install(monkeypatch):
    env = make_gymma(LBF, render_mode="rgb_array")
    env.reset(seed=0)
    # a render that fails inside pyglet, as pyglet does when libEGL is missing
    where = os.path.join(os.sep, "site-packages", "pyglet", "lib.py")
    namespace: dict = {}
    exec(compile("def render(mode):\n    raise ImportError('Library \"EGL\" not found.')\n", where, "exec"), namespace)
    monkeypatch.setattr(env.env.unwrapped, "render", namespace["render"])
    monkeypatch.delenv("DISPLAY", raising=False)
    with pytest.raises(RuntimeError, match=r"Library \"EGL\" not found.*apt-get install libegl1.*xvfb-run"):
        env.render()

    def broken(mode):
        raise ValueError("a bug of the env's own")

    monkeypatch.setattr(env.env.unwrapped, "render", broken)
    with pytest.raises(ValueError, match="own"):  # not pyglet's: passed on as it is
        env.render()
