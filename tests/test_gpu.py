"""``device="cuda"`` end to end: learning, acting, save/load across devices, the ensemble, the LLM planner in bf16.

Every test is marked ``gpu`` and skipped where no CUDA device is visible, so CI never needs a GPU.
Run them on a GPU machine with ``pytest -m gpu tests/test_gpu.py``.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch as th

from sb3_qmix import QMIX, ExpertExplorationCallback
from sb3_qmix.envs import make_ma_vec_env
from sb3_qmix.planners import AStarPlanner

pytestmark = [
    pytest.mark.gpu,
    pytest.mark.skipif(not th.cuda.is_available(), reason="no CUDA device visible (torch.cuda.is_available() is False)"),
]

TINY = dict(hidden_dim=16)
FAST = dict(learning_starts=50, batch_size=4, buffer_size=1_000, target_update_interval=50, policy_kwargs=TINY)
POLICIES = ["MlpPolicy", "RnnPolicy", "AttnPolicy"]


def spread(n_envs: int = 2, seed: int = 0):
    return make_ma_vec_env("simple_spread_v3", n_envs=n_envs, seed=seed, env_kwargs=dict(N=2, max_cycles=10))


def _devices(module: th.nn.Module) -> set[str]:
    return {t.device.type for t in list(module.parameters()) + list(module.buffers())}


@pytest.mark.parametrize("policy", POLICIES)
def test_learn_and_predict_on_cuda(policy):
    model = QMIX(policy, spread(), seed=0, device="cuda", **FAST)
    assert model.device.type == "cuda"
    assert _devices(model.policy) == {"cuda"}
    model.learn(300)
    assert model._n_updates > 0
    batch = model.replay_buffer.sample(4)
    assert batch.obs.device.type == batch.actions.device.type == batch.filled.device.type == "cuda"
    obs = model.get_env().reset()
    actions, state = model.predict(obs, deterministic=True)
    assert isinstance(actions, np.ndarray) and actions.shape == (2, 2)
    if model.policy.recurrent:
        assert isinstance(state, np.ndarray)
        model.predict(obs, state=state, episode_start=np.array([True, False]))


@pytest.mark.parametrize("policy", POLICIES)
def test_save_on_cuda_load_on_cpu_and_back(policy, tmp_path):
    model = QMIX(policy, spread(), seed=1, device="cuda", **FAST)
    model.learn(200)
    obs = model.get_env().reset()
    obs_t = th.as_tensor(obs["obs"], device="cuda")
    with th.no_grad():
        q_cuda = model.policy.agent_net(obs_t)[0].cpu()
    model.save(tmp_path / "model.zip")

    on_cpu = QMIX.load(tmp_path / "model.zip", env=spread(), device="cpu")
    assert _devices(on_cpu.policy) == {"cpu"}
    with th.no_grad():
        th.testing.assert_close(on_cpu.policy.agent_net(obs_t.cpu())[0], q_cuda, rtol=1e-4, atol=1e-5)
    on_cpu.learn(100, reset_num_timesteps=False)  # the optimizer state moved too
    on_cpu.save(tmp_path / "cpu.zip")

    back = QMIX.load(tmp_path / "cpu.zip", env=spread(), device="cuda")
    assert _devices(back.policy) == {"cuda"}
    with th.no_grad():
        q_back = back.policy.agent_net(obs_t)[0].cpu()
        th.testing.assert_close(q_back, on_cpu.policy.agent_net(obs_t.cpu())[0], rtol=1e-4, atol=1e-5)
    back.learn(100, reset_num_timesteps=False)


def test_ensemble_and_expert_on_cuda(tmp_path):
    model = QMIX("AttnPolicy", spread(), seed=0, device="cuda", ensemble_size=3, **FAST)
    assert model.ensemble is not None and _devices(model.ensemble) == {"cuda"}
    callback = ExpertExplorationCallback(AStarPlanner(), target_query_rate=0.2, warmup_steps=0, max_query_fraction=1.0)
    model.learn(300, callback=callback)
    obs = model.get_env().reset()
    uncertainty = model.predict_uncertainty(obs)
    assert isinstance(uncertainty, np.ndarray) and uncertainty.shape == (2,) and np.isfinite(uncertainty).all()
    assert model.replay_buffer.expert.any()  # the expert acted and its steps were stored
    model.save(tmp_path / "ens.zip")
    loaded = QMIX.load(tmp_path / "ens.zip", env=spread(), device="cpu")
    np.testing.assert_allclose(loaded.predict_uncertainty(obs), uncertainty, rtol=1e-3, atol=1e-5)


def test_llm_planner_in_bf16_on_cuda():
    pytest.importorskip("transformers")
    from sb3_qmix.planners.llm import LLMPlanner, tiny_random_llm

    model, tokenizer = tiny_random_llm(seed=0)
    planner = LLMPlanner(model, tokenizer, device="cuda", dtype="bfloat16", seed=0)
    assert planner.device.type == "cuda" and planner.dtype == th.bfloat16
    env = spread(n_envs=3)
    obs = env.reset()
    logits = planner.action_logits(obs)
    assert logits.shape == (3, 2, 5) and np.isfinite(logits).all()
    greedy, _ = planner.predict(obs, deterministic=True)
    assert greedy.shape == (3, 2)
    np.testing.assert_array_equal(greedy, logits.argmax(-1))
    # Sampling draws from the planner's seeded CPU generator: the same seed, the same actions.
    planners = [LLMPlanner(model, tokenizer, device="cuda", dtype="bfloat16", seed=7) for _ in range(2)]
    draws = [p.predict(obs, deterministic=False)[0] for p in planners]
    np.testing.assert_array_equal(draws[0], draws[1])
    # bf16 on the GPU stays close to float32 on the CPU (the same seeded weights, a separate copy:
    # a ready model is moved and cast in place).
    model32, tokenizer32 = tiny_random_llm(seed=0)
    reference = LLMPlanner(model32, tokenizer32, device="cpu", dtype="float32", seed=0).action_logits(obs)
    np.testing.assert_allclose(logits, reference, atol=0.1 * (1 + np.abs(reference).max()))
