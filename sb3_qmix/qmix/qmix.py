"""QMIX (Rashid et al., 2018) as a Stable-Baselines3 off-policy algorithm."""

from __future__ import annotations

import io
import pathlib
import warnings
from collections.abc import Callable
from typing import Any, ClassVar, TypeVar

import numpy as np
import torch as th
from gymnasium import spaces
from pettingzoo.utils.env import AECEnv, ParallelEnv
from stable_baselines3.common.buffers import ReplayBuffer
from stable_baselines3.common.monitor import Monitor
from stable_baselines3.common.off_policy_algorithm import OffPolicyAlgorithm
from stable_baselines3.common.policies import BasePolicy
from stable_baselines3.common.running_mean_std import RunningMeanStd
from stable_baselines3.common.type_aliases import (
    GymEnv,
    MaybeCallback,
    RolloutReturn,
    Schedule,
    TrainFreq,
    TrainFrequencyUnit,
)
from stable_baselines3.common.utils import LinearSchedule, polyak_update
from stable_baselines3.common.vec_env import DummyVecEnv, VecEnv

from sb3_qmix.common.buffers import EpisodeReplayBuffer
from sb3_qmix.deprecation import UNSET, renamed
from sb3_qmix.envs.adapter import ParallelEnvAdapter, is_parallel_env
from sb3_qmix.envs.make import env_from_name
from sb3_qmix.qmix.action_gap import action_gap, near_tie_score
from sb3_qmix.qmix.agent_dicts import check_team_shape, from_agent_dict
from sb3_qmix.qmix.ensemble import MixerEnsemble
from sb3_qmix.qmix.ensemble_training import build_ensemble, ensemble_std, train_ensemble_step
from sb3_qmix.qmix.heads import HeadEnsemble
from sb3_qmix.qmix.margin import large_margin_loss
from sb3_qmix.qmix.policies import AttnPolicy, MlpPolicy, QMIXPolicy, RnnPolicy, masked_argmax
from sb3_qmix.qmix.returns import lambda_returns

SelfQMIX = TypeVar("SelfQMIX", bound="QMIX")

# expert_hook(obs, actions, uncertainty) -> (actions to execute (n_envs, n_agents), used expert (n_envs,) bool)
ExpertHook = Callable[[dict[str, np.ndarray], np.ndarray, np.ndarray], tuple[np.ndarray, np.ndarray]]

DEFAULT_EPISODE_LENGTH = 100  # slot length when the env declares no time limit
MAX_DEFAULT_SEQUENCE = 100  # longer episodes are learnt from as windows of this many steps by default


def _is_pettingzoo(env: Any) -> bool:
    return isinstance(env, AECEnv) or is_parallel_env(env)  # look-alikes of ParallelEnv too


class QMIX(OffPolicyAlgorithm):
    """QMIX: monotonic value factorisation for cooperative multi-agent RL.

    Each agent picks ``argmax_a Q_i(o_i, a)`` with one shared agent network (one-hot id input);
    the mixer combines the chosen utilities with the global state into ``Q_tot`` and the team
    is trained end to end on the TD error of ``Q_tot``. Learning uses whole episodes from an
    :class:`~sb3_qmix.common.buffers.EpisodeReplayBuffer` (needed by recurrent agents; the
    others train on the same batches).

    Paper: https://arxiv.org/abs/1803.11485. Defaults start from EPyMARL's QMIX (Adam, 32-episode
    batches, one update per episode, double Q, grad clip 10, reward scaling) with what measured
    better on simple_spread in ``benchmarks/spread.py``: ``gamma=0.9`` (as JaxMARL uses on MPE),
    TD(0.6) targets (pymarl2), ``learning_rate=1e-3`` and a target update every 2,000 env steps.

    :param policy: ``"MlpPolicy"``, ``"RnnPolicy"``, ``"AttnPolicy"`` or a :class:`QMIXPolicy` subclass.
    :param env: a VecEnv of :class:`~sb3_qmix.envs.ParallelEnvAdapter`, one adapter, a PettingZoo
        ``ParallelEnv``, or an env name for :func:`~sb3_qmix.envs.make_ma_vec_env` (e.g. ``"simple_spread_v3"``).
    :param learning_rate: Adam learning rate (constant or schedule).
    :param buffer_size: replay capacity in transitions (episodes held: ``buffer_size // max_episode_length``).
    :param learning_starts: env steps of uniformly random (available) actions before learning starts.
    :param batch_size: episodes per minibatch (EPyMARL: 32).
    :param tau: target update coefficient applied every ``target_update_interval`` steps (1: hard copy).
    :param gamma: discount factor.
    :param train_freq: train every ``train_freq`` steps, or ``(n, "episode")``: ``gradient_steps``
        updates per ``n`` stored sequences (an episode, or a window of a longer one). With several
        envs, or episodes cut into windows, the envs are stepped ``n * sequence_length`` vector
        steps between two trainings, which then make ``gradient_steps`` updates per ``n``
        sequences stored meanwhile: the update-to-data ratio of one env, also where episodes end
        early (one update per episode by default, as with one env).
    :param gradient_steps: gradient steps after each rollout (-1: as many as env steps collected).
    :param target_update_interval: env steps between target updates.
    :param exploration_fraction: fraction of training over which epsilon decays.
    :param exploration_initial_eps: initial epsilon.
    :param exploration_final_eps: final epsilon.
    :param max_grad_norm: gradient clipping norm (``None``: no clipping, as in SB3).
    :param mixer: ``"qmix"`` (monotonic hypernetwork mixer) or ``"vdn"`` (sum); kept as ``mixer_kind``
        (the mixer module itself is ``policy.mixer``).
    :param double_q: pick next actions with the online network, evaluate them with the target.
    :param normalize_reward: divide rewards by their running std in the TD target (EPyMARL also
        subtracts the mean; dividing only keeps the sign of the rewards and the meaning of a zero
        return); predictions and logged returns stay in env units.
    :param td_lambda: TD(lambda) targets over the sampled episodes (0: one-step; pymarl2 uses ~0.6).
    :param ensemble_size: ``K`` bootstrapped mixers beside the main one (:mod:`sb3_qmix.qmix.ensemble`)
        whose std of ``Q_tot`` at the greedy joint action is ``last_uncertainty`` (1: no ensemble, no cost).
        They train on detached agent utilities with their own optimizer, so the main update is unchanged.
    :param ensemble_type: ``"mixers"`` (:class:`~sb3_qmix.qmix.ensemble.MixerEnsemble`: ``K`` mixers over
        the main utilities, which can disagree only about mixing) or ``"heads"``
        (:class:`~sb3_qmix.qmix.heads.HeadEnsemble`: ``K`` bootstrapped Q heads on the agent network's
        features, each with its own mixer, which can disagree about the agents' own values).
    :param ensemble_kwargs: keyword arguments of the ensemble class
        (``embed_dim``, ``hypernet_dim``, ``batch_size``, ``optimizer_kwargs``, ...; by default the
        policy's widths and optimizer, and an eighth of ``batch_size`` episodes per member and update).
    :param margin_loss_weight: weight ``lambda`` of DQfD's large-margin loss (Hester et al., 2018) on the
        agent utilities of steps whose expert joint action ``a_E`` is known (the expert played it, or
        advised it on the learner's own step), ``max_a [Q_i(o, a) + l(a_E, a)] - Q_i(o, a_E)`` (0: off).
        :class:`~sb3_qmix.expert.ExpertExplorationCallback` sets it while it trains.
    :param margin: the margin ``l(a_E, a)`` for ``a != a_E`` (DQfD: 0.8), in the units the
        utilities are trained in (rewards divided by their running std when ``normalize_reward``).
    :param max_episode_length: the env's episode length; read from its time limit when ``None``.
    :param sequence_length: steps per stored sequence. Episodes longer than this are stored and
        learnt from as consecutive windows of this length, each bootstrapping from the next one's
        first state (``None``: the episode length, at most 100). Minibatches are ``batch_size``
        sequences, so a 500-step RWARE episode costs a fifth of a whole-episode update per window.
    :param burn_in: steps of the previous window that a recurrent agent replays, without loss, to
        warm its hidden state up at the start of a window (R2D2's burn-in; ``None``: a quarter of
        ``sequence_length`` for recurrent policies when episodes are cut into windows, else 0).
    :param n_envs: number of envs when ``env`` is a name (an error otherwise: a built env has its own
        count); default 8 for the vectorized simple_spread, else 1.
    :param env_kwargs: keyword arguments for the env when ``env`` is a name (an error otherwise).
    :param vectorized: when ``env`` is a name, use its batched numpy port (default wherever one covers
        the env: :class:`~sb3_qmix.envs.VecSimpleSpread` for ``"simple_spread_v3"`` / ``"simple_spread_v4"``,
        :class:`~sb3_qmix.envs.VecRware` for ``"rware:..."`` ids, :class:`~sb3_qmix.envs.VecLbf` for
        ``"lbforaging:..."`` ids; the same dynamics as the originals,
        checked step by step, with all envs stepped as one numpy batch).
    :param replay_buffer_kwargs: extra keyword arguments for the replay buffer.
    :param stats_window_size: episodes averaged in ``rollout/ep_rew_mean``.
    :param tensorboard_log: TensorBoard log folder.
    :param policy_kwargs: policy keyword arguments (e.g. ``dict(hidden_dim=64, rnn_type="lstm")``).
    :param verbose: 0 silent, 1 info, 2 debug.
    :param seed: random seed.
    :param device: torch device.
    :param _init_setup_model: build the networks now (False when loading).
    :param expert_margin: deprecated name of ``margin_loss_weight``.
    :param expert_margin_gap: deprecated name of ``margin``.
    """

    policy_aliases: ClassVar[dict[str, type[BasePolicy]]] = {
        "MlpPolicy": MlpPolicy,
        "RnnPolicy": RnnPolicy,
        "AttnPolicy": AttnPolicy,
    }
    policy: QMIXPolicy
    replay_buffer: EpisodeReplayBuffer

    def __init__(
        self,
        policy: str | type[QMIXPolicy],
        env: GymEnv | ParallelEnv | str,
        learning_rate: float | Schedule = 1e-3,
        buffer_size: int = 125_000,
        learning_starts: int = 1_000,
        batch_size: int = 32,
        tau: float = 1.0,
        gamma: float = 0.9,
        train_freq: int | tuple[int, str] = (1, "episode"),
        gradient_steps: int = 1,
        target_update_interval: int = 2_000,
        exploration_fraction: float = 0.25,
        exploration_initial_eps: float = 1.0,
        exploration_final_eps: float = 0.05,
        max_grad_norm: float | None = 10.0,
        mixer: str = "qmix",
        double_q: bool = True,
        normalize_reward: bool = True,
        td_lambda: float = 0.6,
        ensemble_size: int = 1,
        ensemble_type: str = "mixers",
        ensemble_kwargs: dict[str, Any] | None = None,
        margin_loss_weight: float = 0.0,
        margin: float = 0.8,
        max_episode_length: int | None = None,
        sequence_length: int | None = None,
        burn_in: int | None = None,
        n_envs: int | None = None,
        env_kwargs: dict[str, Any] | None = None,
        vectorized: bool | None = None,
        replay_buffer_kwargs: dict[str, Any] | None = None,
        stats_window_size: int = 100,
        tensorboard_log: str | None = None,
        policy_kwargs: dict[str, Any] | None = None,
        verbose: int = 0,
        seed: int | None = None,
        device: th.device | str = "auto",
        _init_setup_model: bool = True,
        expert_margin: Any = UNSET,
        expert_margin_gap: Any = UNSET,
    ) -> None:
        env = self._resolve_env(env, n_envs, seed, env_kwargs, vectorized)
        self._check_update_options(max_grad_norm, mixer)
        policy = self._policy_class(policy)
        super().__init__(
            policy, env, learning_rate, buffer_size, learning_starts, batch_size, tau, gamma, train_freq,  # type: ignore[arg-type]
            gradient_steps, replay_buffer_class=EpisodeReplayBuffer, replay_buffer_kwargs=dict(replay_buffer_kwargs or {}),
            policy_kwargs=dict(policy_kwargs or {}),  # copied: _setup_model adds entries
            stats_window_size=stats_window_size, tensorboard_log=tensorboard_log, verbose=verbose, device=device, seed=seed,
            sde_support=False, support_multi_env=True, supported_action_spaces=(spaces.MultiDiscrete,),
        )  # fmt: skip
        self.exploration_initial_eps = exploration_initial_eps
        self.exploration_final_eps = exploration_final_eps
        self.exploration_fraction = exploration_fraction
        self.target_update_interval = target_update_interval
        self.max_grad_norm = max_grad_norm
        self.mixer_kind = mixer
        self.double_q = double_q
        self.normalize_reward = normalize_reward
        self._set_learning_options(td_lambda, ensemble_size, ensemble_type, ensemble_kwargs)
        # renamed() warns at its caller's caller: called here, the warning points at the user's line
        self._set_margin_loss(
            renamed(expert_margin, "expert_margin", margin_loss_weight, "margin_loss_weight"),
            renamed(expert_margin_gap, "expert_margin_gap", margin, "margin"),
        )
        self._set_sequences(max_episode_length, sequence_length, burn_in)
        self._init_run_state()
        if _init_setup_model:
            self._setup_model()

    # -- the constructor's steps ---------------------------------------------------------

    def _resolve_env(
        self,
        env: GymEnv | ParallelEnv | str,
        n_envs: int | None,
        seed: int | None,
        env_kwargs: dict[str, Any] | None,
        vectorized: bool | None,
    ) -> GymEnv | ParallelEnv:
        """Build the env from its name (with ``n_envs``, ``env_kwargs``, ``vectorized``) and remember the name.

        :return: the env built from its name, or ``env`` as given
        :raises ValueError: when those options come with a built env
        """
        #: the env's name and keyword arguments when it was given by name (saved with the model, so that
        #: ``sb3-qmix eval`` and ``QMIX.load(path, env=model.env_name)`` find it again); else ``None``
        self.env_name: str | None = env if isinstance(env, str) else None
        self.env_kwargs: dict[str, Any] | None = dict(env_kwargs or {}) if isinstance(env, str) else None
        if isinstance(env, str):
            return env_from_name(env, n_envs, seed, env_kwargs, vectorized)
        if n_envs is not None or env_kwargs is not None or vectorized is not None:
            raise ValueError(
                "n_envs, env_kwargs and vectorized only apply when env is a name, got a built env "
                f"({type(env).__name__}). Fix: drop them, or pass the env's name (e.g. 'simple_spread_v3')."
            )
        return env

    @staticmethod
    def _check_update_options(max_grad_norm: float | None, mixer: str) -> None:
        """:raises ValueError: for a ``max_grad_norm`` that is not > 0 or ``None``, or an unknown ``mixer``"""
        if max_grad_norm is not None and not max_grad_norm > 0:
            raise ValueError(f"max_grad_norm must be > 0 or None (no clipping), got {max_grad_norm}.")
        if mixer not in ("qmix", "vdn"):
            raise ValueError(f"Unknown mixer {mixer!r}. Fix: use 'qmix' or 'vdn'.")

    def _policy_class(self, policy: str | type[QMIXPolicy]) -> type[QMIXPolicy]:
        """:return: the policy class of an alias of :attr:`policy_aliases`, or ``policy`` as given

        :raises ValueError: for an unknown alias
        """
        if isinstance(policy, str):
            # Resolve the alias here: SB3 rejects the name "MlpPolicy" for Dict observations.
            if policy not in self.policy_aliases:
                raise ValueError(f"Unknown policy {policy!r}. Fix: use one of {sorted(self.policy_aliases)}.")
            policy = self.policy_aliases[policy]  # type: ignore[assignment]
        return policy  # type: ignore[return-value]

    def _set_learning_options(
        self, td_lambda: float, ensemble_size: int, ensemble_type: str, ensemble_kwargs: dict[str, Any] | None
    ) -> None:
        """Check and keep the TD(lambda) and ensemble options (see the class docstring)."""
        if not 0.0 <= td_lambda <= 1.0:
            raise ValueError(f"td_lambda must be in [0, 1], got {td_lambda}.")
        self.td_lambda = td_lambda
        if int(ensemble_size) != ensemble_size or ensemble_size < 1:
            raise ValueError(f"ensemble_size must be an integer >= 1, got {ensemble_size}. Fix: 1 (off) or e.g. 5.")
        self.ensemble_size = int(ensemble_size)
        if ensemble_type not in ("mixers", "heads"):
            raise ValueError(f"Unknown ensemble_type {ensemble_type!r}. Fix: use 'mixers' or 'heads'.")
        self.ensemble_type = ensemble_type
        self.ensemble_kwargs = dict(ensemble_kwargs or {})

    def _set_margin_loss(self, margin_loss_weight: float, margin: float) -> None:
        """Check and keep the weight and the margin of DQfD's large-margin loss."""
        if margin_loss_weight < 0 or margin < 0:
            raise ValueError(f"margin_loss_weight and margin must be >= 0, got {margin_loss_weight}, {margin}.")
        self.margin_loss_weight = margin_loss_weight
        self.margin = margin

    def _set_sequences(self, max_episode_length: int | None, sequence_length: int | None, burn_in: int | None) -> None:
        """Check and keep the episode, window and burn-in lengths (``None``: set from the env in ``_setup_model``)."""
        self.max_episode_length = max_episode_length
        for name, value, low in (("sequence_length", sequence_length, 1), ("burn_in", burn_in, 0)):
            if value is not None and (int(value) != value or value < low):
                raise ValueError(f"{name} must be an integer >= {low} or None, got {value}.")
        self.sequence_length = sequence_length
        self.burn_in = burn_in

    def _init_run_state(self) -> None:
        """Start what acting and learning fill in as they go (the ensemble is built by ``_setup_model``)."""
        self.ensemble: MixerEnsemble | HeadEnsemble | None = None
        # Called at every acting step while learning (see _sample_action); None: the agent acts alone.
        self.expert_hook: ExpertHook | None = None
        #: what ``last_uncertainty`` measures: ``"ensemble_std"`` (the ensemble's std of Q_tot) or
        #: ``"action_gap"`` (``1 / gap`` of the learner's nearest tie; no ensemble needed)
        self.gate_signal = "ensemble_std"
        self.last_uncertainty: np.ndarray | None = None  # (n_envs,) ensemble std at the last acting step
        self.exploration_rate = self.exploration_initial_eps
        self._n_calls = 0
        self.agent_names: list[str] | None = None
        self._hidden: th.Tensor | None = None  # acting hidden state of recurrent agents, (n_envs, n_agents, H)

    @property
    def expert_margin(self) -> float:
        """Deprecated name of :attr:`margin_loss_weight` (DQfD's loss weight, not its margin)."""
        warnings.warn("QMIX.expert_margin is deprecated: use QMIX.margin_loss_weight.", DeprecationWarning, stacklevel=2)
        return self.margin_loss_weight

    @expert_margin.setter
    def expert_margin(self, value: float) -> None:
        warnings.warn("QMIX.expert_margin is deprecated: use QMIX.margin_loss_weight.", DeprecationWarning, stacklevel=2)
        self.margin_loss_weight = value

    @property
    def expert_margin_gap(self) -> float:
        """Deprecated name of :attr:`margin` (DQfD's margin)."""
        warnings.warn("QMIX.expert_margin_gap is deprecated: use QMIX.margin.", DeprecationWarning, stacklevel=2)
        return self.margin

    @expert_margin_gap.setter
    def expert_margin_gap(self, value: float) -> None:
        warnings.warn("QMIX.expert_margin_gap is deprecated: use QMIX.margin.", DeprecationWarning, stacklevel=2)
        self.margin = value

    @property
    def mixer(self) -> str:
        """Deprecated name of :attr:`mixer_kind` (easy to confuse with the module ``policy.mixer``)."""
        warnings.warn(
            "QMIX.mixer is deprecated: the mixer's kind is QMIX.mixer_kind, the module is QMIX.policy.mixer.",
            DeprecationWarning,
            stacklevel=2,
        )
        return self.mixer_kind

    # ------------------------------------------------------------------ setup
    @staticmethod
    def _wrap_env(env: GymEnv, verbose: int = 0, monitor_wrapper: bool = True) -> VecEnv:
        """Wrap like SB3 does, first turning a PettingZoo env into a :class:`ParallelEnvAdapter`."""
        if _is_pettingzoo(env):
            if isinstance(env, AECEnv):
                raise TypeError(
                    f"QMIX needs a PettingZoo ParallelEnv, got the AEC env {type(env).__name__}. Fix: use the "
                    "module's `parallel_env()` or `pettingzoo.utils.conversions.aec_to_parallel(env)`."
                )
            adapter = ParallelEnvAdapter(env)
            return DummyVecEnv([lambda: Monitor(adapter)])
        return OffPolicyAlgorithm._wrap_env(env, verbose, monitor_wrapper)

    def _check_spaces(self) -> None:
        space = self.observation_space
        if not (isinstance(space, spaces.Dict) and {"obs", "state", "action_mask"} <= set(space.spaces)):
            raise TypeError(
                f"QMIX needs the multi-agent Dict observation (obs, state, action_mask), got {space}. "
                "Fix: wrap the PettingZoo env with sb3_qmix.envs.ParallelEnvAdapter or build it with make_ma_vec_env."
            )
        nvec = np.asarray(self.action_space.nvec)  # type: ignore[attr-defined]
        if nvec.ndim != 1 or len(set(nvec.tolist())) != 1 or nvec.shape[0] != space["obs"].shape[0]:
            raise TypeError(f"Action space {self.action_space} must be MultiDiscrete([n_actions] * n_agents).")

    def _env_attr(self, name: str) -> Any:
        if self.env is None:
            return None
        try:
            return self.env.get_attr(name, indices=[0])[0]
        except AttributeError:
            return None

    def _setup_model(self) -> None:
        legacy_mixer = self.__dict__.pop("mixer", None)  # saved before the rename to mixer_kind
        for old, new in (("expert_margin", "margin_loss_weight"), ("expert_margin_gap", "margin")):  # (old saves)
            if old in self.__dict__:
                setattr(self, new, self.__dict__.pop(old))
        if isinstance(legacy_mixer, str):
            self.mixer_kind = legacy_mixer
        self._check_spaces()
        if self._vec_normalize_env is not None:
            raise TypeError(
                "VecNormalize is not supported: it cannot normalise the team Dict observation consistently. "
                "Fix: remove VecNormalize; QMIX(normalize_reward=True) scales rewards itself."
            )
        if self.max_episode_length is None:
            self.max_episode_length = self._env_attr("max_episode_length")
            if not self.max_episode_length:
                warnings.warn(
                    f"The env declares no time limit (no max_cycles, max_steps, max_episode_steps, spec or config "
                    f"entry), so QMIX's episode slots hold {DEFAULT_EPISODE_LENGTH} steps. Fix: pass "
                    "QMIX(max_episode_length=...) with the env's episode length.",
                    stacklevel=2,
                )
                self.max_episode_length = DEFAULT_EPISODE_LENGTH
        if self.agent_names is None:
            self.agent_names = self._env_attr("possible_agents")
        if getattr(self, "agent_obs_dims", None) is None and self.env is not None:
            dims = self._env_attr("agent_obs_dims")  # (ParallelEnvAdapter; the vectorized ports are homogeneous)
            n_agents, obs_dim = self.observation_space["obs"].shape  # type: ignore[index]
            self.agent_obs_dims = list(dims) if dims is not None else [int(obs_dim)] * int(n_agents)
        if issubclass(self.policy_class, AttnPolicy) and "entity_layout" not in self.policy_kwargs:
            layout = self._env_attr("entity_layout")
            if layout is not None:
                self.policy_kwargs["entity_layout"] = layout
        self._setup_sequences()
        self.replay_buffer_kwargs.setdefault("max_episode_length", self.sequence_length)
        self.replay_buffer_kwargs.setdefault("burn_in", self.burn_in)
        if self.ensemble_size > 1:
            self.replay_buffer_kwargs.setdefault("n_bootstrap", self.ensemble_size)
            self.replay_buffer_kwargs.setdefault("bootstrap_seed", self.seed)
        self.policy_kwargs["mixer"] = self.mixer_kind
        super()._setup_model()
        self._setup_ensemble()
        self._convert_episodic_train_freq()
        self.exploration_schedule = LinearSchedule(
            self.exploration_initial_eps, self.exploration_final_eps, self.exploration_fraction
        )
        if getattr(self, "reward_rms", None) is None:  # a loaded model keeps its saved reward statistics
            self.reward_rms = RunningMeanStd(shape=())
        self._hidden = None

    def _setup_sequences(self) -> None:
        """Resolve ``sequence_length`` and ``burn_in`` against the episode length and the policy."""
        assert self.max_episode_length is not None
        episode = int(self.max_episode_length)
        if getattr(self, "sequence_length", None) is None:  # (also models saved before windows existed)
            self.sequence_length = min(episode, MAX_DEFAULT_SEQUENCE)
        self.sequence_length = int(self.sequence_length)
        if getattr(self, "burn_in", None) is None:
            cut = self.sequence_length < episode
            self.burn_in = self.sequence_length // 4 if cut and issubclass(self.policy_class, RnnPolicy) else 0
        if self.burn_in >= self.sequence_length:
            raise ValueError(
                f"burn_in ({self.burn_in}) must be below sequence_length ({self.sequence_length}). "
                "Fix: a burn-in of about a quarter of the window, or a longer sequence_length."
            )

    def _setup_ensemble(self) -> None:
        self.ensemble = None
        if self.ensemble_size > 1:
            overrides = dict(lr=self.lr_schedule(1), seed=self.seed, **self.ensemble_kwargs)
            kind = getattr(self, "ensemble_type", "mixers")
            self.ensemble = build_ensemble(kind, self.ensemble_size, self.policy, self.batch_size, overrides).to(self.device)

    def _convert_episodic_train_freq(self) -> None:
        # SB3 cannot count episodes across several envs, nor windows of one: express the same ratio in
        # vector steps, one sequence_length per stored sequence.
        assert isinstance(self.train_freq, TrainFreq)
        windows = self.sequence_length < (self.max_episode_length or 0)
        if (self.n_envs > 1 or windows) and self.train_freq.unit == TrainFrequencyUnit.EPISODE:
            per_round = self.train_freq.frequency
            self.train_freq = TrainFreq(per_round * self.sequence_length, TrainFrequencyUnit.STEP)
            if self.gradient_steps > 0:
                # Updates are then counted from the sequences each rollout stored (_count_stored_sequences):
                # one env's ratio even where episodes end before sequence_length steps.
                self._sequences_per_round: int | None = per_round
                self._sequences_seen = self._sequence_credit = 0

    def _count_stored_sequences(self) -> None:
        """Credit the sequences stored by the last rollout, once learning has started (as SB3 trains)."""
        if getattr(self, "_sequences_per_round", None) is None:
            return
        stored = self.replay_buffer.n_sequences_stored
        new = stored - self._sequences_seen if stored >= self._sequences_seen else stored  # (a new buffer counts anew)
        self._sequences_seen = stored
        if self.num_timesteps > self.learning_starts:
            self._sequence_credit += new

    def _due_updates(self, gradient_steps: int) -> int:
        """The updates this ``train`` call makes: ``gradient_steps``, or those the stored sequences earned."""
        per_round = getattr(self, "_sequences_per_round", None)
        if per_round is None:
            return gradient_steps
        rounds, self._sequence_credit = divmod(self._sequence_credit, per_round)
        return rounds * self.gradient_steps

    def _setup_learn(
        self,
        total_timesteps: int,
        callback: MaybeCallback = None,
        reset_num_timesteps: bool = True,
        tb_log_name: str = "run",
        progress_bar: bool = False,
    ) -> tuple[int, Any]:
        result = super()._setup_learn(total_timesteps, callback, reset_num_timesteps, tb_log_name, progress_bar)
        if reset_num_timesteps or self._hidden is None:
            self._hidden = self.policy.agent_net.initial_state(self.n_envs) if self.policy.recurrent else None
        self.last_uncertainty = np.zeros(self.n_envs, dtype=np.float32)  # stays 0 without an ensemble
        return result

    # ------------------------------------------------------------------ acting
    def _obs_tensors(self, observation: dict[str, np.ndarray]) -> tuple[th.Tensor, th.Tensor]:
        obs = th.as_tensor(observation["obs"], dtype=th.float32, device=self.device)
        mask = th.as_tensor(observation["action_mask"], device=self.device).bool()
        return obs, mask

    def _sample_action(self, learning_starts: int, action_noise: Any = None, n_envs: int = 1) -> tuple[np.ndarray, np.ndarray]:
        """Epsilon-greedy joint actions for all envs (uniform over available actions while warming up).

        With an ensemble, ``last_uncertainty`` is updated from the same forward pass. With an
        ``expert_hook`` (like ``action_noise``, an exploration hook; an
        :class:`~sb3_qmix.expert.ExpertExplorationCallback` installs one), the hook gets
        ``(observation, actions, uncertainty)`` and returns the joint actions to execute and a
        ``(n_envs,)`` bool of the envs whose actions came from the expert; the flags are stored
        with the transition (``replay_buffer.expert``).
        """
        assert self._last_obs is not None and isinstance(self._last_obs, dict)
        epsilon = 1.0 if self.num_timesteps < learning_starts else self.exploration_rate
        obs, mask = self._obs_tensors(self._last_obs)
        with th.no_grad():
            actions, self._hidden, q, features = self.policy.act_with_features(obs, mask, self._hidden, epsilon)
            if getattr(self, "gate_signal", "ensemble_std") == "action_gap":  # (set by ExpertExplorationCallback)
                gap = action_gap(q, mask) * self._q_unit()  # env reward units, as the ensemble's std
                self.last_uncertainty = near_tie_score(gap).cpu().numpy().astype(np.float32)
                self.logger.record_mean("expert/uncertainty_mean", float(self.last_uncertainty.mean()))
            elif self.ensemble is not None:
                self.last_uncertainty = self._uncertainty_from(q, features, mask, self._last_obs["state"])
                self.logger.record_mean("expert/uncertainty_mean", float(self.last_uncertainty.mean()))
        actions_np = actions.cpu().numpy()
        if self.expert_hook is not None:
            actions_np = self._apply_expert_hook(actions_np)
        return actions_np, actions_np

    def _apply_expert_hook(self, actions: np.ndarray) -> np.ndarray:
        assert self.expert_hook is not None and isinstance(self._last_obs, dict)
        uncertainty = self.last_uncertainty if self.last_uncertainty is not None else np.zeros(self.n_envs, np.float32)
        executed, used = self.expert_hook(self._last_obs, actions, uncertainty)
        executed, used = np.asarray(executed), np.asarray(used, dtype=bool)
        if executed.shape != actions.shape or used.shape != (actions.shape[0],):
            raise ValueError(
                f"expert_hook returned actions of shape {executed.shape} and flags of shape {used.shape}; expected "
                f"{actions.shape} and {(actions.shape[0],)}. Fix: return (joint actions for every env, bool per env)."
            )
        self.replay_buffer.pending_expert = used  # consumed by the next replay_buffer.add
        return executed.astype(actions.dtype, copy=False)

    def _q_unit(self) -> float:
        """Env reward units per trained Q unit (rewards are divided by their running std when normalised)."""
        return float(np.sqrt(self.reward_rms.var + 1e-8)) if self.normalize_reward else 1.0

    def _uncertainty_from(self, q: th.Tensor, features: th.Tensor, mask: th.Tensor, state: np.ndarray) -> np.ndarray:
        """Ensemble std of ``Q_tot`` at the greedy joint action, in env reward units: ``(n_envs,)``."""
        assert self.ensemble is not None
        state_t = th.as_tensor(state, dtype=th.float32, device=self.device)
        return ensemble_std(self.ensemble, q, features, mask, state_t).cpu().numpy() * self._q_unit()

    def _hidden_from(self, state: np.ndarray | None, batch_size: int) -> th.Tensor | None:
        """The hidden state a caller passed as ``(B, n_agents, H)`` (zeros when ``None``); ``None`` if not recurrent."""
        return self.policy.initial_hidden(state, batch_size)

    def predict_uncertainty(self, observation: dict[str, np.ndarray], state: np.ndarray | None = None) -> np.ndarray:
        """Ensemble std of ``Q_tot`` at the greedy joint action, in env reward units.

        :param observation: the adapter's Dict observation, batched ``(n_envs, ...)`` or for one env.
        :param state: hidden state ``(n_envs, n_agents, H)`` of a recurrent policy (zeros when ``None``).
        :return: ``(n_envs,)`` uncertainties (``(1,)`` for one env); zeros without an ensemble.
        """
        obs, mask = self._obs_tensors(observation)
        states = np.asarray(observation["state"], dtype=np.float32)
        if obs.dim() == 2:
            obs, mask, states = obs.unsqueeze(0), mask.unsqueeze(0), states[None]
        if self.ensemble is None:
            return np.zeros(obs.shape[0], dtype=np.float32)
        hidden = self._hidden_from(state, obs.shape[0])
        with th.no_grad():
            _, _, q, features = self.policy.act_with_features(obs, mask, hidden)
            return self._uncertainty_from(q, features, mask, states)

    def _store_transition(
        self,
        replay_buffer: ReplayBuffer,
        buffer_action: np.ndarray,
        new_obs: np.ndarray | dict[str, np.ndarray],
        reward: np.ndarray,
        dones: np.ndarray,
        infos: list[dict[str, Any]],
    ) -> None:
        # SB3's version deep-copies every observation; the buffer copies into its own arrays anyway,
        # so only the envs that just finished need their next observation swapped for the terminal one.
        assert isinstance(new_obs, dict) and isinstance(self._last_obs, dict)
        self.reward_rms.update(np.asarray(reward, dtype=np.float64))
        next_obs = new_obs
        if dones.any():
            next_obs = {key: value.copy() for key, value in new_obs.items()}
            for i in np.flatnonzero(dones):
                terminal = infos[i].get("terminal_observation")
                if terminal is not None:
                    for key in next_obs:
                        next_obs[key][i] = terminal[key]
        replay_buffer.add(self._last_obs, next_obs, buffer_action, reward, dones, infos)  # type: ignore[arg-type]
        self._last_obs = new_obs
        if self._hidden is not None and dones.any():
            self._hidden[th.as_tensor(dones, device=self.device)] = 0.0  # new episode, fresh memory

    def _on_step(self) -> None:
        """Update epsilon and, every ``target_update_interval`` env steps, the target networks."""
        self._n_calls += 1
        if self._n_calls % max(self.target_update_interval // self.n_envs, 1) == 0:
            polyak_update(self.policy.online_parameters(), self.policy.target_parameters(), self.tau)
            if self.ensemble is not None:
                self.ensemble.update_target(self.tau)
        self.exploration_rate = self.exploration_schedule(self._current_progress_remaining)
        self.logger.record("rollout/exploration_rate", self.exploration_rate)

    # ------------------------------------------------------------------ learning
    def train(self, gradient_steps: int, batch_size: int = 32) -> None:
        """Gradient steps on the QMIX TD loss over sampled episodes.

        ``Q_tot(s_t, u_t) = mixer(Q_i(o_i, u_i) for the stored actions u_t, s_t)`` and the target
        ``r_t + gamma * (1 - terminated_t) * Q_tot_target(s_{t+1}, u*)``, where ``u*`` maximises the
        online utilities over available actions (double Q). Time-limit cuts are not terminations,
        so they bootstrap. With ``margin_loss_weight > 0`` the large-margin loss on expert-labelled steps is added
        (:meth:`_margin_loss`); with an ensemble, its members then take one step on the same batch.
        Nothing happens while the buffer holds no finished episode or window yet. With an episodic
        ``train_freq`` over several envs or windows, ``gradient_steps`` is replaced by the updates the
        sequences stored since the last call earned.
        """
        gradient_steps = self._due_updates(gradient_steps)
        if self.replay_buffer.n_complete() == 0 or gradient_steps == 0:
            return  # no finished episode (or window) to learn from yet: a short first rollout of many envs
        self.policy.set_training_mode(True)
        optimizers = [self.policy.optimizer] + ([self.ensemble.optimizer] if self.ensemble is not None else [])
        self._update_learning_rate(optimizers)
        policy = self.policy
        reward_scale = 1.0 / self._q_unit()  # rewards in the TD target are in trained Q units
        losses, q_taken_means, td_abs, margin_losses, ensemble_losses = [], [], [], [], []
        for _ in range(gradient_steps):
            batch = self.replay_buffer.sample(batch_size)
            features = policy.agent_net.features_sequence(batch.obs)  # (B, T+1, N, F)
            q = policy.agent_net.q_layer(features)  # (B, T+1, N, A)
            q_taken = q[:, :-1].gather(-1, batch.actions.unsqueeze(-1)).squeeze(-1)  # (B, T, N)
            q_tot = policy.mixer(q_taken, batch.state[:, :-1])  # (B, T)
            with th.no_grad():
                target_features = policy.agent_net_target.features_sequence(batch.obs)[:, 1:]  # (B, T, N, F)
                q_target = policy.agent_net_target.q_layer(target_features)  # (B, T, N, A)
                next_mask = batch.action_mask[:, 1:]
                chooser = q[:, 1:].detach() if self.double_q else q_target
                next_actions = masked_argmax(chooser, next_mask)  # (B, T, N)
                q_next = q_target.gather(-1, next_actions.unsqueeze(-1)).squeeze(-1)  # (B, T, N)
                q_tot_next = policy.mixer_target(q_next, batch.state[:, 1:])  # (B, T)
                target = self._td_targets(batch.rewards * reward_scale, batch.terminated, batch.filled, q_tot_next)
            td_error = (q_tot - target) * batch.filled
            n_filled = batch.filled.sum().clamp(min=1.0)
            loss = td_error.pow(2).sum() / n_filled
            if self.margin_loss_weight > 0.0:
                # Steps with the expert's joint action: those it played and those it advised on.
                labelled = (batch.labels >= 0).all(dim=-1).float() * batch.filled  # (B, T)
                labels = batch.labels.clamp(min=0)
                margin_loss = self._margin_loss(q[:, :-1], labels, batch.action_mask[:, :-1], labelled, batch.ties)
                loss = loss + self.margin_loss_weight * margin_loss
                margin_losses.append(margin_loss.item())
            policy.optimizer.zero_grad()
            loss.backward()
            if self.max_grad_norm is not None:
                th.nn.utils.clip_grad_norm_(policy.online_parameters(), self.max_grad_norm)
            policy.optimizer.step()
            if self.ensemble is not None:
                member_inputs = (q_taken.detach(), q_next, features.detach(), target_features)
                ensemble_losses.append(self._train_members(batch, *member_inputs, reward_scale))
            losses.append(loss.item())
            q_taken_means.append(((q_taken.mean(-1) * batch.filled).sum() / n_filled).item() / reward_scale)
            td_abs.append((td_error.abs().sum() / n_filled).item())
        self._n_updates += gradient_steps
        self.logger.record("train/n_updates", self._n_updates, exclude="tensorboard")
        self.logger.record("train/loss", float(np.mean(losses)))
        self.logger.record("train/q_taken_mean", float(np.mean(q_taken_means)))
        self.logger.record("train/td_error_abs", float(np.mean(td_abs)))
        self.logger.record("train/reward_scale", reward_scale)
        if margin_losses:
            self.logger.record("train/margin_loss", float(np.mean(margin_losses)))
        if ensemble_losses:
            self.logger.record("train/ensemble_loss", float(np.mean(ensemble_losses)))

    def _train_members(self, batch: Any, q_taken: th.Tensor, q_next: th.Tensor, features: th.Tensor,
                       target_features: th.Tensor, reward_scale: float) -> float:  # fmt: skip
        """One step of the ensemble on the batch the main update just used (:func:`train_ensemble_step`)."""
        assert self.ensemble is not None
        returns = dict(gamma=self.gamma, td_lambda=self.td_lambda, reward_scale=reward_scale, device=self.device)
        return train_ensemble_step(
            self.ensemble, batch, q_taken, q_next, features, target_features, returns, self.max_grad_norm
        )

    def _margin_loss(
        self, q: th.Tensor, actions: th.Tensor, mask: th.Tensor, weights: th.Tensor, ties: th.Tensor | None = None
    ) -> th.Tensor:
        """DQfD's large-margin loss with this model's margin (:func:`~sb3_qmix.qmix.margin.large_margin_loss`)."""
        return large_margin_loss(q, actions, mask, weights, self.margin, ties)

    def _td_targets(self, rewards: th.Tensor, terminated: th.Tensor, filled: th.Tensor, q_next: th.Tensor) -> th.Tensor:
        """One-step (``td_lambda=0``) or TD(lambda) targets over ``(B, T)`` episodes.

        ``G_t = r_t + gamma * (1 - terminated_t) * ((1 - lambda) * Q_next_t + lambda * G_{t+1})``, where
        the last filled step of a slot bootstraps from ``Q_next`` alone (see :func:`~sb3_qmix.qmix.returns.lambda_returns`).
        """
        return lambda_returns(rewards, terminated, filled, q_next, gamma=self.gamma, td_lambda=self.td_lambda)

    # ------------------------------------------------------------------ predicting
    def predict(  # type: ignore[override]
        self,
        observation: dict[str, Any],
        state: np.ndarray | None = None,
        episode_start: np.ndarray | None = None,
        deterministic: bool = False,
    ) -> tuple[np.ndarray | dict[str, int], np.ndarray | None]:
        """Joint actions for a batch of adapter observations, or one PettingZoo observation dict.

        :param observation: the adapter's Dict observation, batched ``(n_envs, ...)`` or for one env,
            or a PettingZoo dict ``{agent: obs}`` for one env.
        :param state: hidden state ``(n_envs, n_agents, H)`` of a recurrent policy from the last call.
        :param episode_start: ``(n_envs,)`` True where an episode starts (its hidden state is zeroed).
        :param deterministic: greedy actions; otherwise epsilon-greedy with the current exploration rate.
        :return: actions ``(n_envs, n_agents)`` (``{agent: action}`` for a PettingZoo dict) and the next
            hidden state (``None`` for feed-forward policies).
        """
        if not isinstance(observation, dict):
            raise TypeError(
                f"QMIX.predict takes the adapter's Dict observation or {{agent: obs}}, got {type(observation).__name__}."
            )
        pettingzoo_dict = "obs" not in observation
        if pettingzoo_dict:
            observation = self._from_agent_dict(observation)
        self._check_obs_shape(observation)
        obs, mask = self._obs_tensors(observation)
        single = obs.dim() == 2
        if single:
            obs, mask = obs.unsqueeze(0), mask.unsqueeze(0)
        hidden = self.policy.initial_hidden(state, obs.shape[0], episode_start)
        epsilon = 0.0 if deterministic else self.exploration_rate
        self.policy.set_training_mode(False)
        with th.no_grad():
            actions, hidden, _ = self.policy.act(obs, mask, hidden, epsilon)
        actions_np = actions.cpu().numpy()
        new_state = hidden.cpu().numpy() if hidden is not None else None
        if single and new_state is not None:
            new_state = new_state[0]
        if pettingzoo_dict:
            assert self.agent_names is not None
            return {a: int(actions_np[0, i]) for i, a in enumerate(self.agent_names) if a in observation["present"]}, new_state
        return (actions_np[0] if single else actions_np), new_state

    def _check_obs_shape(self, observation: dict[str, Any]) -> None:
        check_team_shape(observation, self.observation_space)  # type: ignore[arg-type]

    def _from_agent_dict(self, agent_obs: dict[str, Any]) -> dict[str, Any]:
        return from_agent_dict(
            agent_obs, self.agent_names, self.observation_space, self.action_space, getattr(self, "agent_obs_dims", None)
        )

    def set_env(self, env: GymEnv, force_reset: bool = True) -> None:
        """SB3's ``set_env``, which first says when the env's team differs from the model's.

        :param env: the new env (same team: agents, observation sizes, actions).
        :param force_reset: reset the env before the next ``learn``.
        :raises ValueError: when the agents, observation size or action count differ.
        """
        env = self._wrap_env(env, self.verbose)  # type: ignore[arg-type]
        mine, theirs = self.observation_space, env.observation_space
        team = isinstance(theirs, spaces.Dict) and "obs" in theirs.spaces and isinstance(mine, spaces.Dict)
        if team and (theirs["obs"].shape != mine["obs"].shape or env.action_space != self.action_space):
            n_agents, obs_dim = mine["obs"].shape  # type: ignore[index]
            raise ValueError(
                f"The env's team (observations {theirs['obs'].shape}, actions {env.action_space}) is not this "
                f"model's ({n_agents} agents of {obs_dim} observations, {self.action_space}). Fix: set an env "
                "with the same agents (e.g. the same N), or train a new model for this one."
            )
        super().set_env(env, force_reset)

    def _excluded_save_params(self) -> list[str]:
        # The hook is a callback's method: never pickled (the callback reinstalls it when training).
        return [*super()._excluded_save_params(), "_hidden", "expert_hook", "last_uncertainty"]

    def _get_torch_save_params(self) -> tuple[list[str], list[str]]:
        ensemble = ["ensemble", "ensemble.optimizer"] if self.ensemble is not None else []
        return ["policy", "policy.optimizer", *ensemble], []

    @classmethod
    def load(  # type: ignore[override]
        cls: type[SelfQMIX],
        path: str | pathlib.Path | io.BufferedIOBase,
        env: GymEnv | ParallelEnv | str | None = None,
        device: th.device | str = "auto",
        custom_objects: dict[str, Any] | None = None,
        print_system_info: bool = False,
        force_reset: bool = True,
        n_envs: int | None = None,
        env_kwargs: dict[str, Any] | None = None,
        vectorized: bool | None = None,
        **kwargs: Any,
    ) -> SelfQMIX:
        """Load a saved model; ``env`` may also be a PettingZoo env or an env name.

        :param path: the saved model.
        :param env: the env to train or predict on (``None``: predict only), a PettingZoo
            ``ParallelEnv``, or a name for :func:`~sb3_qmix.envs.make_ma_vec_env`.
        :param device: torch device.
        :param custom_objects: see SB3's ``load``.
        :param print_system_info: see SB3's ``load``.
        :param force_reset: reset the env before training (SB3's default).
        :param n_envs: number of envs when ``env`` is a name (default 1, or 8 with ``vectorized``).
        :param env_kwargs: keyword arguments of the env when ``env`` is a name.
        :param vectorized: build :class:`~sb3_qmix.envs.VecSimpleSpread` from a simple_spread name
            (default ``False``: the PettingZoo env itself, unlike ``QMIX(env=name)``).
        :param kwargs: attributes to set on the loaded model (SB3's ``load``).
        :return: the model.
        :raises ValueError: when ``n_envs``, ``env_kwargs`` or ``vectorized`` come without an env name,
            or when the env does not match the saved model.
        """
        if isinstance(env, str):
            # vectorized=False by default: a loaded model is mostly evaluated, on the PettingZoo env itself.
            env = env_from_name(env, n_envs, kwargs.get("seed"), env_kwargs, bool(vectorized))
        elif n_envs is not None or env_kwargs is not None or vectorized is not None:
            given = "no env" if env is None else f"a built env ({type(env).__name__})"
            raise ValueError(
                f"n_envs, env_kwargs and vectorized only apply when env is a name, got {given}. Fix: pass the "
                "env's name (e.g. env='simple_spread_v3', n_envs=4), or build the env with those settings yourself."
            )
        try:
            return super().load(path, env, device, custom_objects, print_system_info, force_reset, **kwargs)  # type: ignore[arg-type]
        except ValueError as exc:
            if "spaces do not match" in str(exc):
                raise ValueError(
                    f"The env does not match the saved model: {exc}. The agent count, observation size and "
                    "action count must equal those the model was trained with. Fix: load with env=None to "
                    "only predict, or pass an env built with the same settings (e.g. the same N)."
                ) from exc
            raise

    def learn(
        self: SelfQMIX,
        total_timesteps: int,
        callback: MaybeCallback = None,
        log_interval: int = 4,
        tb_log_name: str = "QMIX",
        reset_num_timesteps: bool = True,
        progress_bar: bool = False,
    ) -> SelfQMIX:
        """Train for ``total_timesteps`` env steps (one step of one env = one joint transition).

        SB3 resets the envs at the start when ``reset_num_timesteps`` or when there is no last
        observation (a new env from ``set_env``, or a callback stopped the last call): the episodes
        then open in the replay buffer are closed, and recurrent agents start from a zero hidden
        state. Otherwise the episodes go on where the last call left them.

        :param total_timesteps: env steps to train for.
        :param callback: SB3 callback(s).
        :param log_interval: episodes between two ``rollout/`` logs.
        :param tb_log_name: TensorBoard run name.
        :param reset_num_timesteps: start counting steps (and the exploration schedule) from 0.
        :param progress_bar: show a tqdm/rich progress bar.
        :return: the trained model.
        """
        if reset_num_timesteps or self._last_obs is None:
            self._end_episodes()
        return super().learn(
            total_timesteps=total_timesteps,
            callback=callback,
            log_interval=log_interval,
            tb_log_name=tb_log_name,
            reset_num_timesteps=reset_num_timesteps,
            progress_bar=progress_bar,
        )

    def collect_rollouts(self, *args: Any, **kwargs: Any) -> RolloutReturn:  # type: ignore[override]
        """SB3's rollout loop; when a callback stops it, the open episodes end there.

        SB3 asks the callback after ``env.step`` and before the transition is stored, so the envs
        are one step past ``_last_obs``: continuing those episodes would splice them. The envs are
        reset by the next ``learn`` instead. The last rollout of a ``learn`` call is cut to the
        steps left (SB3 collects whole ``train_freq`` rounds and overshoots by up to one of them).
        """
        freq = kwargs.get("train_freq")
        if isinstance(freq, TrainFreq) and freq.unit == TrainFrequencyUnit.STEP:
            left = -(-(self._total_timesteps - self.num_timesteps) // self.n_envs)  # vector steps, rounded up
            if 0 < left < freq.frequency:
                kwargs["train_freq"] = TrainFreq(left, TrainFrequencyUnit.STEP)
        rollout = super().collect_rollouts(*args, **kwargs)
        self._count_stored_sequences()
        if not rollout.continue_training:
            self._end_episodes()
            self._last_obs = None  # type: ignore[assignment]  # the next learn() resets the envs
        return rollout

    def _end_episodes(self) -> None:
        """Close the buffer's open episodes and forget the acting hidden state (the envs are about to reset)."""
        if getattr(self, "replay_buffer", None) is not None:
            self.replay_buffer.end_open_episodes()  # (also drops the expert flags and advice of an unstored step)
        self._hidden = None  # _setup_learn starts recurrent agents from zeros
