"""Scoring answers in one forward pass: tree-shaped batches, prefix key/value caches, a few head rows.

Each environment becomes one row: its state tokens, then one short branch per agent (the
agent's answer cue). A tree-shaped attention mask lets every branch see the prompt but not the
other branches, and every branch gets the positions it would have on its own, so the row
computes ``N`` independent answers in **one** forward pass, batched over environments. Only
the hidden states at the branch ends are multiplied by the output-embedding rows of the allowed
answer tokens (a handful instead of Gemma's 262k-word head). Shared by
:class:`~sb3_qmix.planners.LLMPlanner` and :mod:`sb3_qmix.finetune`, so training scores exactly
what planning scores.
"""

from __future__ import annotations

import copy
import inspect
from collections.abc import Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    import torch


@dataclass
class TreeBatch:
    """Model inputs for a batch of prompt rows, each ending in one branch per agent.

    :param input_ids: tokens, shape (n_rows, length), right-padded
    :param position_ids: positions (continuing after a cached prefix), shape (n_rows, length)
    :param attention_mask: additive mask (0 or the dtype's minimum), shape
        (n_rows, 1, length, prefix_len + length); or such a mask per layer type (see
        :func:`build_tree_batch`'s ``sliding_window``)
    :param answer_index: position of each branch's last token, shape (n_rows, n_agents);
        -1 where a row has fewer agents
    """

    input_ids: torch.Tensor
    position_ids: torch.Tensor
    attention_mask: torch.Tensor | dict[str, torch.Tensor]
    answer_index: torch.Tensor


def build_tree_batch(
    rows: Sequence[Sequence[int]],
    branches: Sequence[Sequence[Sequence[int]]],
    prefix_len: int = 0,
    pad_id: int = 0,
    dtype: torch.dtype | None = None,
    device: Any = "cpu",
    sliding_window: int | None = None,
) -> TreeBatch:
    """Lay out rows of ``[shared tokens][branch 1]...[branch N]`` with a tree attention mask.

    A token of branch ``j`` attends to the cached prefix, to the row's shared tokens and to
    the earlier tokens of its own branch, never to another branch or to padding; its
    position continues from the shared tokens as if the branch stood alone. So each branch
    end yields exactly what a separate forward of ``prefix + shared + branch`` would.

    :param rows: each row's shared tokens (the state part of its prompt)
    :param branches: each row's branches (``branches[r][j]`` = token ids of agent ``j``'s cue)
    :param prefix_len: length of the cached prefix all rows continue (0: none)
    :param pad_id: token id used for padding
    :param dtype: dtype of the additive mask (the model's); float32 when None
    :param device: device of the tensors
    :param sliding_window: the window of the model's sliding-attention layers (Gemma 3), or
        None: then ``attention_mask`` is one tensor for every layer. Otherwise it is a dict
        ``{"full_attention": mask, "sliding_attention": mask}``, the second also hiding keys
        whose position is ``sliding_window`` or more before the query's, as the model itself
        does for one sequence; so prompts longer than the window score exactly as alone
    :return: the batch
    """
    import torch

    dtype = dtype or torch.float32
    n_rows = len(rows)
    n_branches = max((len(b) for b in branches), default=0)
    lengths = [len(r) + sum(len(x) for x in b) for r, b in zip(rows, branches, strict=True)]
    length = max(lengths)
    ids = torch.full((n_rows, length), pad_id, dtype=torch.long)
    pos = torch.zeros((n_rows, length), dtype=torch.long)
    seg = torch.full((n_rows, length), -1, dtype=torch.long)  # 0 shared, j + 1 branch j, -1 padding
    answer = torch.full((n_rows, max(n_branches, 1)), -1, dtype=torch.long)
    for r, (shared, row_branches) in enumerate(zip(rows, branches, strict=True)):
        s = len(shared)
        ids[r, :s] = torch.as_tensor(list(shared), dtype=torch.long)
        pos[r, :s] = torch.arange(prefix_len, prefix_len + s)
        seg[r, :s] = 0
        start = s
        for j, branch in enumerate(row_branches):
            q = len(branch)
            if q == 0:
                raise ValueError("every branch needs at least one token (the agent's cue)")
            ids[r, start : start + q] = torch.as_tensor(list(branch), dtype=torch.long)
            pos[r, start : start + q] = torch.arange(prefix_len + s, prefix_len + s + q)
            seg[r, start : start + q] = j + 1
            answer[r, j] = start + q - 1
            start += q
    index = torch.arange(length)
    seg_q, seg_k = seg[:, :, None], seg[:, None, :]
    allowed = (index[None, :, None] >= index[None, None, :]) & (seg_k >= 0) & ((seg_k == 0) | (seg_k == seg_q))
    allowed |= torch.eye(length, dtype=torch.bool)[None]  # padding rows attend to themselves: no all-masked row
    if prefix_len:
        allowed = torch.cat([torch.ones(n_rows, length, prefix_len, dtype=torch.bool), allowed], dim=-1)

    def additive(keep: torch.Tensor) -> torch.Tensor:
        return torch.zeros(keep.shape, dtype=dtype).masked_fill_(~keep, torch.finfo(dtype).min)[:, None].to(device)

    if sliding_window is None:
        return TreeBatch(ids.to(device), pos.to(device), additive(allowed), answer.to(device))
    key_pos = torch.cat([torch.arange(prefix_len).expand(n_rows, -1), pos], dim=-1)  # (n_rows, prefix_len + length)
    near = (pos[:, :, None] - key_pos[:, None, :]) < sliding_window
    masks = {"full_attention": additive(allowed), "sliding_attention": additive(allowed & near)}
    return TreeBatch(ids.to(device), pos.to(device), masks, answer.to(device))


def _unwrap(model: Any) -> Any:
    """The transformers model inside a PEFT wrapper (LoRA layers stay injected in it)."""
    return model.get_base_model() if hasattr(model, "get_base_model") else model


def decoder_of(model: Any) -> Any:
    """The transformer stack of a causal LM, without its vocabulary head.

    :param model: a ``*ForCausalLM`` model, possibly wrapped by PEFT
    :return: the module whose output ``last_hidden_state`` feeds the head
    """
    inner = _unwrap(model)
    get_decoder = getattr(inner, "get_decoder", None)
    if get_decoder is not None:
        try:
            decoder = get_decoder()
        except (AttributeError, NotImplementedError, ValueError):
            decoder = None
        if decoder is not None and decoder is not inner:
            return decoder
    base = getattr(inner, "base_model", None)
    if base is not None and base is not inner:
        return base
    raise TypeError(
        f"Cannot find the transformer stack of {type(inner).__name__} (no get_decoder()/base_model); "
        "LLMPlanner needs a Hugging Face *ForCausalLM model."
    )


def _fork_cache(cache: Any) -> Any:
    """A copy of a key/value cache that a forward pass can extend without touching the original.

    Dynamic caches grow by ``torch.cat`` into new tensors, never in place, so the copy shares
    the prefix tensors: a shallow copy of the cache and its layers (a deep copy costs more
    than 10 ms of Python per query for Gemma's 18 layers).
    """
    fork = copy.copy(cache)
    if hasattr(cache, "layers"):  # transformers >= 4.56: one object per layer
        fork.layers = [copy.copy(layer) for layer in cache.layers]
    elif hasattr(cache, "key_cache"):  # earlier: lists of tensors
        fork.key_cache, fork.value_cache = list(cache.key_cache), list(cache.value_cache)
    else:
        fork = copy.deepcopy(cache)
    return fork


def _cache_kwarg(decoder: Any) -> str:
    """transformers 5 names the cache argument ``cache``; earlier versions ``past_key_values``."""
    params = inspect.signature(decoder.forward).parameters
    return "cache" if "cache" in params else "past_key_values"


def prefix_key_values(model: Any, prefix_ids: torch.Tensor) -> Any:
    """Key/value cache of a shared prompt prefix, run once through the model's decoder.

    Gradients flow through it as the caller's context allows (none under ``torch.no_grad``).

    :param model: the causal LM (a PEFT wrapper is fine)
    :param prefix_ids: ``(1, L)`` token ids of the prefix, at positions ``0 .. L-1``
    :return: a ``transformers.DynamicCache`` for one row
    """
    import torch
    from transformers import DynamicCache

    decoder = decoder_of(model)
    try:
        cache = DynamicCache(config=_unwrap(model).config)
    except TypeError:  # transformers < 4.56
        cache = DynamicCache()
    positions = torch.arange(prefix_ids.shape[1], device=prefix_ids.device)[None]
    decoder(input_ids=prefix_ids, position_ids=positions, use_cache=True, **{_cache_kwarg(decoder): cache})
    return cache


def answer_hidden_states(model: Any, batch: TreeBatch, cache: Any = None) -> torch.Tensor:
    """Run the transformer stack once and return the hidden states at the branch ends.

    :param model: the causal LM
    :param batch: inputs from :func:`build_tree_batch`
    :param cache: a key/value cache of the prefix, already expanded to the batch size
    :return: hidden states, shape (n_rows, n_agents, hidden_size); rows of missing branches
        hold the first token's state
    """
    decoder = decoder_of(model)
    kwargs: dict[str, Any] = {
        "input_ids": batch.input_ids,
        "position_ids": batch.position_ids,
        "attention_mask": batch.attention_mask,
        "use_cache": cache is not None,
    }
    if cache is not None:
        kwargs[_cache_kwarg(decoder)] = cache
    hidden = decoder(**kwargs).last_hidden_state  # (n_rows, length, hidden)
    index = batch.answer_index.clamp(min=0)  # (n_rows, n_agents)
    return hidden.gather(1, index[..., None].expand(-1, -1, hidden.shape[-1]))


def head_logits(model: Any, hidden: torch.Tensor, token_ids: torch.Tensor | None = None) -> torch.Tensor:
    """Vocabulary logits of hidden states, for all tokens or only for ``token_ids``.

    Scoring only the allowed tokens skips nearly all of Gemma's 262k-row head.

    :param model: the causal LM
    :param hidden: final hidden states, shape (..., hidden_size)
    :param token_ids: vocabulary rows to score, shape (k,); all when None
    :return: logits, shape (..., k) in float32, or (..., vocab_size) in the model's dtype,
        with the model's final logit soft-capping applied
    """
    import torch

    head = _unwrap(model).get_output_embeddings()
    weight, bias = head.weight, getattr(head, "bias", None)
    if token_ids is not None:  # a handful of rows: score them in float32, so bfloat16 models do not tie
        weight = weight.index_select(0, token_ids).float()
        bias = None if bias is None else bias.index_select(0, token_ids).float()
    logits = torch.nn.functional.linear(hidden.to(weight.dtype), weight, bias)
    config = _unwrap(model).config
    config = config.get_text_config() if hasattr(config, "get_text_config") else config
    cap = getattr(config, "final_logit_softcapping", None)
    if cap:
        logits = torch.tanh(logits / cap) * cap
    return logits
