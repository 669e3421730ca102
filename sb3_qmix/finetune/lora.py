"""LoRA fine-tuning of an LLM planner on expert records (PEFT + the transformers Trainer).

Training sees exactly the tokens :class:`~sb3_qmix.planners.LLMPlanner` scores at planning
time: each record becomes one tree-shaped row (the prompt, then one cue branch per agent,
see :func:`~sb3_qmix.planners.llm.build_tree_batch`) and the loss is the cross-entropy of the
expert's action token at each branch end, nothing else (no loss on prompt tokens). By default
that cross-entropy is taken over the action tokens only, the choice the planner makes; the
fixed instructions are run once per batch, not once per record, as at planning time.
"""

from __future__ import annotations

import json
import os
import tempfile
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from sb3_qmix.finetune.dataset import read_dataset
from sb3_qmix.planners.allocation import AllocationPrompt, decode_allocation
from sb3_qmix.planners.llm import MODES, LLMPlanner, default_prompt
from sb3_qmix.planners.llm_loading import DEFAULT_MODEL, PLANNER_CONFIG_FILE, _require
from sb3_qmix.planners.llm_scoring import (
    TreeBatch,
    answer_hidden_states,
    build_tree_batch,
    head_logits,
    prefix_key_values,
)
from sb3_qmix.planners.prompts import PlanningPrompt, Prompt

#: projection layers LoRA adapts by default (Llama/Gemma/Mistral/Qwen names), when present
DEFAULT_TARGET_MODULES = ("q_proj", "k_proj", "v_proj", "o_proj", "gate_proj", "up_proj", "down_proj")


@dataclass
class FinetuneResult:
    """What :func:`finetune_planner` did.

    :param output_dir: folder of the saved adapter (load with ``LLMPlanner(adapter=...)``)
    :param n_train: training records
    :param n_eval: held-out records
    :param steps: optimisation steps taken
    :param train_loss: mean training loss
    :param eval_loss: held-out loss (None without held-out records)
    :param eval_accuracy_before: fraction of held-out agent actions the base model got right
    :param eval_accuracy: the same after fine-tuning
    :param loss_history: the training loss as logged, one value every ``logging_steps`` steps
        (``train_loss`` is their mean over the whole run; the last ones say how well it fits at the end)
    """

    output_dir: str
    n_train: int
    n_eval: int
    steps: int
    train_loss: float
    eval_loss: float | None
    eval_accuracy_before: float | None
    eval_accuracy: float | None
    loss_history: list[float] = field(default_factory=list)


def record_mode(record: dict[str, Any]) -> str:
    """:return: the planner mode a record was written for (records without one are action records)"""
    return str(record.get("mode", "actions"))


def record_labels(record: dict[str, Any]) -> tuple[list[int], int, np.ndarray | None]:
    """What a record teaches: each agent's answer label, the number of labels, and the label mask.

    :param record: a record from :func:`~sb3_qmix.finetune.collect_expert_dataset`
    :return: ``(labels, n_labels, mask)``: the actions (or, in allocation mode, landmarks) of
        the agents, how many actions (landmarks) there are, and the action mask (None: all allowed)
    """
    if record_mode(record) == "allocate":
        return list(record["allocation"]), int(record["n_landmarks"]), None
    mask = np.asarray(record["action_mask"]) if "action_mask" in record else None
    return list(record["actions"]), int(record.get("n_actions", 5)), mask


def record_prompt(prompt: PlanningPrompt | AllocationPrompt, record: dict[str, Any]) -> Prompt:
    """Split a record's prompt text into the planner's instructions and state.

    :param prompt: the prompt format the planner uses
    :param record: a record from :func:`~sb3_qmix.finetune.collect_expert_dataset`
    :return: the prompt
    :raises ValueError: if the record was written with another prompt format
    """
    n_agents = int(record["n_agents"])
    instructions = prompt.instructions(n_agents, int(record.get("n_landmarks", n_agents)), int(record.get("n_actions", 5)))
    if not record["prompt"].startswith(instructions):
        raise ValueError(
            "A record's prompt does not start with this PlanningPrompt's instructions, so it was written with a "
            f"different prompt format or mode (record format {record.get('format')!r}, planner {prompt.version!r}). Fix: "
            "fine-tune with the prompt= the dataset was collected with, or collect the dataset again."
        )
    return Prompt(instructions, record["prompt"][len(instructions) :])


class _Examples:
    """Records encoded into tree rows: token ids, cue branches and the label token per agent."""

    def __init__(self, planner: LLMPlanner, records: list[dict[str, Any]]) -> None:
        self.items = []
        for i, record in enumerate(records):
            n_agents = int(record["n_agents"])
            labels, n_actions, mask = record_labels(record)
            # an allocation answer is checked against the number of landmarks, an action answer against the mask
            check = n_actions if planner.mode == "allocate" else mask
            actions = planner.prompt.parse_answer(record["answer"], n_agents, check)
            if list(actions) != labels:
                raise ValueError(f"record {i}: answer {record['answer']!r} does not parse to its labels {labels}")
            prefix, state = planner.prompt_ids(record_prompt(planner.prompt, record))
            tokens = planner.action_token_ids(n_agents, n_actions).cpu().numpy()
            self.items.append(
                {
                    "prefix": prefix, "state": state, "cues": planner.cue_ids(n_agents),
                    "labels": tokens[actions].tolist(), "actions": actions.tolist(), "action_tokens": tokens.tolist(),
                    "mask": (np.ones((n_agents, n_actions)) if mask is None else mask).astype(bool).tolist(),
                }
            )  # fmt: skip

    def __len__(self) -> int:
        return len(self.items)

    def __getitem__(self, index: int) -> dict[str, Any]:
        return self.items[index]


class _Collator:
    """Pad a list of examples into a :class:`TreeBatch` plus labels (-100 where no agent).

    When every example of the batch starts with the same instructions (one task size) and
    ``share_prefix`` is on, the instructions go into ``prefix_ids`` once and the rows hold only
    the states: the loss runs the prefix once and lets every row attend to its keys and values,
    as the planner's prefix cache does. Also returns, per agent, the action a label stands for
    (``action_labels``), the vocabulary tokens of the actions and the action mask, for the loss
    over the action tokens only.
    """

    def __init__(self, pad_id: int, dtype: Any, share_prefix: bool = True) -> None:
        self.pad_id, self.dtype, self.share_prefix = pad_id, dtype, share_prefix

    def __call__(self, items: list[dict[str, Any]]) -> dict[str, Any]:
        import torch

        prefixes = {tuple(x["prefix"]) for x in items}
        shared = self.share_prefix and len(prefixes) == 1 and len(items[0]["prefix"]) > 0
        rows = [x["state"] if shared else x["prefix"] + x["state"] for x in items]
        prefix = items[0]["prefix"] if shared else []
        batch = build_tree_batch(
            rows, [x["cues"] for x in items], prefix_len=len(prefix), pad_id=self.pad_id, dtype=self.dtype
        )
        n_agents = batch.answer_index.shape[1]
        n_actions = max(len(x["action_tokens"]) for x in items)
        labels = torch.full((len(items), n_agents), -100, dtype=torch.long)
        action_labels = torch.full((len(items), n_agents), -100, dtype=torch.long)
        action_tokens = torch.zeros((len(items), n_actions), dtype=torch.long)
        action_mask = torch.zeros((len(items), n_agents, n_actions), dtype=torch.bool)
        for r, item in enumerate(items):
            n, a = len(item["labels"]), len(item["action_tokens"])
            labels[r, :n] = torch.tensor(item["labels"])
            action_labels[r, :n] = torch.tensor(item["actions"])
            action_tokens[r, :a] = torch.tensor(item["action_tokens"])
            action_mask[r, :n, :a] = torch.tensor(item["mask"])
        return {
            **asdict_shallow(batch), "labels": labels, "action_labels": action_labels, "action_tokens": action_tokens,
            "action_mask": action_mask, "prefix_ids": torch.tensor([prefix], dtype=torch.long),
        }  # fmt: skip


def asdict_shallow(batch: TreeBatch) -> dict[str, Any]:
    """:return: the batch's tensors by field name (``dataclasses.asdict`` would deep-copy them)"""
    return {name: getattr(batch, name) for name in TreeBatch.__dataclass_fields__}


def _prefix_cache(model: Any, prefix_ids: Any, n_rows: int) -> Any:
    """Key/value cache of the shared instructions, computed with gradients and expanded to the batch."""
    cache = prefix_key_values(model, prefix_ids)
    cache.batch_repeat_interleave(n_rows)  # differentiable: the gradients of all rows add up on the prefix
    return cache


def _answer_loss(model: Any, inputs: dict[str, Any], loss_on: str = "actions") -> Any:
    """Cross-entropy of the expert's choice at each branch end.

    :param loss_on: ``"actions"``: over the available action tokens only (what the planner
        compares); ``"vocab"``: over the whole vocabulary
    """
    import torch

    batch = TreeBatch(**{k: inputs[k] for k in TreeBatch.__dataclass_fields__})
    prefix_ids = inputs.get("prefix_ids")
    cache = None
    if prefix_ids is not None and prefix_ids.numel() > 0:
        cache = _prefix_cache(model, prefix_ids, batch.input_ids.shape[0])
    hidden = answer_hidden_states(model, batch, cache)  # (B, N, H)
    if loss_on == "vocab" or "action_tokens" not in inputs:
        logits = head_logits(model, hidden).float()  # (B, N, V): only B*N positions, not every token
        return torch.nn.functional.cross_entropy(logits.flatten(0, 1), inputs["labels"].flatten(), ignore_index=-100)
    if loss_on != "actions":
        raise ValueError(f"loss_on must be 'actions' or 'vocab', got {loss_on!r}")
    tokens = inputs["action_tokens"]  # (B, A); rows of one batch share them when the task size is shared
    if not bool((tokens == tokens[:1]).all()):
        raise ValueError("loss_on='actions' needs the same action tokens in every record of a batch")
    logits = head_logits(model, hidden, tokens[0])  # (B, N, A) float32, soft-capped as at planning time
    logits = logits.masked_fill(~inputs["action_mask"], torch.finfo(logits.dtype).min)
    return torch.nn.functional.cross_entropy(logits.flatten(0, 1), inputs["action_labels"].flatten(), ignore_index=-100)


def _accuracy(planner: LLMPlanner, records: list[dict[str, Any]], batch_size: int) -> float | None:
    """Fraction of agent answers (actions or landmarks) where the planner's constrained choice equals the label."""
    if not records:
        return None
    hits = total = 0
    for start in range(0, len(records), batch_size):
        chunk = records[start : start + batch_size]
        groups: dict[int, list[dict[str, Any]]] = {}
        for record in chunk:
            groups.setdefault(int(record["n_agents"]), []).append(record)
        for n_agents, group in groups.items():
            n_actions = record_labels(group[0])[1]
            logits = planner.score_prompts([record_prompt(planner.prompt, r) for r in group], n_agents, n_actions)
            if planner.mode == "allocate":  # the planner's own decoding, under the distinct-landmark constraint
                chosen = decode_allocation(logits.cpu().numpy(), planner.decoding)
            else:
                masks = np.array([r.get("action_mask", np.ones((n_agents, n_actions))) for r in group], dtype=bool)
                chosen = np.where(masks, logits.cpu().numpy(), -np.inf).argmax(-1)
            hits += int((chosen == np.array([record_labels(r)[0] for r in group])).sum())
            total += chosen.size
    return hits / max(total, 1)


#: the Trainer settings every fine-tune shares: no checkpoints or evaluation loop (the adapter is saved
#: once at the end), the records' own columns kept for the collator, the loss only
_FIXED_TRAINING_ARGS: dict[str, Any] = dict(
    save_strategy="no", eval_strategy="no", report_to="none", remove_unused_columns=False, label_names=["labels"],
    prediction_loss_only=True, dataloader_num_workers=0,
)


def _answer_trainer_class(transformers: Any, loss_on: str) -> type:
    """A ``transformers.Trainer`` whose loss is :func:`_answer_loss` over the answer tokens (``loss_on``)."""

    class AnswerTrainer(transformers.Trainer):  # type: ignore[name-defined,misc]
        def compute_loss(self, model: Any, inputs: dict[str, Any], return_outputs: bool = False, **kwargs: Any) -> Any:
            loss = _answer_loss(model, inputs, loss_on)
            return (loss, {"loss": loss}) if return_outputs else loss

    return AnswerTrainer


def finetune_planner(
    dataset: str | os.PathLike | list[dict[str, Any]],
    base_model: Any = None,
    output_dir: str | os.PathLike = "lora-planner",
    *,
    tokenizer: Any = None,
    lora_r: int = 16,
    lora_alpha: int = 32,
    lora_dropout: float = 0.05,
    target_modules: list[str] | str | None = None,
    lora_layers: int | None = None,
    epochs: float = 1.0,
    max_steps: int = -1,
    learning_rate: float = 2e-4,
    batch_size: int = 4,
    eval_fraction: float = 0.1,
    seed: int = 0,
    mode: str | None = None,
    prompt: PlanningPrompt | AllocationPrompt | None = None,
    chat_template: Any = None,
    device: str | None = None,
    dtype: Any = "float32",
    bf16: bool = False,
    loss_on: str = "actions",
    share_prefix: bool = True,
    eval_dataset: str | os.PathLike | list[dict[str, Any]] | None = None,
    training_args: dict[str, Any] | None = None,
    callbacks: list[Any] | None = None,
    logging_steps: int = 10,
    progress: bool = True,
) -> FinetuneResult:
    """Fine-tune a LoRA adapter so an LLM planner imitates expert records.

    :param dataset: a JSONL file from :func:`~sb3_qmix.finetune.collect_expert_dataset`, or its records
    :param base_model: None for the default model (Gemma 3 270M), a hub id or folder, or a
        ready ``PreTrainedModel`` (pass ``tokenizer`` too; LoRA layers are injected into it)
    :param output_dir: where the adapter and ``sb3_qmix_planner.json`` are saved
    :param tokenizer: the tokenizer of a ready model
    :param lora_r: LoRA rank
    :param lora_alpha: LoRA scaling numerator (scale = alpha / r)
    :param lora_dropout: dropout on the LoRA input
    :param target_modules: module names to adapt; the attention and MLP projections present
        in the model when None, or ``"all-linear"``
    :param lora_layers: adapt only the last ``lora_layers`` decoder layers (None: all). The
        backward pass then stops at the lowest adapted layer, so each step costs less
    :param epochs: passes over the training records (ignored when ``max_steps`` > 0)
    :param max_steps: stop after this many optimisation steps (-1: use ``epochs``)
    :param learning_rate: AdamW learning rate
    :param batch_size: records per step
    :param eval_fraction: fraction of records held out for evaluation (loss and accuracy);
        ignored when ``eval_dataset`` is given
    :param seed: seeds the split, LoRA initialisation and data order
    :param mode: ``"actions"`` or ``"allocate"``; the records' own mode when None (every record
        must have the planner's mode). Recorded with the adapter, which then loads only in it
    :param prompt: the prompt format the records were written with; when None, the mode's
        default prompt with the settings the records carry (``prompt_config``, written by
        :func:`~sb3_qmix.finetune.collect_expert_dataset` in allocation mode, e.g.
        ``facts=True``), so training sees the prompt the planner will ask. Its version is
        recorded, and loading under another version is refused
    :param chat_template: conversation template, as for :class:`~sb3_qmix.planners.LLMPlanner`
    :param device: training device (CUDA when available when None)
    :param dtype: dtype of the base weights while training (float32 is the safe choice on CPU)
    :param bf16: run forward and backward under bfloat16 autocast (the Trainer's ``bf16``),
        weights and LoRA parameters staying in ``dtype``; about twice as fast on CPUs with
        AMX / AVX512-BF16 and on recent GPUs
    :param loss_on: ``"actions"``: cross-entropy over the available action tokens only, the
        choice the planner makes; ``"vocab"``: over the whole vocabulary (spends part of the
        update on pushing the action tokens above every other word)
    :param share_prefix: run the fixed instructions once per batch instead of once per record
        (same loss and gradients; fewer tokens per step)
    :param eval_dataset: held-out records (a JSONL file or records), e.g. from other env
        seeds; when None, ``eval_fraction`` of ``dataset`` is held out
    :param training_args: further ``transformers.TrainingArguments`` (e.g. ``warmup_steps``,
        ``lr_scheduler_type``); they override the ones set here
    :param callbacks: ``transformers.TrainerCallback`` objects for the Trainer (e.g. one that
        stops training at a wall-clock limit)
    :param logging_steps: steps between loss reports
    :param progress: show the Trainer's progress bar
    :return: losses and held-out accuracy before and after
    """
    transformers = _require("transformers")
    peft = _require("peft")
    import torch

    train_records, eval_records = _split_records(dataset, eval_dataset, eval_fraction, seed)
    if loss_on not in ("actions", "vocab"):
        raise ValueError(f"loss_on must be 'actions' or 'vocab', got {loss_on!r}")
    mode = _records_mode(mode, [*train_records, *eval_records])
    prompt = prompt if prompt is not None else default_prompt(mode, _records_prompt_config(mode, train_records))

    torch.manual_seed(seed)
    planner = LLMPlanner(
        base_model, tokenizer, mode=mode, prompt=prompt, chat_template=chat_template, device=device, dtype=dtype,
        use_prefix_cache=False, progress=progress, backend="torch",  # training runs on torch, whatever is installed
    )  # fmt: skip
    accuracy_before = _accuracy(planner, eval_records, batch_size)
    train_set, eval_set = _Examples(planner, train_records), _Examples(planner, eval_records)

    lora = _lora_config(peft, planner.model, lora_r, lora_alpha, lora_dropout, target_modules, lora_layers)
    model = peft.get_peft_model(planner.model, lora)  # injects LoRA layers into planner.model in place

    output_dir = Path(output_dir)
    scratch = tempfile.TemporaryDirectory(prefix="sb3_qmix_trainer")  # no checkpoints are kept: only the adapter
    options: dict[str, Any] = dict(
        output_dir=scratch.name, per_device_train_batch_size=batch_size, per_device_eval_batch_size=batch_size,
        num_train_epochs=epochs, max_steps=max_steps, learning_rate=learning_rate, logging_steps=logging_steps,
        disable_tqdm=not progress, use_cpu=planner.device.type == "cpu", seed=seed, bf16=bf16, **_FIXED_TRAINING_ARGS,
    )  # fmt: skip
    options.update(training_args or {})
    args = transformers.TrainingArguments(**options)
    trainer = _answer_trainer_class(transformers, loss_on)(
        model=model, args=args, train_dataset=train_set, eval_dataset=eval_set if len(eval_set) else None,
        data_collator=_Collator(planner.pad_id, planner.dtype, share_prefix=share_prefix), callbacks=callbacks,
    )  # fmt: skip
    with scratch:
        output = trainer.train()
        eval_loss = trainer.evaluate()["eval_loss"] if len(eval_set) else None
    model.eval()
    accuracy = _accuracy(planner, eval_records, batch_size)

    output_dir.mkdir(parents=True, exist_ok=True)
    model.save_pretrained(str(output_dir))
    result = FinetuneResult(
        output_dir=str(output_dir),
        n_train=len(train_set),
        n_eval=len(eval_set),
        steps=int(output.global_step),
        train_loss=float(output.training_loss),
        eval_loss=None if eval_loss is None else float(eval_loss),
        eval_accuracy_before=accuracy_before,
        eval_accuracy=accuracy,
        loss_history=[float(entry["loss"]) for entry in trainer.state.log_history if "loss" in entry],
    )
    _write_planner_config(output_dir, planner, base_model, result)
    return result


def _split_records(
    dataset: str | os.PathLike | list[dict[str, Any]],
    eval_dataset: str | os.PathLike | list[dict[str, Any]] | None,
    eval_fraction: float,
    seed: int,
) -> tuple[list[dict[str, Any]], list[dict[str, Any]]]:
    """:return: the training records (shuffled with ``seed``) and the held-out ones (``eval_dataset``, else a fraction)."""
    records = read_dataset(dataset)
    if not records:
        raise ValueError("the dataset is empty; collect records with collect_expert_dataset first.")
    if not 0.0 <= eval_fraction < 1.0:
        raise ValueError(f"eval_fraction must be in [0, 1), got {eval_fraction}")
    order = np.random.default_rng(seed).permutation(len(records))
    if eval_dataset is not None:
        return [records[i] for i in order], read_dataset(eval_dataset)
    n_eval = int(round(eval_fraction * len(records)))
    n_eval = min(max(n_eval, 1 if eval_fraction > 0 and len(records) > 1 else 0), len(records) - 1)
    return [records[i] for i in order[n_eval:]], [records[i] for i in order[:n_eval]]


def _records_prompt_config(mode: str, records: list[dict[str, Any]]) -> dict[str, Any] | None:
    """:return: the prompt settings the records were written with (allocation records carry them), or None."""
    configs = [r.get("prompt_config") for r in records if r.get("prompt_config") is not None and record_mode(r) == mode]
    if not configs:
        return None
    if any(c != configs[0] for c in configs):
        raise ValueError("the dataset mixes records of different prompt settings; collect it again with one prompt")
    return dict(configs[0])


def _records_mode(mode: str | None, records: list[dict[str, Any]]) -> str:
    """:return: the fine-tune's mode: ``mode``, else the records' own; every record must have it."""
    modes = {record_mode(r) for r in records}
    if mode is None:
        mode = modes.pop() if len(modes) == 1 else "actions"
    if mode not in MODES:
        raise ValueError(f"mode must be one of {MODES}, got {mode!r}")
    if modes - {mode}:
        raise ValueError(
            f"the dataset holds records of mode {sorted(modes)}, but the fine-tune is for mode={mode!r}. Fix: collect "
            f"the dataset with mode={mode!r} (sb3-qmix collect --mode {mode})."
        )
    return mode


def _lora_config(
    peft: Any,
    model: Any,
    lora_r: int,
    lora_alpha: int,
    lora_dropout: float,
    target_modules: list[str] | str | None,
    lora_layers: int | None,
) -> Any:
    """:return: the ``peft.LoraConfig``: the default projections present in ``model``, the last ``lora_layers`` layers."""
    if target_modules is None:
        present = {name.rsplit(".", 1)[-1] for name, _ in model.named_modules()}
        target_modules = [m for m in DEFAULT_TARGET_MODULES if m in present] or "all-linear"
    layers: dict[str, Any] = {}
    if lora_layers is not None:
        config = model.config
        config = config.get_text_config() if hasattr(config, "get_text_config") else config
        n_layers = int(config.num_hidden_layers)
        if not 1 <= lora_layers <= n_layers:
            raise ValueError(f"lora_layers must be in 1..{n_layers} (the model's layers), got {lora_layers}")
        layers["layers_to_transform"] = list(range(n_layers - lora_layers, n_layers))
    return peft.LoraConfig(
        r=lora_r,
        lora_alpha=lora_alpha,
        lora_dropout=lora_dropout,
        target_modules=target_modules,
        task_type="CAUSAL_LM",
        **layers,
    )


def _write_planner_config(output_dir: Path, planner: LLMPlanner, base_model: Any, result: FinetuneResult) -> None:
    """Write ``sb3_qmix_planner.json`` beside the adapter: base model, mode, prompt and its version, the result."""
    if base_model is None:
        base_name = DEFAULT_MODEL
    else:
        base_name = str(base_model) if isinstance(base_model, (str, os.PathLike)) else "<object>"
    (output_dir / PLANNER_CONFIG_FILE).write_text(
        json.dumps(
            {
                "base_model": str(base_name),
                "mode": planner.mode,
                "prompt_class": type(planner.prompt).__name__,
                "prompt": planner.prompt.config(),
                "prompt_format": planner.prompt.version,
                "chat_template": planner.conversation._asdict(),
                "result": asdict(result),
            },
            indent=2,
        )
    )
