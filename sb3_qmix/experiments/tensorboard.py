"""Whether TensorBoard logs can be written, and what to tell users when they cannot."""

from __future__ import annotations

import importlib.util

#: Printed once by the commands that promise TensorBoard logs when the package is missing.
TENSORBOARD_MISSING = (
    "TensorBoard is not installed, so no TensorBoard logs are written (eval.csv and model.zip still are). "
    "Fix: pip install tensorboard (or pip install 'sb3_qmix[experiments]')."
)


def tensorboard_available() -> bool:
    """:return: whether SB3 can write TensorBoard events (the ``tensorboard`` package is importable)."""
    return importlib.util.find_spec("tensorboard") is not None
