"""Arguments renamed with their old names kept for a while (a warning names the new one)."""

from __future__ import annotations

import warnings
from typing import Any

#: the default of a deprecated argument: not given (``None`` means something for some of them)
UNSET: Any = object()


def renamed(old_value: Any, old_name: str, value: Any, name: str) -> Any:
    """The value of a renamed argument.

    :param old_value: what was given under the deprecated name (``UNSET``: nothing).
    :param old_name: the deprecated name.
    :param value: what was given under the new name.
    :param name: the new name.
    :return: ``value``, or ``old_value`` when the old name was used (with a ``DeprecationWarning``).
    """
    if old_value is UNSET:
        return value
    warnings.warn(f"{old_name} is deprecated: use {name} (the same setting).", DeprecationWarning, stacklevel=3)
    return old_value
