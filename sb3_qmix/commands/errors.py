"""How ``benchmark`` and ``tune`` report an error: one line on stderr and an exit code, no traceback."""

from __future__ import annotations

import sys
from collections.abc import Callable


def run_reporting_errors(command: str, body: Callable[[], int]) -> int:
    """Run a command's body, turning the errors a user can fix into one line and an exit code.

    A :class:`~sb3_qmix.experiments.validation.ConfigError` or ``ValueError`` is bad input (exit
    code 2); an ``ImportError`` is a missing package (exit code 1; the message names the install
    command). Other errors propagate with their traceback: they are bugs.

    :param command: the subcommand's name, for the message (``sb3-qmix COMMAND: error: ...``).
    :param body: the work; returns the exit code.
    :return: the exit code.
    """
    from sb3_qmix.experiments.validation import ConfigError

    try:
        return body()
    except (ConfigError, ValueError) as exc:
        print(f"sb3-qmix {command}: error: {exc}", file=sys.stderr)
        return 2
    except ImportError as exc:
        print(f"sb3-qmix {command}: error: {exc}", file=sys.stderr)
        return 1
