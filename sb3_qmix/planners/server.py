"""OpenAIPlanner: ask any OpenAI-compatible chat-completions server (vLLM, llama.cpp, Ollama).

Only the standard library is used (``urllib``), so no client package is needed. Answers are
parsed strictly by :meth:`PlanningPrompt.parse_answer` and checked against the action mask
(in allocation mode by :meth:`AllocationPrompt.parse_answer`: every agent an existing landmark,
no landmark twice); nothing a server returns is executed. Transient failures (timeouts, refused connections,
HTTP 5xx/429, malformed or unparsable answers) are retried a bounded number of times, then
:class:`~sb3_qmix.planners.PlannerError` is raised, which the expert callback counts before
falling back to the learner's own action.
"""

from __future__ import annotations

import ipaddress
import json
import time
import urllib.error
import urllib.request
from collections.abc import Mapping
from concurrent.futures import ThreadPoolExecutor
from threading import Lock
from typing import Any
from urllib.parse import urlsplit

import numpy as np

from sb3_qmix.planners.allocation import AllocationExecutor, AllocationPrompt, observation_array
from sb3_qmix.planners.base import BasePlanner
from sb3_qmix.planners.prompts import AnswerParseError, PlannerError, PlanningPrompt
from sb3_qmix.planners.tasks import TaskLike

_RETRY_STATUS = {408, 409, 425, 429, 500, 502, 503, 504}


class _Transient(Exception):
    """A failure worth another attempt."""


def _is_loopback(host: str | None) -> bool:
    if host in (None, ""):
        return False
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host.strip("[]")).is_loopback
    except ValueError:
        return False


class OpenAIPlanner(BasePlanner):
    """Plan by asking an OpenAI-compatible ``/chat/completions`` endpoint.

    .. code-block:: python

        planner = OpenAIPlanner("http://127.0.0.1:8000/v1", model="lmsys/vicuna-7b-v1.5")  # vLLM
        planner = OpenAIPlanner("http://127.0.0.1:11434/v1", model="gemma3:270m")          # Ollama

    One request per environment; a batch is sent concurrently (``max_workers``), which lets
    servers such as vLLM batch them.

    :param base_url: the server's OpenAI API root, e.g. ``http://127.0.0.1:8080/v1``
    :param model: the model name the server knows
    :param task: task adapter, its name, or an env to look it up from
    :param mode: ``"actions"``: the server names every agent's move; ``"allocate"``: it names
        every agent's landmark (:class:`~sb3_qmix.planners.allocation.AllocationPrompt`) and
        :class:`~sb3_qmix.planners.AStarPlanner` executes the allocation. An answer naming a
        missing landmark or one landmark for two agents is an invalid answer (retried, then
        :class:`~sb3_qmix.planners.PlannerError`)
    :param prompt: prompt and answer format, shared with :class:`LLMPlanner` and fine-tuning;
        the mode's default when None
    :param allocate_every: allocation mode: planner calls an allocation is executed for before
        the server is asked again about the same world
    :param api_key: sent as ``Authorization: Bearer ...`` when given
    :param timeout: seconds a connection or read may block before the attempt fails
    :param max_retries: further attempts after a transient failure (total attempts = 1 + this)
    :param backoff: seconds before the first retry, doubled for each later one
    :param temperature: sampling temperature asked of the server (0: greedy)
    :param max_tokens: answer budget; ``12 * n_agents + 16`` when None
    :param response_format: None (plain text lines), ``"json_schema"`` or ``"json_object"``:
        ask the server for structured output (vLLM, llama.cpp) whose schema allows exactly the
        available actions of each agent
    :param system_prompt: an optional system message
    :param max_workers: concurrent requests per batch
    :param extra_body: more fields for the request body (e.g. ``{"top_k": 1}``)
    """

    def __init__(
        self,
        base_url: str = "http://127.0.0.1:8080/v1",
        model: str = "default",
        *,
        task: TaskLike = "simple_spread",
        mode: str = "actions",
        prompt: PlanningPrompt | AllocationPrompt | None = None,
        allocate_every: int = 1,
        api_key: str | None = None,
        timeout: float = 30.0,
        max_retries: int = 2,
        backoff: float = 0.5,
        temperature: float = 0.0,
        max_tokens: int | None = None,
        response_format: str | None = None,
        system_prompt: str | None = None,
        max_workers: int = 4,
        extra_body: Mapping[str, Any] | None = None,
    ) -> None:
        super().__init__(task)
        parts = urlsplit(base_url)
        if parts.scheme not in ("http", "https") or not parts.netloc:
            raise ValueError(f"base_url must be an http(s) URL such as 'http://127.0.0.1:8080/v1', got {base_url!r}")
        if response_format not in (None, "json_schema", "json_object"):
            raise ValueError(f"response_format must be None, 'json_schema' or 'json_object', got {response_format!r}")
        if timeout <= 0 or max_retries < 0 or backoff < 0 or max_workers < 1:
            raise ValueError("need timeout > 0, max_retries >= 0, backoff >= 0 and max_workers >= 1")
        self.url = base_url.rstrip("/") + "/chat/completions"
        if mode not in ("actions", "allocate"):
            raise ValueError(f"mode must be 'actions' or 'allocate', got {mode!r}")
        self.model = model
        self.mode = mode
        self.prompt = prompt if prompt is not None else (PlanningPrompt() if mode == "actions" else AllocationPrompt())
        if getattr(self.prompt, "mode", "actions") != mode:
            raise ValueError(f"prompt {type(self.prompt).__name__} is for mode={self.prompt.mode!r}, not mode={mode!r}")
        self.allocator = AllocationExecutor(self.task, allocate_every) if mode == "allocate" else None
        self.api_key = api_key
        self.timeout = float(timeout)
        self.max_retries = int(max_retries)
        self.backoff = float(backoff)
        self.temperature = float(temperature)
        self.max_tokens = max_tokens
        self.response_format = response_format
        self.system_prompt = system_prompt
        self.max_workers = int(max_workers)
        self.extra_body = dict(extra_body or {})
        # a loopback server must not be sent through an HTTP proxy set in the environment
        handlers = [urllib.request.ProxyHandler({})] if _is_loopback(parts.hostname) else []
        self._opener = urllib.request.build_opener(*handlers)
        self._lock = Lock()
        #: counters: ``requests`` sent, ``retries``, ``invalid`` (answers that did not parse),
        #: ``failures`` (environments given up on), ``seconds`` spent waiting for the server
        self.stats = {"requests": 0, "retries": 0, "invalid": 0, "failures": 0, "seconds": 0.0}

    # -- one request -------------------------------------------------------------------------

    def _body(self, text: str, n_agents: int, action_mask: np.ndarray) -> dict[str, Any]:
        messages = [{"role": "system", "content": self.system_prompt}] if self.system_prompt else []
        messages.append({"role": "user", "content": text})
        body: dict[str, Any] = {
            "model": self.model,
            "messages": messages,
            "temperature": self.temperature,
            "max_tokens": self.max_tokens or 12 * n_agents + 16,
            "stream": False,
        }
        if self.response_format is not None and self.mode == "allocate":
            n_landmarks = action_mask.shape[-1]  # in allocation mode the "mask" is over landmarks
            schema = {
                "type": "object",
                "properties": {
                    "landmarks": {
                        "type": "array",
                        "items": {"enum": list(range(1, n_landmarks + 1))},
                        "uniqueItems": n_agents <= n_landmarks,
                        "minItems": n_agents,
                        "maxItems": n_agents,
                    }
                },
                "required": ["landmarks"],
                "additionalProperties": False,
            }
        elif self.response_format is not None:
            schema = {
                "type": "object",
                "properties": {
                    "actions": {
                        "type": "array",
                        "prefixItems": [{"enum": np.flatnonzero(m).tolist()} for m in action_mask],
                        "items": False,
                        "minItems": n_agents,
                        "maxItems": n_agents,
                    }
                },
                "required": ["actions"],
                "additionalProperties": False,
            }
        if self.response_format == "json_schema":
            body["response_format"] = {"type": "json_schema", "json_schema": {"name": "joint_action", "schema": schema}}
        elif self.response_format == "json_object":  # llama.cpp's and llama-cpp-python's spelling
            body["response_format"] = {"type": "json_object", "schema": schema}
        body.update(self.extra_body)
        return body

    def _post(self, body: dict[str, Any]) -> str:
        """Send one request and return the answer text, classifying every failure."""
        headers = {"Content-Type": "application/json", "Accept": "application/json"}
        if self.api_key:
            headers["Authorization"] = f"Bearer {self.api_key}"
        request = urllib.request.Request(self.url, data=json.dumps(body).encode(), headers=headers, method="POST")
        start = time.perf_counter()
        try:
            with self._opener.open(request, timeout=self.timeout) as response:
                raw = response.read()
        except urllib.error.HTTPError as err:
            detail = err.read()[:300].decode("utf-8", "replace")
            message = f"HTTP {err.code} from {self.url}: {detail}"
            if err.code in _RETRY_STATUS:
                raise _Transient(message) from None
            hint = " (the server may not support response_format; try response_format=None)" if (
                err.code == 400 and self.response_format
            ) else ""  # fmt: skip
            raise PlannerError(message + hint) from None
        except TimeoutError as err:  # socket.timeout is TimeoutError since Python 3.10
            raise _Transient(f"no answer from {self.url} within {self.timeout} s") from err
        except urllib.error.URLError as err:
            raise _Transient(f"cannot reach {self.url}: {err.reason}") from err
        except (ConnectionError, OSError) as err:  # reset / broken connections mid-response
            raise _Transient(f"connection to {self.url} failed: {err}") from err
        finally:
            with self._lock:
                self.stats["requests"] += 1
                self.stats["seconds"] += time.perf_counter() - start
        try:
            content = json.loads(raw)["choices"][0]["message"]["content"]
        except (ValueError, KeyError, IndexError, TypeError):
            raise _Transient(f"malformed chat-completions response from {self.url}: {raw[:200]!r}") from None
        if not isinstance(content, str):
            raise _Transient(f"chat-completions response without text content from {self.url}: {raw[:200]!r}")
        return content

    def ask(self, text: str, n_agents: int, action_mask: np.ndarray) -> np.ndarray:
        """Ask for one environment's joint action, retrying transient failures.

        :param text: the user message (a rendered planning prompt)
        :param n_agents: number of agents
        :param action_mask: available actions, shape (n_agents, n_actions); in allocation mode
            any array of shape (n_agents, n_landmarks)
        :return: actions, shape (n_agents,), valid under the mask; in allocation mode each
            agent's landmark (0-based), distinct while there are enough
        :raises PlannerError: after ``1 + max_retries`` failed attempts, or at once for a
            non-transient HTTP error (e.g. 401, 404)
        """
        body = self._body(text, n_agents, action_mask)
        if self.mode == "allocate":
            n_landmarks = action_mask.shape[-1]
            parse = lambda answer: self.prompt.parse_answer(answer, n_agents, n_landmarks)  # noqa: E731
        else:
            parse = lambda answer: self.prompt.parse_answer(answer, n_agents, action_mask)  # noqa: E731
        last: Exception | None = None
        for attempt in range(self.max_retries + 1):
            if attempt:
                with self._lock:
                    self.stats["retries"] += 1
                time.sleep(self.backoff * 2 ** (attempt - 1))
            try:
                return parse(self._post(body))
            except AnswerParseError as err:
                with self._lock:
                    self.stats["invalid"] += 1
                last = err
            except _Transient as err:
                last = err
        with self._lock:
            self.stats["failures"] += 1
        raise PlannerError(f"OpenAIPlanner gave up after {self.max_retries + 1} attempts: {last}") from last

    # -- the planner interface ------------------------------------------------------------------

    def _plan(self, obs: np.ndarray, action_mask: np.ndarray) -> np.ndarray:
        if self.allocator is not None:
            return self.allocator.plan(obs, action_mask, lambda envs: self.allocate(obs[envs]))
        return self._ask_all(obs, action_mask)

    def allocate(self, obs: np.ndarray | Mapping[str, np.ndarray]) -> np.ndarray:
        """Ask the server for each environment's allocation (allocation mode).

        :param obs: per-agent observations, shape (n_envs, n_agents, obs_dim) or (n_agents,
            obs_dim), or the Dict observation that :meth:`predict` takes
        :return: landmark index (0-based) of each agent, shape (n_envs, n_agents)
        :raises PlannerError: when an environment's answer stays invalid or the server fails
        """
        obs = observation_array(obs)
        view = self.task.parse(obs)
        return self._ask_all(obs, np.ones((view.n_envs, view.n_agents, view.landmark_pos.shape[1]), dtype=np.int8))

    def _ask_all(self, obs: np.ndarray, action_mask: np.ndarray) -> np.ndarray:
        view = self.task.parse(obs)
        n_envs, n_agents, n_actions = action_mask.shape
        texts = [self.prompt.render(view, e, n_actions).text for e in range(n_envs)]
        if n_envs == 1 or self.max_workers == 1:
            return np.stack([self.ask(t, n_agents, m) for t, m in zip(texts, action_mask, strict=True)])
        with ThreadPoolExecutor(max_workers=min(self.max_workers, n_envs)) as pool:
            futures = [pool.submit(self.ask, t, n_agents, m) for t, m in zip(texts, action_mask, strict=True)]
            return np.stack([f.result() for f in futures])  # the first PlannerError propagates
