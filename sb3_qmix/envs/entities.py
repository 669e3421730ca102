"""Entity layouts: how one agent's flat observation splits into entity tokens for ``AttnPolicy``.

A layout is a tuple of groups ``(name, count, size)``: ``count`` consecutive entities of
``size`` features each, in observation order. Envs declare theirs with
:func:`register_entity_layout`; an undeclared env falls back to fixed-size chunks.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

EntityLayout = tuple[tuple[str, int, int], ...]
LayoutFactory = Callable[[int, int], "EntityLayout | None"]

_REGISTRY: dict[str, LayoutFactory] = {}


def register_entity_layout(env_name: str, factory: LayoutFactory) -> None:
    """Declare the entity layout of an env.

    :param env_name: the env's ``metadata["name"]`` (e.g. ``"simple_spread_v3"``).
    :param factory: ``factory(obs_dim, n_agents) -> layout`` (or ``None`` when it does not apply).
    """
    _REGISTRY[env_name] = factory


def chunk_layout(obs_dim: int, chunk_size: int = 4) -> EntityLayout:
    """Fallback layout: consecutive chunks of ``chunk_size`` features (the last one zero-padded).

    :param obs_dim: length of one agent's observation.
    :param chunk_size: features per token.
    :return: a single group of ``ceil(obs_dim / chunk_size)`` entities.
    """
    return (("chunk", -(-obs_dim // chunk_size), chunk_size),)


def layout_size(layout: EntityLayout) -> int:
    """Number of observation features a layout covers.

    :param layout: an entity layout.
    :return: ``sum(count * size)``.
    """
    return sum(count * size for _, count, size in layout)


def validate_layout(layout: Any, obs_dim: int) -> EntityLayout:
    """Check a user-given layout and return it as a tuple of tuples.

    :param layout: iterable of ``(name, count, size)``.
    :param obs_dim: length of one agent's observation.
    :return: the layout.
    """
    try:
        groups = tuple((str(name), int(count), int(size)) for name, count, size in layout)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"entity_layout must be a sequence of (name, count, size) tuples, got {layout!r}.") from exc
    if not groups or any(count <= 0 or size <= 0 for _, count, size in groups):
        raise ValueError(f"entity_layout groups need positive count and size, got {groups}.")
    covered = layout_size(groups)
    if covered < obs_dim and groups[-1][0] != "chunk":
        raise ValueError(
            f"entity_layout {groups} covers {covered} features but observations have {obs_dim}. "
            "Fix: list every feature in a group, or leave entity_layout unset to use fixed-size chunks."
        )
    return groups


def find_entity_layout(parallel_env: Any, obs_dim: int, n_agents: int) -> EntityLayout:
    """Look up the declared layout of an env by its ``metadata["name"]``, else fixed-size chunks.

    :param parallel_env: the PettingZoo env.
    :param obs_dim: (padded) length of one agent's observation.
    :param n_agents: number of agents.
    :return: the layout.
    """
    name = str(getattr(parallel_env, "metadata", {}).get("name", ""))
    factory = _REGISTRY.get(name)
    if factory is not None:
        layout = factory(obs_dim, n_agents)
        if layout is not None and layout_size(layout) == obs_dim:
            return layout
    return chunk_layout(obs_dim)


def _simple_spread_layout(obs_dim: int, n_agents: int) -> EntityLayout | None:
    # mpe2 simple_spread: [self vel, self pos] + N landmark rel pos + (N-1) agent rel pos + (N-1) comm.
    n_others = n_agents - 1
    n_landmarks = (obs_dim - 4 - 4 * n_others) // 2
    if n_landmarks <= 0:
        return None
    groups = [("self", 1, 4), ("landmark", n_landmarks, 2)]
    if n_others:
        groups += [("agent", n_others, 2), ("comm", n_others, 2)]
    return tuple(groups)


for _name in ("simple_spread_v3", "simple_spread_v4"):  # mpe2 1.1 and 1.2 (sb3_qmix.envs.mpe2_versions)
    register_entity_layout(_name, _simple_spread_layout)
