"""QMIX policies: a shared agent network, a mixer, their target copies and the optimizer."""

from __future__ import annotations

from typing import Any

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.policies import BasePolicy
from stable_baselines3.common.type_aliases import PyTorchObs, Schedule

from sb3_qmix.envs.entities import EntityLayout, validate_layout
from sb3_qmix.qmix.agents import AgentNetwork, AttnAgent, MlpAgent, RnnAgent
from sb3_qmix.qmix.mixers import make_mixer

MASKED_Q = -1e9  # utility given to unavailable actions before an argmax (finite: no NaN in gradients)


def masked_argmax(q: th.Tensor, mask: th.Tensor) -> th.Tensor:
    """Greedy action among available ones.

    :param q: ``(..., n_actions)`` utilities.
    :param mask: ``(..., n_actions)`` bool, True where available.
    :return: ``(...)`` int64 actions.
    """
    return q.masked_fill(~mask, MASKED_Q).argmax(dim=-1)


def random_available(mask: th.Tensor, generator: th.Generator | None = None) -> th.Tensor:
    """Uniformly random available action per row.

    :param mask: ``(..., n_actions)`` bool.
    :param generator: torch generator for reproducibility.
    :return: ``(...)`` int64 actions.
    """
    # argmax of uniform noise over the available entries: uniform among them, cheaper than multinomial.
    noise = th.rand(mask.shape, generator=generator, device=mask.device)
    return noise.masked_fill(~mask, -1.0).argmax(dim=-1)


class QMIXPolicy(BasePolicy):
    """Agent network + mixer (and targets) for QMIX over the adapter's Dict observations.

    :param observation_space: ``Dict(obs, state, action_mask)`` from :class:`~sb3_qmix.envs.ParallelEnvAdapter`.
    :param action_space: ``MultiDiscrete([n_actions] * n_agents)``.
    :param lr_schedule: learning rate schedule.
    :param hidden_dim: agent network width (EPyMARL: 64).
    :param mixer: ``"qmix"`` or ``"vdn"``.
    :param mixer_embed_dim: QMIX mixing width (EPyMARL: 32).
    :param hypernet_dim: QMIX hypernetwork width (EPyMARL: 64).
    :param optimizer_class: optimizer (Adam: pymarl2 found it matters most).
    :param optimizer_kwargs: optimizer keyword arguments.
    :param agent_kwargs: extra keyword arguments of the agent network class.
    """

    agent_class: type[AgentNetwork] = MlpAgent

    def __init__(
        self,
        observation_space: spaces.Dict,
        action_space: spaces.MultiDiscrete,
        lr_schedule: Schedule,
        hidden_dim: int = 64,
        mixer: str = "qmix",
        mixer_embed_dim: int = 32,
        hypernet_dim: int = 64,
        optimizer_class: type[th.optim.Optimizer] = th.optim.Adam,
        optimizer_kwargs: dict[str, Any] | None = None,
        **agent_kwargs: Any,
    ) -> None:
        super().__init__(
            observation_space,
            action_space,
            optimizer_class=optimizer_class,
            optimizer_kwargs=optimizer_kwargs,
            normalize_images=False,
        )
        self.n_agents, self.obs_dim = observation_space["obs"].shape
        self.n_actions = int(action_space.nvec[0])
        self.state_dim = int(observation_space["state"].shape[0])
        self.hidden_dim, self.mixer_kind = hidden_dim, mixer
        self.mixer_embed_dim, self.hypernet_dim = mixer_embed_dim, hypernet_dim
        self.agent_kwargs = agent_kwargs
        self.agent_net = self.make_agent()
        self.agent_net_target = self.make_agent()
        self.mixer = make_mixer(mixer, self.n_agents, self.state_dim, mixer_embed_dim, hypernet_dim)
        self.mixer_target = make_mixer(mixer, self.n_agents, self.state_dim, mixer_embed_dim, hypernet_dim)
        self.agent_net_target.load_state_dict(self.agent_net.state_dict())
        self.mixer_target.load_state_dict(self.mixer.state_dict())
        self.agent_net_target.requires_grad_(False)
        self.mixer_target.requires_grad_(False)
        self.agent_net_target.train(False)
        self.mixer_target.train(False)
        params = list(self.agent_net.parameters()) + list(self.mixer.parameters())
        self.optimizer = self.optimizer_class(params, lr=lr_schedule(1), **self.optimizer_kwargs)

    def set_training_mode(self, mode: bool) -> None:
        """Train/eval mode of the online networks (the targets always stay in eval mode)."""
        self.agent_net.train(mode)
        self.mixer.train(mode)
        self.training = mode

    def make_agent(self) -> AgentNetwork:
        """Build one agent network of this policy's class."""
        return self.agent_class(self.obs_dim, self.n_agents, self.n_actions, hidden_dim=self.hidden_dim, **self.agent_kwargs)

    @property
    def recurrent(self) -> bool:
        """Whether the agent network carries a hidden state between steps."""
        return self.agent_net.recurrent

    def online_parameters(self) -> list[th.nn.Parameter]:
        """Parameters the optimizer trains (agent network and mixer)."""
        return list(self.agent_net.parameters()) + list(self.mixer.parameters())

    def target_parameters(self) -> list[th.nn.Parameter]:
        """Target copies, in the same order as :meth:`online_parameters`."""
        return list(self.agent_net_target.parameters()) + list(self.mixer_target.parameters())

    def act(
        self,
        obs: th.Tensor,
        mask: th.Tensor,
        hidden: th.Tensor | None,
        epsilon: float = 0.0,
        generator: th.Generator | None = None,
    ) -> tuple[th.Tensor, th.Tensor | None, th.Tensor]:
        """Epsilon-greedy joint action, per agent over available actions only.

        :param obs: ``(B, n_agents, obs_dim)``.
        :param mask: ``(B, n_agents, n_actions)`` bool.
        :param hidden: ``(B, n_agents, state_size)`` or ``None``.
        :param epsilon: probability that each agent acts uniformly at random.
        :param generator: torch generator for the exploration draws.
        :return: actions ``(B, n_agents)``, next hidden state, utilities ``(B, n_agents, n_actions)``.
        """
        actions, hidden, q, _ = self.act_with_features(obs, mask, hidden, epsilon, generator)
        return actions, hidden, q

    def act_with_features(
        self,
        obs: th.Tensor,
        mask: th.Tensor,
        hidden: th.Tensor | None,
        epsilon: float = 0.0,
        generator: th.Generator | None = None,
    ) -> tuple[th.Tensor, th.Tensor | None, th.Tensor, th.Tensor]:
        """:meth:`act`, also returning the agent features ``(B, n_agents, F)`` the utilities came from."""
        features, hidden = self.agent_net.features(obs, hidden)
        q = self.agent_net.q_layer(features)
        actions = masked_argmax(q, mask)
        if epsilon > 0.0:
            explore = th.rand(actions.shape, generator=generator, device=actions.device) < epsilon
            actions = th.where(explore, random_available(mask, generator), actions)
        return actions, hidden, q, features

    def initial_hidden(
        self, state: np.ndarray | th.Tensor | None, batch_size: int, episode_start: np.ndarray | None = None
    ) -> th.Tensor | None:
        """The hidden state to act from: the caller's ``state``, zeros where none or where an episode starts.

        :param state: ``(B, n_agents, H)`` (or one env's ``(n_agents, H)``) from the last call, or ``None``.
        :param batch_size: ``B``.
        :param episode_start: ``(B,)`` True where an episode starts.
        :return: ``(B, n_agents, H)``, or ``None`` for a feed-forward agent.
        """
        if not self.recurrent:
            return None
        if state is None:
            return self.agent_net.initial_state(batch_size)
        hidden = th.as_tensor(state, dtype=th.float32, device=self.device)
        hidden = hidden.unsqueeze(0) if hidden.dim() == 2 else hidden  # one env's (n_agents, H)
        if episode_start is not None:
            starts = th.as_tensor(np.asarray(episode_start, dtype=bool).reshape(-1), device=self.device)
            hidden = hidden * (~starts).float().view(-1, 1, 1)
        return hidden

    def predict(  # type: ignore[override]
        self,
        observation: dict[str, np.ndarray],
        state: np.ndarray | None = None,
        episode_start: np.ndarray | None = None,
        deterministic: bool = False,
    ) -> tuple[np.ndarray, np.ndarray | None]:
        """Greedy joint actions, carrying a recurrent agent's hidden state like ``RecurrentPPO`` does.

        The same actions as ``QMIX.predict(..., deterministic=True)`` for the same ``state``; use
        ``QMIX.predict`` for exploration and PettingZoo ``{agent: obs}`` dicts.

        :param observation: the adapter's Dict observation, batched or for one env.
        :param state: hidden state returned by the last call (``None``: zeros).
        :param episode_start: ``(n_envs,)`` True where an episode starts (its state is zeroed).
        :param deterministic: unused: the policy is greedy (QMIX's exploration is epsilon-greedy).
        :return: actions ``(n_envs, n_agents)`` (``(n_agents,)`` for one env) and the next hidden
            state (``None`` for feed-forward agents).
        """
        if not self.recurrent:
            return super().predict(observation, state, episode_start, deterministic)  # type: ignore[return-value]
        self.set_training_mode(False)
        obs_tensor, vectorized = self.obs_to_tensor(observation)
        assert isinstance(obs_tensor, dict)
        obs, mask = obs_tensor["obs"], obs_tensor["action_mask"].bool()
        hidden = self.initial_hidden(state, obs.shape[0], episode_start)
        with th.no_grad():
            actions, hidden, _ = self.act(obs, mask, hidden)
        actions_np, next_state = actions.cpu().numpy(), hidden.cpu().numpy()  # type: ignore[union-attr]
        if not vectorized:
            actions_np, next_state = actions_np[0], next_state[0]
        return actions_np, next_state

    def _predict(self, observation: PyTorchObs, deterministic: bool = True) -> th.Tensor:
        assert isinstance(observation, dict)
        actions, _, _ = self.act(observation["obs"], observation["action_mask"].bool(), None)
        return actions

    def forward(self, observation: PyTorchObs, deterministic: bool = True) -> th.Tensor:
        return self._predict(observation, deterministic)

    def _get_constructor_parameters(self) -> dict[str, Any]:
        data = super()._get_constructor_parameters()
        data.update(
            hidden_dim=self.hidden_dim,
            mixer=self.mixer_kind,
            mixer_embed_dim=self.mixer_embed_dim,
            hypernet_dim=self.hypernet_dim,
            optimizer_class=self.optimizer_class,
            optimizer_kwargs=self.optimizer_kwargs,
            lr_schedule=self._dummy_schedule,
            **self.agent_kwargs,
        )
        return data


class MlpPolicy(QMIXPolicy):
    """Feed-forward agent network (EPyMARL's default QMIX agent)."""

    agent_class = MlpAgent


class RnnPolicy(QMIXPolicy):
    """GRU agent of the QMIX paper; ``policy_kwargs=dict(rnn_type="lstm")`` for the LSTM variant.

    :param rnn_type: ``"gru"`` (default) or ``"lstm"``.
    """

    agent_class = RnnAgent

    def __init__(self, *args: Any, rnn_type: str = "gru", **kwargs: Any) -> None:
        super().__init__(*args, rnn_type=rnn_type, **kwargs)


class AttnPolicy(QMIXPolicy):
    """Self-attention over the entities of each agent's own observation (see :class:`~sb3_qmix.qmix.agents.AttnAgent`).

    :param entity_layout: groups ``(name, count, size)``; taken from the env when the algorithm builds it.
    :param embed_dim: token width.
    :param n_heads: attention heads.
    :param n_layers: encoder layers.
    """

    agent_class = AttnAgent

    def __init__(
        self,
        *args: Any,
        entity_layout: EntityLayout | None = None,
        embed_dim: int = 32,
        n_heads: int = 4,
        n_layers: int = 1,
        **kwargs: Any,
    ) -> None:
        obs_dim = args[0]["obs"].shape[1] if args else kwargs["observation_space"]["obs"].shape[1]
        layout = validate_layout(entity_layout, obs_dim) if entity_layout is not None else None
        super().__init__(*args, entity_layout=layout, embed_dim=embed_dim, n_heads=n_heads, n_layers=n_layers, **kwargs)
