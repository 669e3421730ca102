"""Task allocation: which agent serves which target, asked of a language model, executed by A*.

In allocation mode a planner asks the model one question per world, "which landmark does each
agent take?", with the facts needed to answer it: every agent's distance to every landmark
(:class:`AllocationPrompt`). Nothing in the prompt is the answer (no assignment, no planner
output). The answer is one landmark label per agent; :func:`decode_allocation` turns the
model's scores into a valid allocation (distinct landmarks while there are enough), and
:class:`AllocationExecutor` hands it to :class:`~sb3_qmix.planners.AStarPlanner`, which plans
the paths to those goals. An allocation is reused for ``allocate_every`` planner calls on the
same world, then asked again.

Nothing here imports transformers.
"""

from __future__ import annotations

import re
from collections import OrderedDict
from collections.abc import Callable, Mapping, Sequence
from typing import Any

import numpy as np
from scipy.optimize import linear_sum_assignment

from sb3_qmix.planners.prompts import AnswerParseError, Prompt, parse_labelled_answer
from sb3_qmix.planners.tasks import WorldView

_LINE = re.compile(r"agent\s*(\d+)\s*[:=]\s*(?:landmark\s*)?(-?\d+)", re.IGNORECASE)


def observation_array(obs: Any) -> np.ndarray:
    """Per-agent observations as an allocation query takes them.

    :param obs: an array of shape (n_envs, n_agents, obs_dim) or (n_agents, obs_dim), or the
        Dict observation a planner's ``predict`` takes (its ``"obs"`` entry is used)
    :return: the observations, shape (n_envs, n_agents, obs_dim)
    :raises TypeError: for a Dict without ``"obs"`` or values that are not numbers
    :raises ValueError: for another number of dimensions
    """
    if isinstance(obs, Mapping):
        if "obs" not in obs:
            raise TypeError(f"A Dict observation needs an 'obs' entry (as predict takes it); got the keys {sorted(obs)}.")
        obs = obs["obs"]
    array = np.asarray(obs)
    if not np.issubdtype(array.dtype, np.number):
        raise TypeError(
            f"allocate takes per-agent observations as numbers, got an array of {array.dtype}. Fix: pass obs['obs'] or "
            "the Dict observation itself."
        )
    array = array[None] if array.ndim == 2 else array
    if array.ndim != 3:
        raise ValueError(f"allocate takes observations of shape (n_envs, n_agents, obs_dim), got shape {array.shape}.")
    return array


def check_allocation(allocation: Sequence[int] | np.ndarray, n_landmarks: int, text: str = "") -> np.ndarray:
    """Raise unless every agent has an existing landmark, distinct while there are enough.

    :param allocation: landmark index (0-based) of each agent, shape (n_agents,)
    :param n_landmarks: number of landmarks
    :param text: the answer it came from, quoted in the error
    :return: the allocation as int64
    :raises AnswerParseError: naming a missing landmark or one given to two agents
    """
    result = np.asarray(allocation, dtype=np.int64).reshape(-1)
    where = f" in answer {text!r}" if text else ""
    for i, target in enumerate(result):
        if not 0 <= target < n_landmarks:
            raise AnswerParseError(
                f"agent {i + 1} is given landmark {target + 1}, which does not exist (1..{n_landmarks}){where}"
            )
    if len(result) <= n_landmarks and len(set(result.tolist())) != len(result):
        values, counts = np.unique(result, return_counts=True)
        raise AnswerParseError(
            f"landmark {values[counts > 1][0] + 1} is given to two agents, but every agent must get its own{where}"
        )
    return result


def decode_allocation(scores: np.ndarray, decoding: str = "sequential") -> np.ndarray:
    """The allocation a model's per-agent landmark scores stand for, always valid.

    :param scores: each agent's score (logit or log-probability) of each landmark, shape
        (n_envs, n_agents, n_landmarks)
    :param decoding: ``"sequential"``: agent 1 takes its best landmark, agent 2 its best of the
        remaining ones, and so on (constrained greedy decoding in answer order); ``"joint"``:
        the allocation with the highest summed log-probability (the assignment problem on the
        model's scores, so no N! enumeration). Once every landmark is taken (more agents than
        landmarks), the remaining agents choose freely
    :return: landmark index of each agent, shape (n_envs, n_agents), int64
    """
    scores = np.asarray(scores, dtype=np.float64)
    n_envs, n_agents, n_landmarks = scores.shape
    out = np.empty((n_envs, n_agents), dtype=np.int64)
    if decoding == "sequential":
        for e in range(n_envs):
            free = np.ones(n_landmarks, dtype=bool)
            for i in range(n_agents):
                row = np.where(free, scores[e, i], -np.inf) if free.any() else scores[e, i]
                out[e, i] = int(np.argmax(row))
                free[out[e, i]] = False
    elif decoding == "joint":
        logp = scores - np.logaddexp.reduce(scores, axis=-1, keepdims=True)
        for e in range(n_envs):
            out[e] = logp[e].argmax(-1)
            rows, cols = linear_sum_assignment(-logp[e])
            out[e, rows] = cols
    else:
        raise ValueError(f"decoding must be 'sequential' or 'joint', got {decoding!r}")
    return out


class AllocationPrompt:
    """The allocation question for a point-mass world (simple_spread) and its answer format.

    Prompt (N agents; distances as integers in units of ``1 / scale``; one row per agent, its
    landmarks nearest first as ``landmark=distance``)::

        Give each of the 3 agents its own landmark (1-3) so that the summed distance is
        smallest. Row i lists agent i's landmarks, nearest first, as landmark=distance in
        hundredths. Answer one line per agent, 'agent i: landmark'.
        1: 1=53 3=88 2=120
        2: 2=37 3=95 1=141
        3: 3=18 1=60 2=72

    Every number is a fact about the world (a pairing's distance); the order only sorts each
    agent's own row. Nothing says which agent should yield when two agents' nearest landmarks
    coincide: that is the allocation the model is asked for. ``ranked=False`` writes the plain
    distance matrix instead (``1: 53 120 88``, landmarks in index order; format ``ap1``).

    ``facts=True`` (format ``ap3``) adds, to the row of every agent whose nearest landmark is
    also another agent's nearest, the facts that decide that conflict: who shares it, and for
    the landmark that is no agent's nearest (the one nearest this agent, when several) how much
    farther it is, for this agent and for each sharer, than each one's own nearest::

        1: 1=53 3=88 2=120; shares 1 with agent 2; to 3: agent 1 +35, agent 2 +20
        2: 1=40 3=60 2=90; shares 1 with agent 1; to 3: agent 2 +20, agent 1 +35
        3: 2=18 1=60 3=72

    These are differences of the row's own numbers, never the allocation: which agent yields
    is left to the model (the one for whom the detour is cheaper, unless a third agent is
    better moved, which the distances decide). Rows without a conflict read as in ``ap2``.
    Measured (``benchmarks/finetune_quality.py --mode allocate --alloc-prompt facts``, docs
    "The LLM allocates, A* moves"): a rule on these facts alone gets 97.8 % of the agents
    right. Gemma 3 270M fine-tuned on 1,000 states for 2 epochs does not learn it (85.6 % per
    agent as collected, 92.6 % with 75 % conflict states), for 4 epochs on 75 % conflict states
    it does (97.1 % per agent, 85-86 % on conflict states; one run, the shipped prompt not yet
    measured under that recipe), so ``ap2`` stays the default until that comparison.

    Answer: ``agent 1: 1`` ... (:meth:`format_answer`); a local model is scored for each
    agent right after the cue ``agent i: `` (:meth:`cue`), over the landmark labels
    (:meth:`labels`); a server's text is parsed with :meth:`parse_answer`.

    :param scale: distances are written as ``round(distance * scale)``; 100 (hundredths) keeps
        each number to at most three digits in simple_spread
    :param ranked: each row lists the agent's landmarks nearest first (format ``ap2``, the
        default); False: the distances in landmark order (format ``ap1``)
    :param facts: add the conflict facts above to the ranked rows (format ``ap3``); the
        default False keeps the shipped ``ap2`` prompt. Requires ``ranked=True``
    """

    #: the planner mode this prompt serves
    mode = "allocate"

    def __init__(self, scale: float = 100.0, ranked: bool = True, facts: bool = False) -> None:
        if scale <= 0:
            raise ValueError(f"scale must be positive, got {scale}")
        if facts and not ranked:
            raise ValueError("facts=True extends the ranked rows; use ranked=True with it")
        self.scale = float(scale)
        self.ranked = bool(ranked)
        self.facts = bool(facts)
        #: changes whenever the text format changes, so adapters and datasets can be checked against it
        self.version = "ap3" if self.facts else ("ap2" if self.ranked else "ap1")

    def config(self) -> dict[str, float | bool]:
        """:return: the constructor arguments, as recorded with an adapter"""
        return {"scale": self.scale, "ranked": self.ranked, "facts": self.facts}

    # -- prompt -----------------------------------------------------------------------------

    def instructions(self, n_agents: int, n_landmarks: int, n_actions: int | None = None) -> str:
        """The fixed part of the prompt.

        :param n_agents: number of agents
        :param n_landmarks: number of landmarks
        :param n_actions: unused (the answer is a landmark, not a move); for a common signature
        :return: the text, ending with a newline
        """
        unit = "hundredths" if self.scale == 100 else ("tenths" if self.scale == 10 else f"units of 1/{self.scale:g}")
        own = "its own landmark" if n_landmarks >= n_agents else "a landmark"
        rows = (
            "Row i lists agent i's landmarks, nearest first, as landmark=distance"
            if self.ranked
            else f"Row i lists agent i's distance to landmarks 1-{n_landmarks}"
        )
        facts = (
            " When an agent's nearest landmark is also nearest for other agents, its row names them and, for the "
            "landmark that is no agent's nearest, how much farther it is than each one's own nearest."
            if self.facts
            else ""
        )
        return (
            f"Give each of the {n_agents} agents {own} (1-{n_landmarks}) so that the summed distance is smallest. "
            f"{rows} in {unit}.{facts} Answer one line per agent, 'agent i: landmark'.\n"
        )

    def costs(self, view: WorldView, env: int) -> np.ndarray:
        """The numbers the prompt states: each agent's distance to each landmark, rounded.

        :param view: the world view of a batch
        :param env: which environment
        :return: integers, shape (n_agents, n_landmarks)
        """
        dist = np.linalg.norm(view.agent_pos[env][:, None] - view.landmark_pos[env][None], axis=-1)
        return np.rint(dist * self.scale).astype(np.int64)

    @staticmethod
    def conflict_facts(costs: np.ndarray) -> list[dict[str, Any] | None]:
        """The facts ``facts=True`` states about each agent's conflict, from the stated distances.

        :param costs: the distances the prompt states, shape (n_agents, n_landmarks)
            (:meth:`costs`)
        :return: per agent, None when no other agent has its nearest landmark; else a dict
            with ``nearest`` (landmark index), ``shared_with`` (the other agents with that
            nearest landmark, in index order), ``detour_to`` (the landmark no agent has nearest
            that is nearest this agent; None when every landmark is someone's nearest) and
            ``extra`` (agent index -> how much farther ``detour_to`` is than that agent's own
            nearest, for this agent and each sharer; empty without ``detour_to``)
        """
        costs = np.asarray(costs)
        nearest = np.argmin(costs, axis=1)  # first minimum: ties go to the lower landmark, as the rows are ordered
        unclaimed = [k for k in range(costs.shape[1]) if k not in set(nearest.tolist())]
        facts: list[dict[str, Any] | None] = []
        for i, k in enumerate(nearest.tolist()):
            shared = [j for j in range(len(costs)) if j != i and nearest[j] == k]
            if not shared:
                facts.append(None)
                continue
            detour = min(unclaimed, key=lambda u: (costs[i, u], u)) if unclaimed else None
            extra = {} if detour is None else {j: int(costs[j, detour] - costs[j, k]) for j in [i, *shared]}
            facts.append({"nearest": int(k), "shared_with": shared, "detour_to": detour, "extra": extra})
        return facts

    def describe(self, view: WorldView, env: int) -> str:
        """The per-step part: one row of distances per agent (with ``facts``, the conflict facts).

        :param view: the world view of a batch
        :param env: which environment
        :return: the text, without a trailing newline
        """
        costs = self.costs(view, env)
        facts = self.conflict_facts(costs) if self.facts else [None] * len(costs)
        lines = []
        for i, (row, fact) in enumerate(zip(costs, facts, strict=True)):
            order = np.argsort(row, kind="stable")  # stable: equal distances keep landmark order
            cells = [f"{k + 1}={row[k]}" for k in order] if self.ranked else [str(c) for c in row]
            line = f"{i + 1}: " + " ".join(cells)
            if fact is not None:
                others = " ".join(str(j + 1) for j in fact["shared_with"])
                line += f"; shares {fact['nearest'] + 1} with agent{'s' if len(fact['shared_with']) > 1 else ''} {others}"
                if fact["detour_to"] is not None:
                    extras = ", ".join(f"agent {j + 1} +{e}" for j, e in fact["extra"].items())
                    line += f"; to {fact['detour_to'] + 1}: {extras}"
            lines.append(line)
        return "\n".join(lines)

    def render(self, view: WorldView, env: int, n_actions: int | None = None) -> Prompt:
        """The prompt for one environment of a batch.

        :param view: the world view of the batch
        :param env: which environment
        :param n_actions: unused
        :return: the prompt, split into instructions and state
        """
        return Prompt(self.instructions(view.n_agents, view.landmark_pos.shape[1]), self.describe(view, env))

    # -- answer -----------------------------------------------------------------------------

    def cue(self, agent: int) -> str:
        """:return: text before agent ``agent``'s landmark in the answer (0-based index)"""
        return f"agent {agent + 1}: "

    def labels(self, n_landmarks: int) -> list[str]:
        """:return: the text of each landmark in an answer (1-based numbers)"""
        return [str(k + 1) for k in range(n_landmarks)]

    def format_answer(self, allocation: Sequence[int] | np.ndarray) -> str:
        """The answer text of an allocation.

        :param allocation: landmark index (0-based) of each agent
        :return: e.g. ``"agent 1: 3\\nagent 2: 1\\nagent 3: 2"``
        """
        return "\n".join(self.cue(i) + str(int(k) + 1) for i, k in enumerate(np.asarray(allocation).reshape(-1)))

    def parse_answer(self, text: str, n_agents: int, n_landmarks: int) -> np.ndarray:
        """Parse an allocation strictly; nothing of it is ever executed.

        Accepted: one ``agent i: k`` line per agent (``agent i: landmark k`` too), or a JSON list
        of ``n_agents`` landmark numbers or ``{"landmarks": [...]}``, optionally in a code fence.

        :param text: the model's answer
        :param n_agents: number of agents
        :param n_landmarks: number of landmarks
        :return: landmark index (0-based) of each agent, shape (n_agents,)
        :raises AnswerParseError: for a malformed answer, a landmark that does not exist, or
            one landmark given to two agents while there are enough landmarks
        """
        numbers = parse_labelled_answer(text, n_agents, _LINE, "landmarks", "landmark")
        return check_allocation(np.asarray(numbers, dtype=np.int64) - 1, n_landmarks, text)


class AllocationExecutor:
    """Keeps each world's allocation for ``allocate_every`` calls and lets A* execute it.

    Worlds are recognised by their landmark positions (static within a simple_spread episode),
    so the memory works whichever subset of environments a caller passes, and a new episode
    is always asked anew.

    :param task: the task adapter (for the executor)
    :param allocate_every: planner calls an allocation is used for before the model is asked
        again (1: every call asks)
    :param executor: the path planner; :class:`~sb3_qmix.planners.AStarPlanner` when None
    :param max_worlds: worlds remembered at most (least recently used forgotten first)
    """

    def __init__(self, task: object, allocate_every: int = 1, executor: object | None = None, max_worlds: int = 4096) -> None:
        from sb3_qmix.planners.astar import AStarPlanner

        if allocate_every < 1:
            raise ValueError(f"allocate_every must be >= 1, got {allocate_every}")
        self.allocate_every = int(allocate_every)
        self.executor = executor if executor is not None else AStarPlanner(task=task)  # type: ignore[arg-type]
        self.max_worlds = int(max_worlds)
        self._memory: OrderedDict[bytes, tuple[np.ndarray, int]] = OrderedDict()
        #: the allocation each environment of the last call executed, shape (n_envs, n_agents)
        self.last_allocation: np.ndarray | None = None

    def reset(self) -> None:
        """Forget every remembered allocation."""
        self._memory.clear()

    @staticmethod
    def _key(landmarks: np.ndarray) -> bytes:
        return np.round(np.asarray(landmarks, dtype=np.float64), 4).tobytes()

    def plan(self, obs: np.ndarray, action_mask: np.ndarray, allocate: Callable[[np.ndarray], np.ndarray]) -> np.ndarray:
        """Joint actions that carry out each world's allocation.

        :param obs: per-agent observations, shape (n_envs, n_agents, obs_dim)
        :param action_mask: available actions, shape (n_envs, n_agents, n_actions)
        :param allocate: asks the model for the allocations of the given environments (indices)
            and returns them, shape (len(envs), n_agents); may raise PlannerError
        :return: actions, shape (n_envs, n_agents)
        """
        view = self.executor.task.parse(obs)  # type: ignore[attr-defined]
        keys = [self._key(view.landmark_pos[e]) for e in range(view.n_envs)]
        allocation = np.empty((view.n_envs, view.n_agents), dtype=np.int64)
        ask = []
        for e, key in enumerate(keys):
            held = self._memory.get(key)
            if held is None or held[1] >= self.allocate_every:
                ask.append(e)
            else:
                allocation[e] = held[0]
        if ask:
            allocation[ask] = allocate(np.asarray(ask))
        for e, key in enumerate(keys):
            uses = 1 if e in ask else self._memory[key][1] + 1
            self._memory[key] = (allocation[e].copy(), uses)
            self._memory.move_to_end(key)
        while len(self._memory) > self.max_worlds:
            self._memory.popitem(last=False)
        self.last_allocation = allocation
        return self.executor.plan_assigned(obs, action_mask, allocation)  # type: ignore[attr-defined]
