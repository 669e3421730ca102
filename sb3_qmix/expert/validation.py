"""Argument checks shared by the expert's components: each error names the argument and its range."""

from __future__ import annotations


def check_fraction(name: str, value: float, open_low: bool = False) -> None:
    """Raise ``ValueError`` unless ``value`` is in ``[0, 1]`` (``(0, 1]`` with ``open_low``).

    :param name: the argument's name, for the message.
    :param value: its value.
    :param open_low: exclude 0.
    """
    low_ok = value > 0.0 if open_low else value >= 0.0
    if not (low_ok and value <= 1.0):
        raise ValueError(f"{name} must be in {'(0' if open_low else '[0'}, 1], got {value}.")


def check_count(name: str, value: int | None, low: int = 0, allow_none: bool = False) -> None:
    """Raise ``ValueError`` unless ``value`` is an integer ``>= low`` (or ``None`` when allowed).

    :param name: the argument's name, for the message.
    :param value: its value.
    :param low: the smallest value allowed.
    :param allow_none: ``None`` is allowed.
    """
    if value is None and allow_none:
        return
    if value is None or int(value) != value or value < low:
        raise ValueError(f"{name} must be an integer >= {low}{' or None' if allow_none else ''}, got {value}.")
