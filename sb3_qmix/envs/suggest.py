"""Did-you-mean hints for env names: the nearest registered gymnasium id, the nearest known env name.

:mod:`~sb3_qmix.envs.make` raises on an env it cannot build; these helpers turn a typo into a
hint that points at the env meant (``lbforaging:Foraging-8x8-2p-2f-coop-v9`` ->
``lbforaging:Foraging-8x8-2p-2f-coop-v3``), rather than at another way of naming envs.
"""

from __future__ import annotations

import difflib
import importlib
import warnings


def nearest(name: str, candidates: list[str], cutoff: float = 0.6) -> str | None:
    """The candidate closest to ``name``: an exact match up to case first, then by ``difflib``.

    :param name: what was given.
    :param candidates: what exists.
    :param cutoff: the ``difflib`` similarity below which nothing is suggested.
    :return: the closest candidate, or ``None``.
    """
    folded = {c.lower(): c for c in candidates}
    if name.lower() in folded:
        return folded[name.lower()]
    close = difflib.get_close_matches(name.lower(), list(folded), n=1, cutoff=cutoff)
    return folded[close[0]] if close else None


def gym_ids(module: str) -> list[str]:
    """The gymnasium ids ``module`` registers (all registered ids when none names it).

    :param module: a module name, e.g. ``"lbforaging"`` (imported here: importing registers its ids).
    :return: the ids, sorted; ``[]`` when the module cannot be imported or gymnasium is missing.
    """
    try:
        importlib.import_module(module)
        import gymnasium as gym
    except ImportError:
        return []
    top = module.split(".")[0]
    own = [key for key, spec in gym.registry.items() if str(getattr(spec, "entry_point", "")).split(".")[0] == top]
    return sorted(own or gym.registry)


def unknown_gym_id_message(env: str) -> str | None:
    """The error for a ``"module:gym_id"`` whose module imports but does not register that id.

    :param env: the env spec as given.
    :return: the message, naming the nearest registered id; ``None`` when ``env`` is not of that
        shape (no ``:``, a module that does not import, or a factory that exists).
    """
    module, sep, gym_id = env.partition(":")
    if not sep or not module or not gym_id:
        return None
    try:
        imported = importlib.import_module(module)
    except ImportError:
        return None
    if gym_id.isidentifier() and hasattr(imported, gym_id):
        return None  # a factory: not a gym id
    ids = gym_ids(module)
    if gym_id in ids:
        return None
    guess = nearest(gym_id, ids)
    hint = f" Did you mean '{module}:{guess}'?" if guess else ""
    shown = ", ".join(ids[:12]) + (f" ... ({len(ids)} in all)" if len(ids) > 12 else "")
    return (
        f"{module!r} registers no gymnasium env {gym_id!r} (nor has a function of that name).{hint} "
        f"Registered ids of {module}: {shown or 'none'}"
    )


def known_env_names() -> list[str]:
    """The env names :func:`~sb3_qmix.envs.make.env_factory` takes without a ``:``: built-in and mpe2 ones.

    :return: the names, with both mpe2 lines' simple_spread (``simple_spread_v3`` and ``_v4``).
    """
    from sb3_qmix.envs.make import BUILTIN_ENVS
    from sb3_qmix.envs.mpe2_versions import SIMPLE_SPREAD_NAMES, mpe2_names

    return sorted(BUILTIN_ENVS) + sorted({*mpe2_names(), *SIMPLE_SPREAD_NAMES})


def is_known_env_name(name: str) -> bool:
    """Whether ``name`` builds an env: a known name, or an mpe2 name of another release.

    The same rule as :func:`~sb3_qmix.envs.make.env_factory` (``simple_tag_v3`` builds the
    installed ``simple_tag_v4``, with a warning there), so configs and the CLI take what Python takes.

    :param name: an env name without ``:``.
    :return: whether it resolves.
    """
    from sb3_qmix.envs.mpe2_versions import resolve_mpe2_name

    if name in known_env_names():
        return True
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the env's builder warns when it is built
        return resolve_mpe2_name(name) is not None


def unknown_env_name_message(name: str) -> str:
    """The error for an env name that builds nothing, with the nearest known name.

    :param name: the name as given.
    :return: the message.
    """
    names = known_env_names()
    guess = nearest(name, names)
    hint = f" Did you mean {guess!r}?" if guess else ""
    return (
        f"Unknown env {name!r}.{hint} Known names: {', '.join(names)}; or 'module:gym_id' for a gymnasium "
        "multi-agent env (e.g. 'lbforaging:Foraging-8x8-2p-2f-coop-v3'), 'package.module:factory', or a callable."
    )
