"""The llama.cpp backend of :class:`~sb3_qmix.planners.LLMPlanner`: the same scoring on a GGUF file, natively.

The torch backend dequantises the shipped Q4_K_M GGUF into a float32 model (about 1 GB, converted
once, about 15 s to load); llama.cpp runs the quantised weights as they are (the 250 MB file,
mapped, about 2 s to load). Which one answers a query faster depends on the CPU: see the figures
of ``benchmarks/llm_latency.py --backends`` in the docs. The scoring is the same as
:mod:`sb3_qmix.planners.llm_scoring`'s, built from llama.cpp's own means:

- the fixed instructions are decoded once into sequence 0 of the KV cache, and their cells are
  shared with every other sequence (``llama_memory_seq_cp`` on a unified cache copies no data);
- one environment is **one** ``llama_decode``: its state tokens belong to ``N``
  sequences at once (one per agent) and each agent's answer cue to its own sequence, so every
  branch sees the prefix and its state but no other branch, at the positions it would have on
  its own (the tree batch of the torch backend);
- only the branch ends are read, as hidden states (llama.cpp's last-token pooling, which skips
  its 262k-row vocabulary head), and multiplied by the output-embedding rows of the label tokens
  only, dequantised from the GGUF file (:class:`LabelHead`);
- afterwards every cell past the prefix is removed, so the next query starts from the prefix.

Tokenization is llama.cpp's own (from the GGUF file), wrapped as :class:`LlamaCppTokenizer` so
the planner's prompt code runs unchanged. A LoRA adapter is applied as a GGUF LoRA file (see
:mod:`sb3_qmix.planners.llm_lora_gguf`). llama-cpp-python is an optional extra, compiled from
source: ``pip install "sb3_qmix[llamacpp]"``.
"""

from __future__ import annotations

import contextlib
import ctypes
import importlib.util
import logging
import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

#: how to install the backend, quoted by every error that needs it
INSTALL_HINT = (
    'pip install "sb3_qmix[llamacpp]" (it compiles llama.cpp from source: about 10 minutes on 2 cores; '
    'CMAKE_ARGS="-DGGML_NATIVE=ON" builds it for this CPU)'
)


def llama_cpp_available() -> bool:
    """:return: whether llama-cpp-python is installed (without importing it)"""
    return importlib.util.find_spec("llama_cpp") is not None


#: llama.cpp's log levels (ggml_log_level): only errors are shown, and the last ones are kept for messages
_GGML_LOG_ERROR = 4
_GGML_LOG_CONT = 5
_log_state: dict[str, Any] = {"callback": None, "last_errors": [], "level": 0}


def _install_quiet_log(lib: Any) -> None:
    """Route llama.cpp's log through a callback that prints errors only (its default prints every load line)."""
    if _log_state["callback"] is not None:
        return

    @lib.llama_log_callback
    def callback(level: int, text: bytes, user_data: Any) -> None:
        if level != _GGML_LOG_CONT:
            _log_state["level"] = level
        if _log_state["level"] >= _GGML_LOG_ERROR and level != 1:  # 1: debug
            line = text.decode("utf-8", "replace")
            _log_state["last_errors"] = (_log_state["last_errors"] + [line.strip()])[-5:]
            logging.getLogger("sb3_qmix.llama_cpp").error(line.rstrip())

    _log_state["callback"] = callback  # keep the ctypes callback alive
    lib.llama_log_set(callback, ctypes.c_void_p(0))


def last_llama_errors() -> str:
    """:return: llama.cpp's last error lines, for messages (empty when none)"""
    return " ".join(_log_state["last_errors"])


def require_llama_cpp() -> Any:
    """Import llama-cpp-python or say how to install it.

    :return: the ``llama_cpp`` module
    :raises ImportError: naming the extra and what it costs
    """
    try:
        import llama_cpp
    except ImportError as err:
        raise ImportError(f"LLMPlanner(backend='llama.cpp') needs llama-cpp-python ({err}). Fix: {INSTALL_HINT}.") from err
    _install_quiet_log(llama_cpp)
    return llama_cpp


def system_info() -> str:
    """:return: llama.cpp's build and instruction-set line (``AVX2 = 1 | AVX512 = 0 ...``), or why there is none"""
    if not llama_cpp_available():
        return "llama.cpp not installed"
    return require_llama_cpp().llama_print_system_info().decode("utf-8", "replace").strip()


class LlamaCppTokenizer:
    """llama.cpp's tokenizer of a loaded GGUF model, with the part of a Hugging Face tokenizer the planner uses.

    :param lib: the ``llama_cpp`` module
    :param vocab: the model's vocabulary handle
    """

    #: GGUF files of the default model carry no chat template; the planner then picks one by model name
    chat_template = None

    def __init__(self, lib: Any, vocab: Any) -> None:
        self._lib, self._vocab = lib, vocab
        self.bos_token_id: int | None = self._token(lib.llama_vocab_bos(vocab))
        self.eos_token_id: int | None = self._token(lib.llama_vocab_eos(vocab))
        self.pad_token_id: int | None = self._token(lib.llama_vocab_pad(vocab))
        self._adds_bos = bool(lib.llama_vocab_get_add_bos(vocab))
        self.vocab_size = int(lib.llama_vocab_n_tokens(vocab))

    @staticmethod
    def _token(token: int) -> int | None:
        return None if token < 0 else int(token)

    def encode(self, text: str, add_special_tokens: bool = False) -> list[int]:
        """Token ids of ``text``; special-token text such as ``<start_of_turn>`` is parsed as that token.

        :param text: the text
        :param add_special_tokens: prepend BOS where the model's tokenizer does
        :return: the ids
        """
        data = text.encode("utf-8")
        capacity = len(data) + 8
        while True:
            out = (self._lib.llama_token * capacity)()
            n = self._lib.llama_tokenize(self._vocab, data, len(data), out, capacity, add_special_tokens, True)
            if n >= 0:
                return list(out[:n])
            capacity = -n

    def __call__(self, text: str, add_special_tokens: bool = False) -> dict[str, list[int]]:
        """:return: ``{"input_ids": ids}``, as a Hugging Face tokenizer answers"""
        return {"input_ids": self.encode(text, add_special_tokens)}

    def decode(self, ids: Sequence[int], skip_special_tokens: bool = False) -> str:
        """:return: the text of ``ids`` (special tokens as their text unless skipped)"""
        pieces = []
        buffer = ctypes.create_string_buffer(256)
        for token in ids:
            n = self._lib.llama_token_to_piece(self._vocab, int(token), buffer, len(buffer), 0, not skip_special_tokens)
            pieces.append(buffer.raw[: max(n, 0)])
        return b"".join(pieces).decode("utf-8", "replace")


class LabelHead:
    """The output-embedding rows of a few tokens, dequantised from a GGUF file, and the model's logit soft-capping.

    :param model_path: the ``.gguf`` model file
    """

    def __init__(self, model_path: str | os.PathLike) -> None:
        from gguf import GGUFReader

        reader = GGUFReader(str(model_path))
        tensors = {t.name: t for t in reader.tensors}
        self._tensor = tensors.get("output.weight", tensors.get("token_embd.weight"))  # tied embeddings: token_embd
        if self._tensor is None:
            raise ValueError(f"{model_path} has neither output.weight nor token_embd.weight; is it a causal LM?")
        field = reader.fields["general.architecture"]
        arch = bytes(field.parts[field.data[0]]).decode()
        cap = reader.fields.get(f"{arch}.final_logit_softcapping")
        self.softcap = float(cap.parts[cap.data[0]][0]) if cap is not None else 0.0
        self._rows: dict[tuple[int, ...], np.ndarray] = {}

    def rows(self, token_ids: Sequence[int]) -> np.ndarray:
        """:return: the rows of ``token_ids``, float32, shape (len(token_ids), n_embd)"""
        key = tuple(int(t) for t in token_ids)
        if key not in self._rows:
            from gguf import dequantize

            raw = np.asarray(self._tensor.data)[list(key)]
            self._rows[key] = np.asarray(dequantize(raw, self._tensor.tensor_type), dtype=np.float32).reshape(len(key), -1)
        return self._rows[key]

    def logits(self, hidden: np.ndarray, token_ids: Sequence[int]) -> np.ndarray:
        """:return: the logits of ``token_ids`` for final hidden states ``hidden`` (..., n_embd), soft-capped"""
        logits = hidden @ self.rows(token_ids).T
        if self.softcap:
            logits = np.tanh(logits / self.softcap) * self.softcap
        return logits.astype(np.float32)


class LlamaCppScorer:
    """A GGUF causal LM in llama.cpp that scores label tokens after answer cues (see the module docstring).

    :param model_path: the ``.gguf`` model file
    :param lora_path: a GGUF LoRA adapter to apply (scale 1), or None
    :param n_threads: CPU threads of a decode (1: the planner's default, so it does not compete
        with training for the cores)
    :param n_ctx: KV cache cells: the prefix plus every token of one decode must fit
    :param n_seq_max: sequences of the cache: one for the prefix, one per agent of each
        environment decoded together (larger batches are split)
    :param rows_per_decode: environments decoded together (default 1). With more, llama.cpp's
        CPU kernels round a row's activations differently depending on where it sits in the
        batch: the same prompt scored up to 0.75 logits apart (measured), so an answer would
        depend on the other environments of the batch. One per decode gives every prompt the
        same scores whatever the batch, and keeps attention from spanning every row's cells
    :raises ImportError: without llama-cpp-python (naming the extra)
    :raises FileNotFoundError: for a missing model or adapter file
    :raises RuntimeError: when llama.cpp cannot load the file or create its context
    """

    def __init__(
        self,
        model_path: str | os.PathLike,
        lora_path: str | os.PathLike | None = None,
        n_threads: int = 1,
        n_ctx: int = 4096,
        n_seq_max: int = 64,
        rows_per_decode: int = 1,
    ) -> None:
        lib = require_llama_cpp()
        self._lib = lib
        self.model_path = Path(model_path)
        for path in (self.model_path, lora_path):
            if path is not None and not Path(path).is_file():
                raise FileNotFoundError(f"No GGUF file at {path}. Fix: pass the path of an existing .gguf file.")
        lib.llama_backend_init()
        params = lib.llama_model_default_params()
        params.n_gpu_layers = 0
        self._model = lib.llama_model_load_from_file(str(self.model_path).encode(), params)
        if not self._model:
            raise RuntimeError(
                f"llama.cpp could not load {self.model_path} ({last_llama_errors() or 'no message'}); not a GGUF model "
                "of an architecture this llama.cpp knows?"
            )
        self._adapter = None
        self._ctx = None
        ctx_params = lib.llama_context_default_params()
        ctx_params.n_ctx = n_ctx
        ctx_params.n_batch = ctx_params.n_ubatch = n_ctx  # one query is one ubatch: never split
        ctx_params.n_seq_max = n_seq_max
        ctx_params.n_threads = ctx_params.n_threads_batch = int(n_threads)
        ctx_params.kv_unified = True  # the prefix's cells are shared by every sequence, not copied
        ctx_params.swa_full = True  # sliding layers keep every cell, so removing the branches always succeeds
        ctx_params.no_perf = True
        ctx_params.type_k = ctx_params.type_v = lib.GGML_TYPE_F32  # keys and values as torch keeps them, not float16
        ctx_params.flash_attn_type = lib.LLAMA_FLASH_ATTN_TYPE_DISABLED
        ctx_params.embeddings = True  # read the branch ends' hidden states ...
        ctx_params.pooling_type = lib.LLAMA_POOLING_TYPE_LAST  # ... one per sequence, and skip the vocabulary head
        self._ctx = lib.llama_init_from_model(self._model, ctx_params)
        if not self._ctx:
            raise RuntimeError(f"llama.cpp could not create a context for {self.model_path} (n_ctx={n_ctx}).")
        self._memory = lib.llama_get_memory(self._ctx)
        if lora_path is not None:
            self._adapter = lib.llama_adapter_lora_init(self._model, str(lora_path).encode())
            if not self._adapter:
                raise RuntimeError(
                    f"llama.cpp could not load the LoRA adapter {lora_path} for {self.model_path} (another base "
                    "architecture, or tensor shapes that do not match?)."
                )
            adapters = (lib.llama_adapter_lora_p_ctypes * 1)(self._adapter)
            scales = (ctypes.c_float * 1)(1.0)
            if lib.llama_set_adapters_lora(self._ctx, adapters, 1, scales) != 0:
                raise RuntimeError(f"llama.cpp could not apply the LoRA adapter {lora_path}.")
        self.n_ctx, self.n_seq_max, self.n_threads = int(n_ctx), int(n_seq_max), int(n_threads)
        self.rows_per_decode = max(1, int(rows_per_decode))
        self.tokenizer = LlamaCppTokenizer(lib, lib.llama_model_get_vocab(self._model))
        self.n_vocab = self.tokenizer.vocab_size
        self.n_embd = int(lib.llama_model_n_embd(self._model))
        self.head = LabelHead(self.model_path)
        self._prefix: tuple[int, ...] | None = None

    def close(self) -> None:
        """Free llama.cpp's context, adapter and model (also done when the scorer is collected)."""
        lib = getattr(self, "_lib", None)
        if lib is None:
            return
        if getattr(self, "_ctx", None):
            lib.llama_free(self._ctx)
            self._ctx = None
        if getattr(self, "_adapter", None):
            lib.llama_adapter_lora_free(self._adapter)
            self._adapter = None
        if getattr(self, "_model", None):
            lib.llama_model_free(self._model)
            self._model = None

    def __del__(self) -> None:
        with contextlib.suppress(Exception):  # at interpreter shutdown the library may be gone
            self.close()

    def set_threads(self, n_threads: int) -> None:
        """:param n_threads: CPU threads of later decodes"""
        self._lib.llama_set_n_threads(self._ctx, int(n_threads), int(n_threads))
        self.n_threads = int(n_threads)

    def reset(self) -> None:
        """Forget the cached prefix (the next query decodes it again)."""
        self._lib.llama_memory_clear(self._memory, True)
        self._prefix = None

    # -- decoding -------------------------------------------------------------------------------

    def _decode(self, entries: list[tuple[int, int, Sequence[int], bool]]) -> None:
        """One ``llama_decode`` of ``(token, position, sequence ids, is a branch end)`` entries."""
        lib = self._lib
        max_seqs = max(len(e[2]) for e in entries)
        batch = lib.llama_batch_init(len(entries), 0, max_seqs)
        try:
            for i, (token, pos, seqs, _end) in enumerate(entries):
                batch.token[i] = token
                batch.pos[i] = pos
                batch.n_seq_id[i] = len(seqs)
                for s, seq in enumerate(seqs):
                    batch.seq_id[i][s] = seq
                batch.logits[i] = 1  # every token is an output of an embeddings context; pooling picks the ends
            batch.n_tokens = len(entries)
            status = lib.llama_decode(self._ctx, batch)
        finally:
            lib.llama_batch_free(batch)
        if status != 0:
            raise RuntimeError(
                f"llama_decode failed (status {status}) on {len(entries)} tokens ({last_llama_errors() or 'no message'}); "
                f"a prompt longer than the context (n_ctx={self.n_ctx})? Fix: LLMPlanner(..., llama_n_ctx=...) larger."
            )

    def _ensure_prefix(self, prefix: Sequence[int]) -> None:
        key = tuple(prefix)
        if key == self._prefix:
            return
        self._lib.llama_memory_clear(self._memory, True)
        self._prefix = None
        if prefix:
            self._decode([(t, p, (0,), False) for p, t in enumerate(prefix)])
            for seq in range(1, self.n_seq_max):
                self._lib.llama_memory_seq_cp(self._memory, 0, seq, -1, -1)
        self._prefix = key

    def score(
        self, prefix: Sequence[int], rows: Sequence[Sequence[int]], cues: Sequence[Sequence[int]], token_ids: Sequence[int]
    ) -> np.ndarray:
        """Logits of the label tokens after every agent's cue, for every row.

        :param prefix: the fixed instruction tokens (decoded once, kept while unchanged)
        :param rows: each environment's state tokens (after the prefix)
        :param cues: each agent's answer cue tokens (the same for every row)
        :param token_ids: the label tokens to score
        :return: logits, shape (n_rows, n_agents, n_labels), float32
        :raises ValueError: when one row's tokens and cues cannot fit in the context
        """
        n_agents = len(cues)
        labels = np.asarray(token_ids, dtype=np.int64)
        out = np.empty((len(rows), n_agents, len(labels)), dtype=np.float32)
        if not rows:
            return out
        if n_agents + 1 > self.n_seq_max:
            raise ValueError(
                f"{n_agents} agents need {n_agents + 1} llama.cpp sequences, more than n_seq_max={self.n_seq_max}."
            )
        self._ensure_prefix(prefix)
        p = len(prefix)
        cue_len = sum(len(c) for c in cues)
        start = 0
        while start < len(rows):
            # as many rows as the sequences, the context and rows_per_decode allow, at least one
            stop, tokens = start, 0
            while (
                stop < len(rows)
                and stop - start < self.rows_per_decode
                and 1 + (stop - start + 1) * n_agents <= self.n_seq_max
            ):
                need = len(rows[stop]) + cue_len
                if stop > start and p + tokens + need > self.n_ctx:
                    break
                tokens += need
                stop += 1
            if p + tokens > self.n_ctx:
                raise ValueError(
                    f"A prompt of {p + tokens} tokens does not fit llama.cpp's context of {self.n_ctx}. Fix: "
                    "LLMPlanner(..., llama_n_ctx=...) larger."
                )
            entries: list[tuple[int, int, Sequence[int], bool]] = []
            for k, row in enumerate(rows[start:stop]):
                seqs = tuple(range(1 + k * n_agents, 1 + (k + 1) * n_agents))
                entries += [(t, p + i, seqs, False) for i, t in enumerate(row)]
                for j, cue in enumerate(cues):
                    base = p + len(row)
                    entries += [(t, base + i, (seqs[j],), i == len(cue) - 1) for i, t in enumerate(cue)]
            try:
                self._decode(entries)
                hidden = np.empty((stop - start, n_agents, self.n_embd), dtype=np.float32)
                for k in range(stop - start):
                    for j in range(n_agents):  # a branch's last token is its sequence's last: the pooled state
                        pointer = self._lib.llama_get_embeddings_seq(self._ctx, 1 + k * n_agents + j)
                        hidden[k, j] = np.ctypeslib.as_array(pointer, shape=(self.n_embd,))
                out[start:stop] = self.head.logits(hidden, labels.tolist())
            finally:
                self._lib.llama_memory_seq_rm(self._memory, -1, p, -1)  # back to the prefix alone
            start = stop
        return out
