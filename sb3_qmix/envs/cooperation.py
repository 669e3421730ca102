"""Is a PettingZoo env cooperative? QMIX maximises one team reward, which competitive envs do not have.

PettingZoo's metadata declares no "cooperative" flag, so two signs are used: the mpe2 envs known
to set teams against each other (by ``metadata["name"]``, any version), and the naming convention
those envs follow, agents called ``adversary_*`` (or ``*adversary_*``) beside other agents. Per-agent
rewards of opposite sign are no sign on their own: cooperative envs with shaped rewards have them too.
"""

from __future__ import annotations

import re
from typing import Any

#: mpe2 envs with opposing teams, by unversioned name, and why a team reward does not fit them.
COMPETITIVE_MPE2 = {
    "simple_tag": "predators (adversary_*) are rewarded for catching the prey (agent_0), which is penalised for it",
    "simple_adversary": "the adversary is rewarded for reaching the target the good agents must hide from it",
    "simple_push": "the adversary is rewarded for keeping the agent away from the landmark the agent is rewarded for",
    "simple_crypto": "the eavesdropper (eve_0) is rewarded for decoding the message alice_0 and bob_0 want to hide",
    "simple_world_comm": "adversaries are rewarded for catching the good agents, which are penalised for it",
}


def _base_name(name: str) -> str:
    return re.sub(r"_v\d+$", "", name)


def competitive_reason(parallel_env: Any) -> str | None:
    """Why ``parallel_env`` looks competitive, or ``None`` when nothing says so.

    :param parallel_env: a PettingZoo env.
    :return: a sentence naming the env and the reason.
    """
    metadata = getattr(parallel_env, "metadata", None) or {}
    name = str(metadata.get("name", "")) if isinstance(metadata, dict) else ""
    reason = COMPETITIVE_MPE2.get(_base_name(name))
    if reason is not None:
        return f"{name} is competitive: {reason}"
    agents = [str(a) for a in getattr(parallel_env, "possible_agents", [])]
    adversaries = [a for a in agents if "adversary" in a.split("_")[0]]
    if adversaries and len(adversaries) < len(agents):
        label = name or type(parallel_env).__name__
        return f"{label} has adversary agents ({', '.join(adversaries)}) beside the others, which suggests opposing teams"
    return None
