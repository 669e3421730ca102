"""The uniform-random baseline: any env, any team, only the mask matters."""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np


class RandomPlanner:
    """Uniformly random available action per agent, with SB3's ``predict`` signature.

    Unlike the other planners it reads no world view, so it works on every adapter env.

    :param seed: seed of its random generator.
    """

    def __init__(self, seed: int | None = None) -> None:
        self.rng = np.random.default_rng(seed)

    def predict(
        self,
        observation: Mapping[str, np.ndarray],
        state: Any = None,
        episode_start: np.ndarray | None = None,
        deterministic: bool = True,
    ) -> tuple[np.ndarray, Any]:
        """
        :param observation: the adapter's Dict observation (its ``action_mask`` is what is used),
            batched or for one env.
        :return: actions ``(n_envs, n_agents)`` (or ``(n_agents,)``) and ``state`` unchanged.
        """
        if "action_mask" not in observation:
            raise ValueError("RandomPlanner needs the 'action_mask' of the adapter's Dict observation.")
        mask = np.asarray(observation["action_mask"]).astype(bool)
        # argmax of uniform noise over the available entries: uniform among them.
        noise = np.where(mask, self.rng.random(mask.shape), -1.0)
        return noise.argmax(axis=-1).astype(np.int64), state
