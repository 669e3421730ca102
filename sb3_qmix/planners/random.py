"""The uniform-random baseline: any env, any team, only the mask matters."""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np

from sb3_qmix.planners.base import BasePlanner


class RandomPlanner(BasePlanner):
    """Uniformly random available action per agent, with SB3's ``predict`` signature.

    Unlike the other planners it reads no world view, so it works on every adapter env: it
    needs no task adapter and reads only the observation's ``action_mask``, batched or for one
    env. ``predict`` ignores ``deterministic`` (every call draws anew), and an agent with no
    available action gets action 0.

    :param seed: seed of its random generator.
    """

    reads = "action_mask"
    strict_mask = False  # an all-zero mask row gets action 0 rather than an error

    def __init__(self, seed: int | None = None) -> None:
        # No super().__init__(): BasePlanner's looks up a task adapter, which this planner does without.
        self.rng = np.random.default_rng(seed)

    def _batch(self, observation: Mapping[str, np.ndarray]) -> tuple[np.ndarray, np.ndarray, bool]:
        """:return: the batched mask twice (it is all this planner reads), and whether it was batched."""
        if "action_mask" not in observation:
            raise ValueError("RandomPlanner needs the 'action_mask' of the adapter's Dict observation.")
        mask = np.asarray(observation["action_mask"]).astype(bool)
        batched = mask.ndim > 2
        mask = mask if batched else mask[None]
        return mask, mask, batched

    def _plan(self, obs: np.ndarray, action_mask: np.ndarray) -> np.ndarray:
        # argmax of uniform noise over the available entries: uniform among them.
        noise = np.where(action_mask, self.rng.random(action_mask.shape), -1.0)
        return noise.argmax(axis=-1)
