"""LLMPlanner: a Hugging Face causal LM as expert planner, decoded under constraints.

Two modes, one mechanism:

- ``mode="actions"`` (the paper's): the model picks each agent's next move;
  :class:`~sb3_qmix.planners.prompts.PlanningPrompt` describes the world, the answer tokens are
  the action labels, and unavailable actions get ``-inf``.
- ``mode="allocate"``: the model picks each agent's landmark from the pairing distances
  (:class:`~sb3_qmix.planners.allocation.AllocationPrompt`); the answer tokens are the landmark
  labels, decoded into distinct landmarks (:func:`~sb3_qmix.planners.allocation.decode_allocation`),
  and :class:`~sb3_qmix.planners.AStarPlanner` plans the paths to them.

How one query runs (``n_envs`` environments of ``N`` agents): the prompt's fixed instructions
are run through the model once and their key/value cache reused; each environment becomes one
row of a tree-shaped batch with one answer branch per agent, so one forward pass scores every
agent of every environment (:mod:`sb3_qmix.planners.llm_scoring`); only the allowed answer
tokens' head rows are scored. The answer is valid by construction and the model's text is never
executed. Loading and the offline default model are in :mod:`sb3_qmix.planners.llm_loading`.
An optional persistent answer cache (``cache=``) answers repeated prompts without the model.
"""

from __future__ import annotations

import hashlib
import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from sb3_qmix.planners.allocation import AllocationExecutor, AllocationPrompt, decode_allocation, observation_array
from sb3_qmix.planners.answer_cache import AnswerCache, cache_key
from sb3_qmix.planners.base import BasePlanner
from sb3_qmix.planners.llm_loading import (  # noqa: F401  (re-exported: the public names of sb3_qmix.planners.llm)
    DEFAULT_MODEL,
    PLANNER_CONFIG_FILE,
    _require,
    cache_dir,
    convert_gguf,
    default_gguf_path,
    default_model_path,
    load_causal_lm,
    read_planner_config,
    resolve_dtype,
    tiny_random_llm,
)
from sb3_qmix.planners.llm_scoring import (  # noqa: F401  (re-exported)
    TreeBatch,
    _fork_cache,
    answer_hidden_states,
    build_tree_batch,
    decoder_of,
    head_logits,
    prefix_key_values,
)
from sb3_qmix.planners.prompts import (
    ConversationTemplate,
    PlannerError,
    PlanningPrompt,
    Prompt,
    conversation_template,
)
from sb3_qmix.planners.tasks import TaskLike

if TYPE_CHECKING:
    import torch

#: the planner modes: the paper's per-step actions, or task allocation executed by A*
MODES = ("actions", "allocate")
#: the inference backends (``"auto"`` picks one, see :func:`choose_backend`)
BACKENDS = ("auto", "torch", "llama.cpp")
_read_planner_config = read_planner_config  # the former private name


def default_prompt(mode: str, config: Mapping[str, Any] | None = None) -> PlanningPrompt | AllocationPrompt:
    """The prompt a mode uses unless told otherwise.

    :param mode: ``"actions"`` or ``"allocate"``
    :param config: constructor arguments (as recorded with an adapter)
    :return: a :class:`PlanningPrompt` or an :class:`AllocationPrompt`
    """
    if mode not in MODES:
        raise ValueError(f"mode must be one of {MODES}, got {mode!r}")
    return (PlanningPrompt if mode == "actions" else AllocationPrompt)(**dict(config or {}))


def check_adapter_record(recorded: Mapping[str, Any], mode: str, prompt: Any, adapter: Any) -> None:
    """Refuse to plan with an adapter under another mode or prompt format than it was trained with.

    :param recorded: what :func:`read_planner_config` returned for the adapter
    :param mode: the planner's mode
    :param prompt: the planner's prompt
    :param adapter: the adapter folder (for the message)
    :raises ValueError: naming both modes or prompt versions and the fix
    """
    trained_mode = recorded.get("mode", "actions")  # adapters from before the modes were action adapters
    if trained_mode != mode:
        raise ValueError(
            f"The adapter in {adapter} was fine-tuned for mode={trained_mode!r}, not mode={mode!r}: its answers "
            f"mean something else. Fix: LLMPlanner(adapter=..., mode={trained_mode!r}), or fine-tune an adapter "
            f"for mode={mode!r}."
        )
    trained_version = recorded.get("prompt_format")
    if trained_version is not None and trained_version != prompt.version:
        raise ValueError(
            f"The adapter in {adapter} was fine-tuned on prompt format {trained_version!r}, but this planner's prompt "
            f"is {prompt.version!r} ({type(prompt).__name__}). Fix: use the prompt it was trained with, or fine-tune "
            "again on a dataset collected with this prompt."
        )


def _adapter_identity(adapter: str | os.PathLike | None) -> str | None:
    """A digest of an adapter's weights and ``adapter_config.json``, so a retrained or rescaled adapter misses the cache."""
    if adapter is None:
        return None
    digest = hashlib.sha256()
    for path in sorted(Path(adapter).glob("adapter_model.*")) + [Path(adapter) / "adapter_config.json"]:
        if path.is_file():
            digest.update(path.name.encode() + path.read_bytes())
    return digest.hexdigest()


def _files_identity(path: Path) -> list[Any]:
    """Name, size and modification time of a weights file, or of every weights file in a folder."""
    if path.is_file():
        files = [path]
    else:
        files = sorted(p for p in path.glob("*") if p.suffix in (".safetensors", ".bin", ".gguf", ".pt", ".json"))
    return [[p.name, p.stat().st_size, p.stat().st_mtime_ns] for p in files if p.is_file()]


def model_identity(model: Any, resolved: str | os.PathLike | None = None) -> list[Any]:
    """What identifies a base model's weights in the answer cache's key (not only its name).

    :param model: what ``model=`` was given: None (the default model), a name, a path, or a
        ready model
    :param resolved: the file or folder the weights were loaded from, when known
    :return: the default model's GGUF checksum; else the weights files' names, sizes and
        modification times; for a ready model a fingerprint of its parameters (shapes and a
        strided sample of their values)
    """
    if model is None or model == DEFAULT_MODEL:
        from sb3_qmix.planners.llm_loading import _gguf_package

        return [DEFAULT_MODEL, _gguf_package().EXPECTED_SHA256]
    if isinstance(model, (str, os.PathLike)):
        path = Path(resolved if resolved is not None else model).expanduser()
        return [str(model), _files_identity(path) if path.exists() else None]
    digest = hashlib.sha256()
    for name, param in model.state_dict().items():
        flat = param.detach().reshape(-1)
        sample = flat[:: max(1, flat.numel() // 64)][:64].float().cpu().numpy()
        digest.update(name.encode() + str(tuple(param.shape)).encode() + sample.tobytes())
    return [type(model).__name__, digest.hexdigest()]


def _gguf_of(model: Any, adapter: str | os.PathLike | None, model_cache: str | os.PathLike | None) -> Path | None:
    """The GGUF file ``model`` (and an adapter's recorded base model) stand for, or None (hub id, folder, ready model)."""
    if model is None and adapter is not None:
        model = read_planner_config(adapter).get("base_model") or DEFAULT_MODEL
    if model is None or model == DEFAULT_MODEL:
        return default_gguf_path(model_cache)
    if isinstance(model, (str, os.PathLike)) and str(model).lower().endswith(".gguf") and Path(model).expanduser().is_file():
        return Path(model).expanduser()
    return None


def choose_backend(backend: str, model: Any, adapter: Any, device: str | None, load_in_8bit: bool, gguf: Path | None) -> str:
    """The backend a planner runs on.

    :param backend: ``"torch"``, ``"llama.cpp"`` or ``"auto"``: llama.cpp when llama-cpp-python
        is installed, the model is a GGUF file (the default model is) and it runs on the CPU
        (``device`` None without CUDA, or ``"cpu"``) without 8-bit loading; torch otherwise
        (hub models, folders, ready models, GPUs, training)
    :param model: the ``model=`` argument (for the messages)
    :param adapter: the adapter folder, or None
    :param device: the ``device=`` argument
    :param load_in_8bit: the ``load_in_8bit=`` argument
    :param gguf: the GGUF file of the model, or None when it is not one
    :return: ``"torch"`` or ``"llama.cpp"``
    :raises ValueError: for an unknown backend, or llama.cpp asked for a model or setting it cannot run
    :raises ImportError: llama.cpp asked for and not installed (naming the extra)
    """
    from sb3_qmix.planners.llm_llamacpp import llama_cpp_available, require_llama_cpp

    if backend not in BACKENDS:
        raise ValueError(f"backend must be one of {BACKENDS}, got {backend!r}")
    on_cpu = device == "cpu" or device is None and not _cuda_available()
    if backend == "auto":
        return "llama.cpp" if gguf is not None and on_cpu and not load_in_8bit and llama_cpp_available() else "torch"
    if backend == "torch":
        return "torch"
    if gguf is None:
        named = repr(str(model)) if isinstance(model, (str, os.PathLike)) else f"a ready {type(model).__name__}"
        raise ValueError(
            f"backend='llama.cpp' runs GGUF files; model={named} is not one (a hub id, folder or ready model). "
            "Fix: model='path/to/model.gguf' (or None for the default model), or backend='torch'."
        )
    if load_in_8bit or not on_cpu:
        raise ValueError(
            "backend='llama.cpp' runs on the CPU with the GGUF file's own quantisation; load_in_8bit and CUDA devices "
            "are the torch backend's. Fix: backend='torch', or device='cpu' without load_in_8bit."
        )
    require_llama_cpp()
    return "llama.cpp"


def _llama_cpp_installed() -> bool:
    from sb3_qmix.planners.llm_llamacpp import llama_cpp_available

    return llama_cpp_available()


def _cuda_available() -> bool:
    import torch

    return torch.cuda.is_available()


def _mode_and_prompt(
    mode: str | None, prompt: Any, recorded: Mapping[str, Any], adapter: Any
) -> tuple[str, PlanningPrompt | AllocationPrompt]:
    """A planner's mode and prompt: as given, else the prompt's mode or the adapter's record; checked to agree.

    :raises ValueError: for an unknown mode, a prompt of another mode, or an adapter trained
        for another mode or prompt format (:func:`check_adapter_record`)
    """
    if mode is None:
        mode = prompt.mode if prompt is not None and hasattr(prompt, "mode") else recorded.get("mode", "actions")
    if mode not in MODES:
        raise ValueError(f"mode must be one of {MODES}, got {mode!r}")
    if prompt is None:
        prompt = default_prompt(mode, recorded.get("prompt") if recorded.get("mode", "actions") == mode else None)
    if getattr(prompt, "mode", mode) != mode:
        raise ValueError(
            f"prompt {type(prompt).__name__} serves mode={prompt.mode!r}, not mode={mode!r}; pass a prompt of "
            f"this mode ({'PlanningPrompt' if mode == 'actions' else 'AllocationPrompt'}) or leave prompt=None."
        )
    if recorded:
        check_adapter_record(recorded, mode, prompt, adapter)
    return mode, prompt


def _backend_and_gguf(
    backend: str, model: Any, adapter: Any, device: str | None, load_in_8bit: bool, model_cache: str | os.PathLike | None
) -> tuple[str, Path | None]:
    """The backend (:func:`choose_backend`) and the model's GGUF file, looked up only where llama.cpp may run it."""
    gguf = None
    if backend == "llama.cpp" or backend == "auto" and _llama_cpp_installed():
        gguf = _gguf_of(model, adapter, model_cache)
    return choose_backend(backend, model, adapter, device, load_in_8bit, gguf), gguf


def _sampling_generator(seed: int | None) -> torch.Generator:
    """The planner's own sampling generator: seeded, or from its own entropy (the global torch RNG is left alone)."""
    import torch

    generator = torch.Generator()
    if seed is None:
        generator.seed()
    else:
        generator.manual_seed(seed)
    return generator


def _attention_layout(model: Any) -> tuple[torch.device, Any, int | None, bool]:
    """Where a model runs and how its attention masks are built.

    :param model: the torch model, or None on the llama.cpp backend (the GGUF file's own weights;
        sliding attention is llama.cpp's)
    :return: ``(device, dtype, sliding_window, mask_per_layer_type)``: the sliding window when
        some layers attend in one (else None), and whether the decoder takes a dict of masks per
        layer type (Gemma 3's; other layer kinds are refused)
    """
    import torch

    if model is None:
        return torch.device("cpu"), None, None, True
    config = model.config.get_text_config() if hasattr(model.config, "get_text_config") else model.config
    layer_types = set(getattr(config, "layer_types", None) or [])
    sliding_window = getattr(config, "sliding_window", None) if "sliding_attention" in layer_types else None
    parameters = next(model.parameters())
    return parameters.device, parameters.dtype, sliding_window, layer_types <= {"sliding_attention", "full_attention"}


class LLMPlanner(BasePlanner):
    """A causal language model as expert planner (the paper's Vicuna/LLM planner).

    Every answer is valid: only the answer tokens allowed at each agent's answer position are
    scored (see the module docstring for how one query runs).

    .. code-block:: python

        planner = LLMPlanner()                      # offline default: Gemma 3 270M (PyPI)
        planner = LLMPlanner(mode="allocate")       # the LLM allocates landmarks, A* moves
        planner = LLMPlanner("lmsys/vicuna-7b-v1.5", dtype="float16", device="cuda")
        planner = LLMPlanner(adapter="runs/lora")   # a LoRA adapter from sb3_qmix.finetune
        actions, _ = planner.predict(obs)           # obs: the adapter's Dict observation

    :param model: None for the default model, a hub id or local folder, or a ready
        ``PreTrainedModel`` (see :func:`~sb3_qmix.planners.llm_loading.load_causal_lm`);
        nothing is downloaded unless you name a hub model that is not cached
    :param tokenizer: the model's tokenizer (required with a ready model)
    :param mode: ``"actions"``: the model picks every agent's move; ``"allocate"``: it picks
        every agent's landmark and A* executes the allocation. None: the adapter's recorded
        mode, else ``"actions"``. An adapter trained for the other mode is refused
    :param adapter: folder of a LoRA adapter to apply (a ready model is modified in place)
    :param task: task adapter, its name, or an env to look it up from
    :param prompt: the prompt and answer format; the mode's default prompt (with the adapter's
        recorded settings, so an adapter trained on ``AllocationPrompt(facts=True)`` gets that
        prompt back) when None; e.g. ``AllocationPrompt(facts=True)`` states the facts that
        decide conflicts (:class:`~sb3_qmix.planners.allocation.AllocationPrompt`). An adapter
        trained on another prompt version is refused
    :param chat_template: None to use the adapter's recorded template, else the tokenizer's
        chat template (or, without one, a template recognised from the model name: Vicuna's,
        Gemma's, plain); a name in :data:`~sb3_qmix.planners.prompts.CONVERSATION_TEMPLATES`,
        or a ConversationTemplate
    :param decoding: allocation mode: ``"sequential"`` (each agent in turn takes its best
        landmark not yet taken) or ``"joint"`` (the most likely allocation of distinct
        landmarks); see :func:`~sb3_qmix.planners.allocation.decode_allocation`
    :param allocate_every: allocation mode: planner calls an allocation is executed for before
        the model is asked again about the same world (a new episode always asks anew)
    :param cache: a file for the persistent answer cache (JSONL, created when missing):
        deterministic answers are looked up there first, keyed by model and its weights'
        identity (:func:`model_identity`), backend, dtype, 8-bit loading, adapter (weights and
        ``adapter_config.json``), mode, prompt version, template and prompt text; a rerun of
        the same seed then asks the model nothing. A folder is refused here; an unreadable
        file is reported once and set aside, an unwritable one reported once (the run goes
        on). None: no cache
    :param device: where the model runs
    :param dtype: weights' dtype (see :func:`~sb3_qmix.planners.llm_loading.resolve_dtype`)
    :param load_in_8bit: 8-bit weights with bitsandbytes (CUDA only)
    :param use_prefix_cache: reuse the key/value cache of the fixed instructions; False runs
        the whole prompt every time (same result, for checking and for models whose cache
        cannot be copied). After changing the weights in place call :meth:`reset_cache`
    :param temperature: softmax temperature when sampling (``predict(deterministic=False)``)
    :param seed: seed of the sampling generator
    :param local_files_only: see :func:`~sb3_qmix.planners.llm_loading.load_causal_lm`
    :param trust_remote_code: forwarded to ``from_pretrained``
    :param model_cache: cache folder of the converted default model
    :param progress: show progress while converting the default model
    :param backend: ``"torch"`` (transformers; hub models, folders, ready models, GPUs and
        fine-tuning), ``"llama.cpp"`` (llama-cpp-python on the GGUF file itself: the default
        model, or ``model="path/to/model.gguf"``; CPU only, the file's own quantisation, an
        adapter applied as a GGUF LoRA) or ``"auto"``: llama.cpp when it is installed and the
        model is a GGUF file run on the CPU, torch otherwise (see :func:`choose_backend`). Both
        score the same prompts and label tokens the same way
    :param n_threads: llama.cpp backend: CPU threads of one query (default 1); the torch
        backend uses ``torch.set_num_threads``
    :param llama_n_ctx: llama.cpp backend: KV cache cells (prefix plus one decode's tokens)
    """

    def __init__(
        self,
        model: Any = None,
        tokenizer: Any = None,
        *,
        mode: str | None = None,
        adapter: str | os.PathLike | None = None,
        task: TaskLike = "simple_spread",
        prompt: PlanningPrompt | AllocationPrompt | None = None,
        chat_template: str | ConversationTemplate | None = None,
        decoding: str = "sequential",
        allocate_every: int = 1,
        cache: str | os.PathLike | None = None,
        device: str | None = None,
        dtype: Any = "auto",
        load_in_8bit: bool = False,
        use_prefix_cache: bool = True,
        temperature: float = 1.0,
        seed: int | None = None,
        local_files_only: bool | None = None,
        trust_remote_code: bool = False,
        model_cache: str | os.PathLike | None = None,
        progress: bool = True,
        backend: str = "auto",
        n_threads: int | None = None,
        llama_n_ctx: int = 4096,
    ) -> None:
        super().__init__(task)
        recorded = read_planner_config(adapter) if adapter is not None else {}
        mode, prompt = _mode_and_prompt(mode, prompt, recorded, adapter)
        if decoding not in ("sequential", "joint"):
            raise ValueError(f"decoding must be 'sequential' or 'joint', got {decoding!r}")
        self.mode, self.prompt, self.decoding = mode, prompt, decoding
        chosen, gguf = _backend_and_gguf(backend, model, adapter, device, load_in_8bit, model_cache)
        #: ``"torch"`` or ``"llama.cpp"``: what scores the prompts
        self.backend = chosen
        self._llama: Any = None
        if self.backend == "llama.cpp":
            identity = self._load_llama_cpp(model, tokenizer, adapter, gguf, model_cache, n_threads, llama_n_ctx)
        else:
            identity = self._load_torch(
                model, tokenizer, adapter, device=device, dtype=dtype, load_in_8bit=load_in_8bit,
                local_files_only=local_files_only, trust_remote_code=trust_remote_code, cache=model_cache,
                progress=progress,
            )  # fmt: skip
        self.conversation = self._conversation_for(chat_template, recorded, adapter)
        self.use_prefix_cache = use_prefix_cache
        if temperature <= 0:
            raise ValueError(f"temperature must be positive, got {temperature}; use deterministic=True for argmax.")
        self.temperature = float(temperature)
        self.generator = _sampling_generator(seed)
        pad = self.tokenizer.pad_token_id
        self.pad_id = int(pad if pad is not None else (self.tokenizer.eos_token_id or 0))
        self.device, self.dtype, self._sliding_window, self._mask_per_layer_type = _attention_layout(self.model)
        self._adds_bos = self._detect_bos()
        self._prefix_cache: dict[tuple[int, ...], Any] = {}
        self._cues: dict[int, list[list[int]]] = {}
        self._action_tokens: dict[tuple[int, int], torch.Tensor] = {}
        self._deterministic = True
        self.allocator = AllocationExecutor(self.task, allocate_every) if mode == "allocate" else None
        self.answer_cache = AnswerCache(cache) if cache is not None else None
        #: bumped by :meth:`reset_cache`: answers cached before it are not answers of the changed weights
        self._weights_generation = 0
        self._cache_identity = self._answer_cache_identity(identity, load_in_8bit, adapter)
        #: counters: ``queries`` (predict calls), ``answers`` (environments answered), ``decisions``
        #: (agent actions or landmarks chosen), ``invalid`` (always 0: every answer is a valid
        #: label by construction; kept for the interface servers share)
        self.stats = {"queries": 0, "answers": 0, "decisions": 0, "invalid": 0}

    # -- construction ---------------------------------------------------------------------------

    def _load_llama_cpp(
        self,
        model: Any,
        tokenizer: Any,
        adapter: str | os.PathLike | None,
        gguf: Path | None,
        model_cache: str | os.PathLike | None,
        n_threads: int | None,
        llama_n_ctx: int,
    ) -> list[Any]:
        """Open the GGUF file (and the adapter as a GGUF LoRA) in llama.cpp; return the weights' identity."""
        assert gguf is not None
        if tokenizer is not None:
            raise ValueError("backend='llama.cpp' uses the GGUF file's own tokenizer; leave tokenizer=None.")
        from sb3_qmix.planners.llm_llamacpp import LlamaCppScorer
        from sb3_qmix.planners.llm_lora_gguf import cached_lora_gguf

        lora = cached_lora_gguf(adapter, gguf, model_cache) if adapter is not None else None
        self._llama = LlamaCppScorer(gguf, lora, n_threads=n_threads or 1, n_ctx=llama_n_ctx)
        base = model if model is not None else (read_planner_config(adapter).get("base_model") if adapter else None)
        self.model, self.tokenizer = None, self._llama.tokenizer
        self.model_name = DEFAULT_MODEL if base in (None, DEFAULT_MODEL) else str(base)
        return model_identity(None if self.model_name == DEFAULT_MODEL else self.model_name, gguf)

    def _load_torch(self, model: Any, tokenizer: Any, adapter: str | os.PathLike | None, **load_options: Any) -> list[Any]:
        """Load the model with transformers; return the weights' identity.

        ``load_options`` are forwarded to :func:`~sb3_qmix.planners.llm_loading.load_causal_lm`.
        """
        self.model, self.tokenizer, self.model_name = load_causal_lm(model, tokenizer, adapter=adapter, **load_options)
        named = model if model is not None or adapter is None else read_planner_config(adapter).get("base_model")
        return model_identity(self.model if not isinstance(named, (str, os.PathLike, type(None))) else named)

    def _conversation_for(
        self, chat_template: str | ConversationTemplate | None, recorded: Mapping[str, Any], adapter: Any
    ) -> ConversationTemplate:
        """The chat template: the adapter's recorded one unless told otherwise; another than it was trained on is refused."""
        trained_template = recorded.get("chat_template")
        if chat_template is None and trained_template is not None:
            chat_template = ConversationTemplate(**trained_template)
        conversation = conversation_template(self.tokenizer, self.model_name, chat_template)
        if trained_template is not None and conversation != ConversationTemplate(**trained_template):
            raise ValueError(
                f"The adapter in {adapter} was fine-tuned with the chat template {trained_template}, not "
                f"{tuple(conversation)}; its answers are learnt after those wrapper tokens. Fix: chat_template=None."
            )
        return conversation

    def _answer_cache_identity(self, identity: list[Any], load_in_8bit: bool, adapter: str | os.PathLike | None) -> list[Any]:
        """What the persistent answer cache's keys name besides the prompt text (see ``cache=``)."""
        prompt = self.prompt
        return [self.model_name, identity, self.backend, str(self.dtype), bool(load_in_8bit),
                _adapter_identity(adapter), self.mode, type(prompt).__name__,
                prompt.version, prompt.config() if hasattr(prompt, "config") else vars(prompt),
                tuple(self.conversation), self.decoding]  # fmt: skip

    @property
    def cache_hits(self) -> int:
        """:return: answers found in the persistent answer cache (0 without one)"""
        return self.answer_cache.hits if self.answer_cache is not None else 0

    @property
    def cache_misses(self) -> int:
        """:return: deterministic answers the cache did not have, so the model was asked (0 without one)"""
        return self.answer_cache.misses if self.answer_cache is not None else 0

    # -- tokenization (shared with sb3_qmix.finetune, so training sees exactly these tokens) ----

    def _encode(self, text: str) -> list[int]:
        return list(self.tokenizer(text, add_special_tokens=False)["input_ids"])

    def _detect_bos(self) -> bool:
        bos = self.tokenizer.bos_token_id
        if bos is None:
            return False
        probe = self.tokenizer("a", add_special_tokens=True)["input_ids"]
        return len(probe) > 0 and probe[0] == bos

    def prompt_ids(self, prompt: Prompt) -> tuple[list[int], list[int]]:
        """Token ids of a prompt, in the two segments the planner always uses.

        :param prompt: the planning prompt
        :return: ``(prefix, state)``: the conversation start plus instructions (cached), and
            the state plus the conversation's turn end; their concatenation is the prompt
        """
        prefix = self._encode(self.conversation.before + prompt.instructions)
        if self._adds_bos and (not prefix or prefix[0] != self.tokenizer.bos_token_id):
            prefix = [self.tokenizer.bos_token_id, *prefix]
        return prefix, self._encode(prompt.state + self.conversation.after)

    def cue_ids(self, n_agents: int) -> list[list[int]]:
        """:return: token ids of each agent's answer cue (see :meth:`PlanningPrompt.cue`)"""
        if n_agents not in self._cues:
            self._cues[n_agents] = [self._encode(self.prompt.cue(i)) for i in range(n_agents)]
        return self._cues[n_agents]

    def action_token_ids(self, n_agents: int, n_actions: int) -> torch.Tensor:
        """The vocabulary token of each answer label, checked to follow every cue as one token.

        :param n_agents: number of agents (all their cues are checked)
        :param n_actions: number of answer labels: actions, or landmarks in allocation mode
        :return: token ids, shape (n_actions,)
        :raises ValueError: if a label is not a single token after a cue, or two labels share one
        """
        import torch

        key = (n_agents, n_actions)
        if key not in self._action_tokens:
            labels = self.prompt.labels(n_actions)
            tokens: list[int] = []
            for a, label in enumerate(labels):
                found = set()
                for i, cue in enumerate(self.cue_ids(n_agents)):
                    ids = self._encode(self.prompt.cue(i) + label)
                    if len(ids) != len(cue) + 1 or ids[: len(cue)] != cue:
                        raise ValueError(
                            f"With this tokenizer the answer {self.prompt.cue(i) + label!r} is not the cue's tokens plus "
                            f"one token for answer {a}; constrained decoding needs single-token answer labels (at most "
                            "9 landmarks in allocation mode with digit labels). Fix: override the prompt's cue/labels "
                            "(e.g. end the cue without a space)."
                        )
                    found.add(ids[-1])
                if len(found) != 1:
                    raise ValueError(f"action label {label!r} maps to different tokens after different cues: {found}")
                tokens.append(found.pop())
            if len(set(tokens)) != len(tokens):
                raise ValueError(f"action labels {labels} share tokens {tokens}; give each action a distinct label.")
            self._action_tokens[key] = torch.tensor(tokens, dtype=torch.long, device=self.device)
        return self._action_tokens[key]

    # -- scoring ------------------------------------------------------------------------------

    def reset_cache(self) -> None:
        """Call it after changing the model's weights in place: forget what was computed with the old weights.

        Clears the key/value caches of the instruction prefixes (both backends), and stops using
        the answers cached so far: later answers are looked up and stored under new keys, so the
        answer cache's file keeps its earlier answers (still right for the unchanged weights, in
        another run) but this planner no longer returns them.
        """
        self._prefix_cache.clear()
        if self._llama is not None:
            self._llama.reset()
        self._weights_generation += 1

    def _prefix_cache_for(self, prefix: list[int], n_rows: int) -> Any:
        """A fresh copy of the prefix's key/value cache, expanded to ``n_rows`` rows."""
        import torch

        key = tuple(prefix)
        if key not in self._prefix_cache:
            cache = prefix_key_values(self.model, torch.tensor([prefix], dtype=torch.long, device=self.device))
            if len(self._prefix_cache) >= 8:  # one entry per task size; bound it anyway
                self._prefix_cache.pop(next(iter(self._prefix_cache)))
            self._prefix_cache[key] = cache
        cache = _fork_cache(self._prefix_cache[key])
        if n_rows > 1:
            cache.batch_repeat_interleave(n_rows)
        return cache

    def tree_batch(self, rows: list[list[int]], cues: list[list[int]], prefix_len: int, total: int) -> TreeBatch:
        """The tree batch of prompt rows, with per-layer-type masks when a prompt exceeds the sliding window.

        :param rows: token ids of each row (after a cached prefix of ``prefix_len`` tokens)
        :param cues: every row's answer cues
        :param prefix_len: length of the cached prefix (0: none)
        :param total: the longest prompt's length with its cues
        :return: the batch
        :raises ValueError: for a prompt longer than the window of a model whose layer kinds
            cannot be masked separately
        """
        sliding = None
        if self._sliding_window is not None and total > self._sliding_window:
            if not self._mask_per_layer_type:
                raise ValueError(
                    f"The planning prompt needs {total} tokens, more than the model's sliding attention window "
                    f"({self._sliding_window}), and this model's layer kinds cannot be masked separately. Fix: a "
                    "more compact prompt (override describe), or fewer agents."
                )
            sliding = self._sliding_window
        return build_tree_batch(
            rows, [cues] * len(rows), prefix_len=prefix_len, pad_id=self.pad_id, dtype=self.dtype,
            device=self.device, sliding_window=sliding,
        )  # fmt: skip

    def score_prompts(self, prompts: Sequence[Prompt], n_agents: int, n_actions: int) -> torch.Tensor:
        """Logits of every answer label for every agent, one forward pass for the whole batch.

        :param prompts: one prompt per environment, all with the same instructions
        :param n_agents: number of agents
        :param n_actions: number of answer labels (actions, or landmarks in allocation mode)
        :return: logits over the labels, shape (n_prompts, n_agents, n_actions), float32
        """
        import torch

        encoded = [self.prompt_ids(p) for p in prompts]
        prefixes = {tuple(prefix) for prefix, _ in encoded}
        if len(prefixes) != 1:
            raise ValueError("score_prompts needs prompts with the same instructions (one task size per batch).")
        prefix = list(prefixes.pop())
        cues = self.cue_ids(n_agents)
        tokens = self.action_token_ids(n_agents, n_actions)
        if self._llama is not None:
            rows = [state for _, state in encoded] if self.use_prefix_cache else [prefix + state for _, state in encoded]
            scores = self._llama.score(prefix if self.use_prefix_cache else [], rows, cues, tokens.tolist())
            return torch.from_numpy(scores)
        # a prefix the sliding layers' cache would truncate is run with the rows instead
        cached = self.use_prefix_cache and 0 < len(prefix) < (self._sliding_window or 1 << 30)
        rows = [state if cached else prefix + state for _, state in encoded]
        total = max(len(prefix) + len(r) for _, r in encoded) + sum(len(c) for c in cues)
        batch = self.tree_batch(rows, cues, len(prefix) if cached else 0, total)
        with torch.inference_mode():
            cache = self._prefix_cache_for(prefix, len(rows)) if cached else None
            hidden = answer_hidden_states(self.model, batch, cache)  # (E, N, H)
            return head_logits(self.model, hidden, tokens)

    def prompts_for(self, obs: np.ndarray) -> list[Prompt]:
        """The prompts of a batch of observations (the mode's prompt).

        :param obs: per-agent observations, shape (n_envs, n_agents, obs_dim)
        :return: one prompt per environment
        """
        view = self.task.parse(obs)
        n_actions = self.task.dynamics.n_actions
        return [self.prompt.render(view, e, n_actions) for e in range(view.n_envs)]

    def action_logits(self, observation: Mapping[str, np.ndarray]) -> np.ndarray:
        """Each agent's logits over its answers, ``-inf`` where the action mask forbids one.

        :param observation: the adapter's Dict observation, batched (see ``predict``)
        :return: logits, shape (n_envs, n_agents, n_actions); in allocation mode over the
            landmarks, shape (n_envs, n_agents, n_landmarks), no mask applied
        """
        obs = np.asarray(observation["obs"])
        obs = obs[None] if obs.ndim == 2 else obs
        if self.mode == "allocate":
            n_landmarks = self.task.parse(obs).landmark_pos.shape[1]
            return self.score_prompts(self.prompts_for(obs), obs.shape[1], n_landmarks).cpu().numpy()
        n_actions = self.task.dynamics.n_actions
        mask = observation.get("action_mask")
        mask = np.ones(obs.shape[:2] + (n_actions,), bool) if mask is None else np.asarray(mask).reshape(obs.shape[:2] + (-1,))
        logits = self.score_prompts(self.prompts_for(obs), obs.shape[1], n_actions).cpu().numpy()
        return np.where(mask.astype(bool), logits, -np.inf)

    # -- the persistent answer cache -------------------------------------------------------------

    def _cached(self, prompts: list[Prompt], masks: np.ndarray | None) -> tuple[list[str | None], dict[int, list[int]]]:
        """Keys of the prompts and the answers the cache already has (deterministic answers only)."""
        if self.answer_cache is None or not self._deterministic:
            return [None] * len(prompts), {}
        keys: list[str | None] = []
        found: dict[int, list[int]] = {}
        for e, prompt in enumerate(prompts):
            extra = None if masks is None else np.asarray(masks[e], dtype=np.int8).tolist()
            key = cache_key([*self._cache_identity, self._weights_generation or None, prompt.text, extra])
            keys.append(key)
            answer = self.answer_cache.get(key)
            if answer is not None:
                found[e] = answer
        return keys, found

    def _answer(
        self, prompts: list[Prompt], n_agents: int, n_labels: int, masks: np.ndarray | None, choose: Any
    ) -> np.ndarray:
        """Answers of the prompts: from the cache where it has them, else from the model (then stored).

        :param choose: turns logits (n, n_agents, n_labels) of the asked rows and their row
            indices into answers (n, n_agents)
        """
        keys, found = self._cached(prompts, masks)
        out = np.empty((len(prompts), n_agents), dtype=np.int64)
        for e, answer in found.items():
            out[e] = answer
        ask = [e for e in range(len(prompts)) if e not in found]
        if ask:
            logits = self.score_prompts([prompts[e] for e in ask], n_agents, n_labels)
            out[ask] = choose(logits, np.asarray(ask))
            if self.answer_cache is not None and self._deterministic:
                self.answer_cache.put({keys[e]: out[e].tolist() for e in ask})  # type: ignore[misc]
        return out

    # -- the planner interface ------------------------------------------------------------------

    def predict(
        self,
        observation: Mapping[str, np.ndarray],
        state: Any = None,
        episode_start: np.ndarray | None = None,
        deterministic: bool = True,
    ) -> tuple[np.ndarray, Any]:
        """Choose joint actions (see :meth:`BasePlanner.predict`).

        :param deterministic: True: each agent's most likely allowed answer (in allocation mode
            under the distinct-landmark constraint); False: sample from the softmax over the
            allowed answers at ``temperature`` (in allocation mode, agent by agent over the
            landmarks not yet taken)
        """
        self._deterministic = deterministic
        return super().predict(observation, state, episode_start, deterministic)

    def _plan(self, obs: np.ndarray, action_mask: np.ndarray) -> np.ndarray:
        import torch

        if not action_mask.any(axis=-1).all():
            env, agent = np.argwhere(~action_mask.any(axis=-1))[0]
            raise PlannerError(f"agent {agent} in env {env} has no available action (all-zero action_mask).")
        if self.mode == "allocate":
            assert self.allocator is not None
            return self.allocator.plan(obs, action_mask, lambda envs: self.allocate(obs[envs]))
        n_envs, n_agents, n_actions = action_mask.shape

        def choose(logits: torch.Tensor, rows: np.ndarray) -> np.ndarray:
            # The (rows, n_agents, n_actions) logits are tiny: choose on the CPU, where the mask and the
            # seeded generator live, so a seed draws the same actions whatever device the model runs on.
            logits = logits.float().cpu()
            logits = logits.masked_fill(~torch.as_tensor(action_mask[rows], dtype=torch.bool), float("-inf"))
            if self._deterministic:
                return logits.argmax(-1).numpy()
            probs = torch.softmax(logits / self.temperature, dim=-1).reshape(-1, n_actions)
            return torch.multinomial(probs, 1, generator=self.generator).reshape(len(rows), n_agents).cpu().numpy()

        actions = self._answer(self.prompts_for(obs), n_agents, n_actions, action_mask, choose)
        self._count(actions)
        return actions

    def allocate(self, obs: np.ndarray | Mapping[str, np.ndarray]) -> np.ndarray:
        """The model's allocation of landmarks to agents (allocation mode), always valid.

        :param obs: per-agent observations, shape (n_envs, n_agents, obs_dim) or (n_agents,
            obs_dim), or the Dict observation that :meth:`predict` takes
        :return: landmark index of each agent, shape (n_envs, n_agents); distinct landmarks
            while there are enough
        """
        obs = observation_array(obs)
        obs = obs[None] if obs.ndim == 2 else obs
        view = self.task.parse(obs)
        n_agents, n_landmarks = view.n_agents, view.landmark_pos.shape[1]

        def choose(logits: torch.Tensor, rows: np.ndarray) -> np.ndarray:
            scores = logits.cpu().numpy().astype(np.float64)
            if self._deterministic:
                return decode_allocation(scores, self.decoding)
            noisy = scores / self.temperature + self._gumbel(scores.shape)  # sampling in answer order, without repeats
            return decode_allocation(noisy, "sequential")

        allocation = self._answer(self.prompts_for(obs), n_agents, n_landmarks, None, choose)
        self._count(allocation)
        return allocation

    def _gumbel(self, shape: tuple[int, ...]) -> np.ndarray:
        import torch

        uniform = torch.rand(shape, generator=self.generator, dtype=torch.float64).clamp_(1e-12, 1 - 1e-12)
        return (-torch.log(-torch.log(uniform))).numpy()

    def answer_text(self, actions: np.ndarray) -> str:
        """What the model "said" for one environment: its cue and chosen token per agent.

        :param actions: one action (allocation mode: landmark index) per agent, shape (n_agents,)
        :return: the decoded answer, one line per agent
        """
        n_agents = len(actions)
        n_labels = self.task.dynamics.n_actions if self.mode == "actions" else int(np.max(actions)) + 1
        if self.mode == "allocate":
            n_labels = max(n_labels, n_agents)
        tokens = self.action_token_ids(n_agents, n_labels).tolist()
        lines = [self.tokenizer.decode(cue + [tokens[int(a)]]) for cue, a in zip(self.cue_ids(n_agents), actions, strict=True)]
        return "\n".join(line.strip() for line in lines)

    def _count(self, answers: np.ndarray) -> None:
        """Count a query's answers (``stats``); they are valid by construction, so nothing is re-checked."""
        self.stats["queries"] += 1
        self.stats["answers"] += len(answers)
        self.stats["decisions"] += answers.size

    @property
    def invalid_rate(self) -> float:
        """:return: fraction of answered environments whose answer text was not a valid answer"""
        return self.stats["invalid"] / self.stats["answers"] if self.stats["answers"] else 0.0

    def generate(self, observation: Mapping[str, np.ndarray], max_new_tokens: int = 32) -> list[str]:
        """Unconstrained greedy answers (for comparison and debugging; ``predict`` never uses them).

        :param observation: the adapter's Dict observation, batched or not
        :param max_new_tokens: generation budget per answer
        :return: one decoded answer text per environment (parse with ``self.prompt.parse_answer``)
        """
        import torch

        if self.model is None:
            raise NotImplementedError(
                "generate (unconstrained text, for debugging) runs on the torch backend only. Fix: "
                "LLMPlanner(..., backend='torch')."
            )
        obs = np.asarray(observation["obs"])
        obs = obs[None] if obs.ndim == 2 else obs
        answers = []
        for prompt in self.prompts_for(obs):
            prefix, state = self.prompt_ids(prompt)
            ids = torch.tensor([prefix + state], device=self.device)
            with torch.inference_mode():
                out = self.model.generate(
                    input_ids=ids, attention_mask=torch.ones_like(ids), max_new_tokens=max_new_tokens,
                    do_sample=False, pad_token_id=self.pad_id,
                )  # fmt: skip
            answers.append(self.tokenizer.decode(out[0, ids.shape[1] :], skip_special_tokens=True))
        return answers
