"""Helpers shared by the benchmark scripts (run as ``python benchmarks/NAME.py``)."""

from __future__ import annotations

import ast


def parse_overrides(items: list[str]) -> dict:
    """``["gamma=0.9", "policy=MlpPolicy"]`` -> ``{"gamma": 0.9, "policy": "MlpPolicy"}`` (literals where they parse).

    :param items: ``KEY=VALUE`` strings.
    :return: the keyword arguments.
    """
    out = {}
    for item in items:
        key, _, value = item.partition("=")
        try:
            out[key] = ast.literal_eval(value)
        except (ValueError, SyntaxError):
            out[key] = value
    return out
