"""The planning prompt an LLM planner is asked, and the answer format it is parsed back from.

One object, :class:`PlanningPrompt`, owns both directions so that the prompt text, the
fine-tuning records (:mod:`sb3_qmix.finetune`), local constrained decoding
(:class:`~sb3_qmix.planners.LLMPlanner`) and servers (:class:`~sb3_qmix.planners.OpenAIPlanner`)
can never disagree. It generalises the paper's prompt (``There are 3 agents ... The possible
actions are: 0: nothing, 1: left, ...``) to any number of agents and adds what the paper left
out: each agent's velocity (an action first moves an agent one step later) and the landmarks
and other agents relative to it.

Kept compact on purpose: Gemma's tokenizer spends one token per digit, and a local model's
latency grows with every token, so coordinates are integers (hundredths of a unit by default).
The allocation mode's prompt, :class:`~sb3_qmix.planners.allocation.AllocationPrompt`, is a
sibling with the same interface.

Override by subclassing (e.g. ``describe`` for another observation layout) and passing an
instance as ``prompt=`` to the planners and to :func:`sb3_qmix.finetune.collect_expert_dataset`.
Nothing here imports transformers.
"""

from __future__ import annotations

import json
import re
from collections.abc import Sequence
from typing import Any, NamedTuple

import numpy as np

from sb3_qmix.planners.tasks import PointMassDynamics, WorldView


class PlannerError(RuntimeError):
    """A planner could not produce a joint action (server down, timeout, unparsable answer).

    Callers that consult a planner for exploration catch it and fall back to the learner's
    own action.
    """


class AnswerParseError(PlannerError, ValueError):
    """An answer text is not a valid joint action for the agents and their action mask."""


class Prompt(NamedTuple):
    """A planning prompt split where its fixed part ends.

    :param instructions: the part that depends only on the task size (the same for every
        step), so a local model can compute it once and reuse its key/value cache
    :param state: the part that describes one world state
    """

    instructions: str
    state: str

    @property
    def text(self) -> str:
        """:return: the whole user message"""
        return self.instructions + self.state


class ConversationTemplate(NamedTuple):
    """Text around the user message: a chat template reduced to what a planner needs.

    :param before: text before the user message (including any BOS token text)
    :param after: text after it, up to where the model's answer starts
    """

    before: str
    after: str

    def wrap(self, user_message: str) -> str:
        """:return: the full prompt text for ``user_message``"""
        return self.before + user_message + self.after

    @classmethod
    def from_tokenizer(cls, tokenizer: Any) -> ConversationTemplate | None:
        """Reduce a tokenizer's own chat template (Jinja) to ``before``/``after``.

        :param tokenizer: a Hugging Face tokenizer
        :return: the template, or None when the tokenizer has no chat template
        """
        if not getattr(tokenizer, "chat_template", None):
            return None
        sentinel = "\u2063SB3QMIX_USER_MESSAGE\u2063"  # never produced by a template itself
        text = tokenizer.apply_chat_template(
            [{"role": "user", "content": sentinel}], tokenize=False, add_generation_prompt=True
        )
        if not isinstance(text, str) or text.count(sentinel) != 1:
            raise ValueError(
                "The tokenizer's chat template does not render a single user message verbatim; "
                "pass chat_template= one of CONVERSATION_TEMPLATES or a ConversationTemplate."
            )
        before, after = text.split(sentinel)
        return cls(before, after)


#: Gemma's turn format (the GGUF file of the default model carries no chat template).
GEMMA_CHAT_TEMPLATE = (
    "{{ bos_token }}{% for message in messages %}"
    "{% set role = 'model' if message['role'] == 'assistant' else message['role'] %}"
    "<start_of_turn>{{ role }}\n{{ message['content'] | trim }}<end_of_turn>\n"
    "{% endfor %}{% if add_generation_prompt %}<start_of_turn>model\n{% endif %}"
)

#: Conversation templates for models whose tokenizer has no chat template, by name. Vicuna's
#: is FastChat's ``vicuna_v1.1`` (what the paper used); ``plain`` suits base models.
CONVERSATION_TEMPLATES: dict[str, ConversationTemplate] = {
    "gemma": ConversationTemplate("<bos><start_of_turn>user\n", "<end_of_turn>\n<start_of_turn>model\n"),
    "vicuna": ConversationTemplate(
        "A chat between a curious user and an artificial intelligence assistant. The assistant gives "
        "helpful, detailed, and polite answers to the user's questions. USER: ",
        " ASSISTANT:",
    ),
    "plain": ConversationTemplate("", "\n\n"),
}


def conversation_template(
    tokenizer: Any, name_or_path: str | None = None, template: str | ConversationTemplate | None = None
) -> ConversationTemplate:
    """Pick the conversation template for a model.

    :param tokenizer: the model's tokenizer; its own chat template wins when ``template`` is None
    :param name_or_path: the model's name, used to recognise models without a chat template
        (``vicuna`` in the name selects FastChat's Vicuna template, ``gemma`` Gemma's)
    :param template: a ConversationTemplate, or a name in :data:`CONVERSATION_TEMPLATES`
    :return: the template
    """
    if isinstance(template, ConversationTemplate):
        return template
    if template is not None:
        if template not in CONVERSATION_TEMPLATES:
            raise ValueError(
                f"Unknown conversation template {template!r}; use one of {sorted(CONVERSATION_TEMPLATES)} "
                "or pass a ConversationTemplate(before, after)."
            )
        return CONVERSATION_TEMPLATES[template]
    own = ConversationTemplate.from_tokenizer(tokenizer)
    if own is not None:
        return own
    name = (name_or_path or "").lower()
    for key in ("vicuna", "gemma"):
        if key in name:
            return CONVERSATION_TEMPLATES[key]
    return CONVERSATION_TEMPLATES["plain"]


def action_meanings(dynamics: PointMassDynamics) -> list[str]:
    """Name each discrete action by its direction (MPE: stay, left, right, down, up).

    :param dynamics: the task's movement physics
    :return: one short description per action
    """
    names = []
    for dx, dy in np.asarray(dynamics.action_dirs):
        if dx == 0 and dy == 0:
            names.append("stay")
        elif dy == 0:
            names.append("left (-x)" if dx < 0 else "right (+x)")
        elif dx == 0:
            names.append("down (-y)" if dy < 0 else "up (+y)")
        else:
            names.append(f"move ({dx:+g},{dy:+g})")
    return names


_LINE = re.compile(r"agent\s*(\d+)\s*[:=]\s*(-?\d+)", re.IGNORECASE)
_FENCE = re.compile(r"^```[a-zA-Z]*\s*|\s*```$")
#: answers and numbers longer than this are refused before anything parses them
_MAX_ANSWER_CHARS = 65536
_MAX_DIGITS = 9


def _number(digits: str, text: str) -> int:
    """An answer's integer, refused when it cannot be an agent, action or landmark number."""
    if len(digits.lstrip("-")) > _MAX_DIGITS:
        raise AnswerParseError(f"answer number {digits[:20]}... has more than {_MAX_DIGITS} digits: {text[:200]!r}")
    return int(digits)


def parse_labelled_answer(
    text: str, n_agents: int, line: re.Pattern[str] = _LINE, json_key: str = "actions", what: str = "action"
) -> list[int]:
    """Parse one number per agent from a model's answer text, strictly; both modes' parsers use it.

    Accepted: one ``agent i: k`` line per agent (``line`` decides the exact form; each agent
    once, nothing else), or a JSON list of ``n_agents`` integers or ``{json_key: [...]}``,
    each optionally inside a Markdown code fence. Whatever else a server returns (an empty
    answer, JSON that does not parse, numbers of any size, deep nesting, non-strings) is an
    :class:`AnswerParseError`, never another exception.

    :param text: the model's answer
    :param n_agents: number of agents
    :param line: the line pattern, with the agent number and the answer number as groups 1 and 2
    :param json_key: the key of the list in a JSON object answer
    :param what: what each number is (``"action"``, ``"landmark"``), for the messages
    :return: one number per agent, as written (not yet checked against the task)
    :raises AnswerParseError: naming what is wrong with the answer
    """
    if not isinstance(text, str):
        raise AnswerParseError(f"answer must be text, got {type(text).__name__}")
    if len(text) > _MAX_ANSWER_CHARS:
        raise AnswerParseError(f"answer of {len(text)} characters is longer than any valid answer: {text[:200]!r}")
    body = _FENCE.sub("", text.strip()).strip()
    if not body:
        raise AnswerParseError(f"answer is empty: {text!r}")
    if body[0] in "[{":
        try:
            value = json.loads(body)
        except json.JSONDecodeError as err:
            raise AnswerParseError(f"answer looks like JSON but is not ({err.msg}): {text[:200]!r}") from None
        except (ValueError, RecursionError) as err:  # e.g. an integer of more than 4,300 digits
            raise AnswerParseError(f"answer is JSON that cannot be read ({err}): {text[:200]!r}") from None
        if isinstance(value, dict):
            value = value.get(json_key)
        if not (isinstance(value, list) and all(isinstance(a, int) and not isinstance(a, bool) for a in value)):
            raise AnswerParseError(f"JSON answer must be a list of {what} numbers or {{{json_key!r}: [...]}}: {text[:200]!r}")
        for a in value:
            _number(str(a), text)
        numbers = list(value)
    else:
        found: dict[int, int] = {}
        for row in filter(None, (ln.strip() for ln in body.splitlines())):
            match = line.fullmatch(row)
            if match is None:
                raise AnswerParseError(
                    f"answer line {row[:80]!r} is not of the form 'agent i: {what}' (answer {text[:200]!r})"
                )
            agent = _number(match.group(1), text)
            if agent in found:
                raise AnswerParseError(f"agent {agent} appears twice in the answer {text[:200]!r}")
            found[agent] = _number(match.group(2), text)
        if sorted(found) != list(range(1, n_agents + 1)):
            raise AnswerParseError(
                f"answer must give agents 1..{n_agents} exactly once, got agents {sorted(found)[:20]} in {text[:200]!r}"
            )
        numbers = [found[i + 1] for i in range(n_agents)]
    if len(numbers) != n_agents:
        raise AnswerParseError(f"answer has {len(numbers)} {what}s for {n_agents} agents: {text[:200]!r}")
    return numbers


class PlanningPrompt:
    """The planning prompt for a point-mass world (simple_spread) and its answer format.

    Prompt (N agents, coordinates as integers in units of ``1 / scale``; one line per agent)::

        You control 3 agents in a 2D world with 3 landmarks. ...
        Actions: 0 stay, 1 left (-x), 2 right (+x), 3 down (-y), 4 up (+y). ...
        agent 1 at -3,5 velocity 1,0; landmarks 2,-4 10,3 -5,8; agents 3,1 -6,2
        ...

    Answer: one line per agent, ``agent 1: 2`` (see :meth:`format_answer`). A local model is
    scored for each agent right after the cue ``agent i: `` (:meth:`cue`), so the answer needs
    no free-form generation; a server's free text is parsed with :meth:`parse_answer`.

    :param scale: coordinates and velocities are written as ``round(value * scale)``; 100
        (hundredths, the default) keeps the rounding below what changes A*'s choice in most
        states; 10 (tenths) gives shorter prompts that lose more of the state
    :param action_meanings: description of each action; derived from the task's
        ``action_dirs`` when None
    """

    #: changes whenever the text format changes, so stored datasets can be checked against it
    version = "pp1"
    #: the planner mode this prompt serves
    mode = "actions"

    def __init__(self, scale: float = 100.0, action_meanings: Sequence[str] | None = None) -> None:
        if scale <= 0:
            raise ValueError(f"scale must be positive, got {scale}")
        self.scale = float(scale)
        self.action_meanings = list(action_meanings) if action_meanings is not None else None

    def config(self) -> dict[str, Any]:
        """:return: the constructor arguments, as recorded with an adapter"""
        return {"scale": self.scale, "action_meanings": self.action_meanings}

    # -- prompt -----------------------------------------------------------------------------

    def meanings(self, n_actions: int) -> list[str]:
        """:return: the description of each of ``n_actions`` actions"""
        meanings = self.action_meanings or action_meanings(PointMassDynamics())
        if len(meanings) < n_actions:
            raise ValueError(
                f"PlanningPrompt knows {len(meanings)} action meanings but the task has {n_actions} actions; "
                "pass action_meanings= with one description per action."
            )
        return list(meanings[:n_actions])

    def instructions(self, n_agents: int, n_landmarks: int, n_actions: int) -> str:
        """The fixed part of the prompt: task, units, action meanings, answer format.

        :param n_agents: number of agents
        :param n_landmarks: number of landmarks
        :param n_actions: number of discrete actions per agent
        :return: the text, ending with a newline
        """
        actions = ", ".join(f"{a} {m}" for a, m in enumerate(self.meanings(n_actions)))
        unit = {10.0: "tenths of a unit", 100.0: "hundredths of a unit"}.get(self.scale, f"units of 1/{self.scale:g}")
        return (
            f"You control {n_agents} agents in a 2D world with {n_landmarks} landmarks. The team is rewarded "
            "when every landmark has an agent close to it and penalised when agents collide. "
            f"Numbers are integers in {unit}; x grows to the right, y upwards. Each agent's line gives its "
            "position, its velocity, and the landmarks and other agents relative to it. "
            f"Actions: {actions}. Answer with one line per agent, 'agent i: action', and nothing else.\n"
        )

    def _pair(self, xy: np.ndarray) -> str:
        x, y = np.rint(np.asarray(xy, dtype=np.float64) * self.scale).astype(np.int64)
        return f"{x},{y}"

    def describe(self, view: WorldView, env: int) -> str:
        """The per-step part: one line per agent.

        :param view: the world view of a batch (see :class:`~sb3_qmix.planners.WorldView`)
        :param env: which environment of the batch to describe
        :return: the text, without a trailing newline
        """
        pos, vel, landmarks = view.agent_pos[env], view.agent_vel[env], view.landmark_pos[env]
        lines = []
        for i in range(len(pos)):
            rel_landmarks = " ".join(self._pair(p - pos[i]) for p in landmarks)
            rel_agents = " ".join(self._pair(pos[j] - pos[i]) for j in range(len(pos)) if j != i)
            line = f"agent {i + 1} at {self._pair(pos[i])} velocity {self._pair(vel[i])}; landmarks {rel_landmarks}"
            lines.append(line + (f"; agents {rel_agents}" if rel_agents else ""))
        return "\n".join(lines)

    def render(self, view: WorldView, env: int, n_actions: int) -> Prompt:
        """The prompt for one environment of a batch.

        :param view: the world view of the batch
        :param env: which environment
        :param n_actions: number of discrete actions per agent
        :return: the prompt, split into instructions and state
        """
        return Prompt(
            self.instructions(view.n_agents, view.landmark_pos.shape[1], n_actions),
            self.describe(view, env),
        )

    # -- answer -----------------------------------------------------------------------------

    def cue(self, agent: int) -> str:
        """Text that precedes agent ``agent``'s action in the answer (0-based index).

        :param agent: agent index
        :return: the cue, ending right before the action label
        """
        return f"agent {agent + 1}: "

    def labels(self, n_actions: int) -> list[str]:
        """:return: the text of each action in an answer (its index)"""
        return [str(a) for a in range(n_actions)]

    def format_answer(self, actions: Sequence[int] | np.ndarray) -> str:
        """The answer text for a joint action, as fine-tuning targets and servers write it.

        :param actions: one action per agent, shape (n_agents,)
        :return: e.g. ``"agent 1: 2\\nagent 2: 4\\nagent 3: 0"``
        """
        labels = self.labels(int(np.max(actions)) + 1)
        return "\n".join(self.cue(i) + labels[int(a)] for i, a in enumerate(np.asarray(actions).reshape(-1)))

    def parse_answer(self, text: str, n_agents: int, action_mask: np.ndarray | None = None) -> np.ndarray:
        """Parse an answer strictly; nothing of it is ever executed.

        Accepted: one ``agent i: a`` line per agent (each agent once, nothing else), a JSON
        list of ``n_agents`` integers (the paper's format) or ``{"actions": [...]}``, each
        optionally inside a Markdown code fence.

        :param text: the model's answer
        :param n_agents: number of agents
        :param action_mask: available actions, shape (n_agents, n_actions); when given, every
            action must be available under it
        :return: actions, shape (n_agents,), int64
        :raises AnswerParseError: naming what is wrong with the answer (see
            :func:`parse_labelled_answer`) or an action the mask forbids
        """
        actions = parse_labelled_answer(text, n_agents, _LINE, "actions", "action")
        result = np.asarray(actions, dtype=np.int64)
        if action_mask is not None:
            mask = np.asarray(action_mask).astype(bool)
            n_actions = mask.shape[-1]
            for i, a in enumerate(result):
                if not (0 <= a < n_actions and mask[i, a]):
                    raise AnswerParseError(
                        f"action {a} of agent {i + 1} is not available (available: {np.flatnonzero(mask[i]).tolist()}) "
                        f"in answer {text!r}"
                    )
        return result
