"""Evaluate a trained model with an expert standing by, and record an episode as a GIF.

:class:`UncertaintyGatedPolicy` acts like the model except in envs where the ensemble's
uncertainty (``model.predict_uncertainty``) exceeds a fixed threshold: there the expert planner
chooses the joint action, as :class:`~sb3_qmix.expert.ExpertExplorationCallback` does
while training. :func:`record_episode_gif` plays one episode of the PettingZoo env built with
``render_mode="rgb_array"`` (mpe2's envs, and RWARE and LBF through
:class:`~sb3_qmix.envs.gymma.GymmaParallelEnv`) and writes its frames to a GIF with Pillow, each
under a caption band (step, return, and the uncertainty when the model has an ensemble) that
leaves the arena uncovered, marking (red border and label) the frames whose action came from the
expert.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from typing import Any

import numpy as np

EXPERT_COLOUR = (220, 30, 30)


class UncertaintyGatedPolicy:
    """The model's actions, except where its ensemble uncertainty exceeds ``threshold``: the expert's.

    It has SB3's ``predict`` signature, so ``evaluate_policy`` takes it.

    :param model: a trained :class:`~sb3_qmix.QMIX` (with ``ensemble_size >= 2`` for a non-zero uncertainty).
    :param expert: a planner with ``predict(observation) -> (actions, state)`` (``None``: the model alone).
    :param threshold: uncertainty (env reward units) above which the expert acts.
    """

    def __init__(self, model: Any, expert: Any = None, threshold: float = float("inf")) -> None:
        self.model = model
        self.expert = expert
        self.threshold = float(threshold)
        self.n_steps = 0
        self.n_expert = 0
        self.last_expert: np.ndarray = np.zeros(0, dtype=bool)  # (n_envs,) whether the expert acted
        self.last_uncertainty: np.ndarray = np.zeros(0, dtype=np.float32)  # (n_envs,)

    @property
    def expert_rate(self) -> float:
        """Fraction of the env steps so far whose action came from the expert."""
        return self.n_expert / self.n_steps if self.n_steps else 0.0

    def predict(
        self,
        observation: dict[str, np.ndarray],
        state: np.ndarray | None = None,
        episode_start: np.ndarray | None = None,
        deterministic: bool = True,
    ) -> tuple[np.ndarray, np.ndarray | None]:
        """Joint actions for a batch of adapter observations (see ``QMIX.predict``).

        :return: actions ``(n_envs, n_agents)`` and the model's next hidden state.
        """
        obs = np.asarray(observation["obs"])
        batched = obs.ndim == 3
        batch = observation if batched else {k: np.asarray(v)[None] for k, v in observation.items() if k != "present"}
        if state is not None and episode_start is not None:  # the state the model starts this step from
            state = np.asarray(state) * (~np.asarray(episode_start, dtype=bool)).reshape(-1, 1, 1)
        uncertainty = np.asarray(self.model.predict_uncertainty(batch, state), dtype=np.float32)
        actions, new_state = self.model.predict(batch, state, None, deterministic)
        actions = np.array(actions, copy=True)
        use = uncertainty > self.threshold if self.expert is not None else np.zeros(len(actions), dtype=bool)
        if use.any():
            chosen = np.flatnonzero(use)
            expert_actions, _ = self.expert.predict({k: np.asarray(v)[chosen] for k, v in batch.items()})
            actions[chosen] = np.asarray(expert_actions).reshape(len(chosen), -1)
        self.last_expert, self.last_uncertainty = use, uncertainty
        self.n_steps += len(actions)
        self.n_expert += int(use.sum())
        return (actions if batched else actions[0]), new_state


@dataclass
class EpisodeRecording:
    """What :func:`record_episode_gif` wrote.

    :param path: the GIF.
    :param n_frames: frames in it.
    :param team_return: the episode's team return.
    :param expert_steps: the steps whose action came from the expert.
    :param uncertainty: the ensemble uncertainty at each step (empty without an ensemble).
    """

    path: str
    n_frames: int
    team_return: float
    expert_steps: list[int] = field(default_factory=list)
    uncertainty: list[float] = field(default_factory=list)


def caption_height(frame_height: int) -> int:
    """:return: height in pixels of the caption band put above a frame of ``frame_height`` pixels."""
    return max(12, frame_height // 30) + 16


def _annotate(frame: np.ndarray, text: str, expert: bool) -> Any:
    """The frame under a white caption band (added above it, so no part of the arena is covered)."""
    from PIL import Image, ImageDraw, ImageFont

    arena = Image.fromarray(np.ascontiguousarray(frame[..., :3]).astype(np.uint8))
    width, height = arena.size
    band = caption_height(height)
    image = Image.new("RGB", (width, height + band), (255, 255, 255))
    image.paste(arena, (0, band))
    draw = ImageDraw.Draw(image)
    try:
        font = ImageFont.load_default(size=band - 16)
    except TypeError:  # Pillow < 10.1
        font = ImageFont.load_default()
    if expert:
        border = max(4, width // 80)
        draw.rectangle([0, 0, width - 1, height + band - 1], outline=EXPERT_COLOUR, width=border)
        text += "   EXPERT"
    draw.text((10, 8), text, fill=EXPERT_COLOUR if expert else (0, 0, 0), font=font)
    return image


def record_episode_gif(
    policy: Any,
    env: str,
    path: str | os.PathLike[str],
    env_kwargs: dict[str, Any] | None = None,
    seed: int | None = None,
    fps: float = 5.0,
    max_steps: int = 1_000,
) -> EpisodeRecording:
    """Play one episode with ``policy`` and write it as a GIF.

    :param policy: an object with ``predict(observation, state, episode_start, deterministic)``
        (a QMIX model, or an :class:`UncertaintyGatedPolicy` to mark the expert's steps).
    :param env: env name (its PettingZoo env must support ``render_mode="rgb_array"``, as mpe2's, RWARE's
        and LBF's do; ``"rware:rware-tiny-2ag-v2"`` style names for the latter).
    :param path: the GIF file.
    :param env_kwargs: env keyword arguments (``render_mode`` is set here).
    :param seed: the episode's reset seed.
    :param fps: frames per second of the GIF.
    :param max_steps: stop after this many steps if the episode has not ended (e.g. the first 100 of
        RWARE's 500, for a smaller GIF).
    :return: the recording's summary.
    :raises ValueError: when the env cannot render RGB frames.
    :raises RuntimeError: when RWARE / LBF find no display and no EGL to draw with (see
        :meth:`~sb3_qmix.envs.gymma.GymmaParallelEnv.render`).
    """
    from sb3_qmix.envs.adapter import ParallelEnvAdapter
    from sb3_qmix.envs.make import make_parallel_env

    try:
        import PIL  # noqa: F401
    except ImportError:
        raise ImportError("Writing a GIF needs Pillow. Fix: pip install 'sb3_qmix[experiments]'.") from None
    kwargs = {**(env_kwargs or {}), "render_mode": "rgb_array"}
    try:
        adapter = ParallelEnvAdapter(make_parallel_env(env, kwargs))
    except TypeError as exc:
        raise ValueError(
            f"{env!r} cannot render frames (render_mode='rgb_array'): {exc}. Fix: --render needs an env that "
            "draws RGB frames (mpe2, RWARE, LBF)."
        ) from exc
    gated = isinstance(policy, UncertaintyGatedPolicy)
    # Without an ensemble the uncertainty is 0 by definition: say nothing rather than "uncertainty 0".
    show_uncertainty = gated and getattr(policy.model, "ensemble", None) is not None
    obs, _ = adapter.reset(seed=seed)
    state, start = None, True
    images, expert_steps, uncertainties = [], [], []
    total, ended = 0.0, False
    for t in range(max_steps):
        frame = adapter.render()
        if not isinstance(frame, np.ndarray):
            raise ValueError(
                f"{env!r} rendered {type(frame).__name__}, not an RGB array. Fix: --render needs an env that draws RGB "
                "frames (mpe2, RWARE, LBF)."
            )
        batch = {k: np.asarray(v)[None] for k, v in obs.items()}
        actions, state = policy.predict(batch, state, np.array([start]), deterministic=True)
        start = False
        expert = bool(policy.last_expert[0]) if gated else False
        label = f"step {t}   return {total:.1f}"
        if show_uncertainty:
            uncertainty = float(policy.last_uncertainty[0])
            uncertainties.append(uncertainty)
            label += f"   uncertainty {uncertainty:.3g}"
        if expert:
            expert_steps.append(t)
        images.append(_annotate(frame, label, expert))  # the state the action was chosen in
        obs, reward, terminated, truncated, _ = adapter.step(np.asarray(actions)[0])
        total += float(reward)
        if terminated or truncated:
            ended = True
            break
    last = "end" if ended else f"stopped after {max_steps} steps"
    images.append(_annotate(adapter.render(), f"{last}   return {total:.1f}", False))
    adapter.close()
    images[0].save(path, save_all=True, append_images=images[1:], duration=int(round(1000 / fps)), loop=0, optimize=False)
    return EpisodeRecording(str(path), len(images), total, expert_steps, uncertainties)
