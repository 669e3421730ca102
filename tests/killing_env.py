"""An env factory for the Ray tests: simple_spread that SIGKILLs its own process once, after a checkpoint.

Used as ``env: killing_env:simple_spread`` (the tests put this folder on the workers' PYTHONPATH).
A run on it dies the way a worker killed from outside dies (no exception, no cleanup), right
after its first checkpoint is written, once: ``marker`` records that it happened.
"""

from __future__ import annotations

import os
import signal
from pathlib import Path
from typing import Any

from pettingzoo.utils.wrappers import BaseParallelWrapper


class _KillAfterCheckpoint(BaseParallelWrapper):
    def __init__(self, env: Any, checkpoints: str, marker: str) -> None:
        super().__init__(env)
        self.checkpoints, self.marker = Path(checkpoints), Path(marker)

    def step(self, actions: Any) -> Any:
        if not self.marker.exists() and any(self.checkpoints.glob("step_*/state.json")):
            self.marker.write_text(str(os.getpid()))
            os.kill(os.getpid(), signal.SIGKILL)
        return super().step(actions)


def simple_spread(N: int = 3, checkpoints: str = "", marker: str = "") -> Any:  # noqa: N803 (mpe2's name)
    """:return: mpe2's simple_spread_v3 with ``N`` agents; it kills its process after the first checkpoint."""
    from sb3_qmix.envs import make_parallel_env

    return _KillAfterCheckpoint(make_parallel_env("simple_spread_v3", dict(N=N)), checkpoints, marker)  # either mpe2 line
