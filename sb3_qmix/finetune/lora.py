"""LoRA fine-tuning of an LLM planner on expert records (PEFT + the transformers Trainer).

Training sees exactly the tokens :class:`~sb3_qmix.planners.LLMPlanner` scores at planning
time: each record becomes one tree-shaped row (the prompt, then one cue branch per agent,
see :func:`~sb3_qmix.planners.llm.build_tree_batch`) and the loss is the cross-entropy of the
expert's action token at each branch end, nothing else (no loss on prompt tokens).
"""

from __future__ import annotations

import json
import os
import tempfile
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from sb3_qmix.finetune.dataset import read_dataset
from sb3_qmix.planners.llm import (
    DEFAULT_MODEL,
    PLANNER_CONFIG_FILE,
    LLMPlanner,
    TreeBatch,
    _require,
    answer_hidden_states,
    build_tree_batch,
    head_logits,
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
    """

    output_dir: str
    n_train: int
    n_eval: int
    steps: int
    train_loss: float
    eval_loss: float | None
    eval_accuracy_before: float | None
    eval_accuracy: float | None


def record_prompt(prompt: PlanningPrompt, record: dict[str, Any]) -> Prompt:
    """Split a record's prompt text into the planner's instructions and state.

    :param prompt: the prompt format the planner uses
    :param record: a record from :func:`~sb3_qmix.finetune.collect_expert_dataset`
    :return: the prompt
    :raises ValueError: if the record was written with another prompt format
    """
    n_agents = int(record["n_agents"])
    instructions = prompt.instructions(
        n_agents, int(record.get("n_landmarks", n_agents)), int(record.get("n_actions", len(prompt.meanings(5))))
    )
    if not record["prompt"].startswith(instructions):
        raise ValueError(
            "A record's prompt does not start with this PlanningPrompt's instructions, so it was written with a "
            f"different prompt format (record format {record.get('format')!r}, planner {prompt.version!r}). Fix: "
            "fine-tune with the prompt= the dataset was collected with, or collect the dataset again."
        )
    return Prompt(instructions, record["prompt"][len(instructions) :])


class _Examples:
    """Records encoded into tree rows: token ids, cue branches and the label token per agent."""

    def __init__(self, planner: LLMPlanner, records: list[dict[str, Any]]) -> None:
        self.items = []
        for i, record in enumerate(records):
            n_agents, n_actions = int(record["n_agents"]), int(record.get("n_actions", 5))
            mask = np.asarray(record["action_mask"]) if "action_mask" in record else None
            actions = planner.prompt.parse_answer(record["answer"], n_agents, mask)
            if "actions" in record and list(actions) != list(record["actions"]):
                raise ValueError(f"record {i}: answer {record['answer']!r} does not parse to its actions {record['actions']}")
            prefix, state = planner.prompt_ids(record_prompt(planner.prompt, record))
            tokens = planner.action_token_ids(n_agents, n_actions).cpu().numpy()
            self.items.append({"row": prefix + state, "cues": planner.cue_ids(n_agents), "labels": tokens[actions].tolist()})

    def __len__(self) -> int:
        return len(self.items)

    def __getitem__(self, index: int) -> dict[str, Any]:
        return self.items[index]


class _Collator:
    """Pad a list of examples into a :class:`TreeBatch` plus labels (-100 where no agent)."""

    def __init__(self, pad_id: int, dtype: Any) -> None:
        self.pad_id, self.dtype = pad_id, dtype

    def __call__(self, items: list[dict[str, Any]]) -> dict[str, Any]:
        import torch

        batch = build_tree_batch([x["row"] for x in items], [x["cues"] for x in items], pad_id=self.pad_id, dtype=self.dtype)
        labels = torch.full(batch.answer_index.shape, -100, dtype=torch.long)
        for r, item in enumerate(items):
            labels[r, : len(item["labels"])] = torch.tensor(item["labels"])
        return {**asdict_shallow(batch), "labels": labels}


def asdict_shallow(batch: TreeBatch) -> dict[str, Any]:
    """:return: the batch's tensors by field name (``dataclasses.asdict`` would deep-copy them)"""
    return {name: getattr(batch, name) for name in TreeBatch.__dataclass_fields__}


def _answer_loss(model: Any, inputs: dict[str, Any]) -> Any:
    """Cross-entropy of the label token at each branch end, over the whole vocabulary."""
    import torch

    batch = TreeBatch(**{k: inputs[k] for k in TreeBatch.__dataclass_fields__})
    hidden = answer_hidden_states(model, batch)  # (B, N, H)
    logits = head_logits(model, hidden).float()  # (B, N, V): only B*N positions, not every token
    return torch.nn.functional.cross_entropy(logits.flatten(0, 1), inputs["labels"].flatten(), ignore_index=-100)


def _accuracy(planner: LLMPlanner, records: list[dict[str, Any]], batch_size: int) -> float | None:
    """Fraction of agent actions where the planner's constrained choice equals the expert's."""
    if not records:
        return None
    hits = total = 0
    for start in range(0, len(records), batch_size):
        chunk = records[start : start + batch_size]
        groups: dict[int, list[dict[str, Any]]] = {}
        for record in chunk:
            groups.setdefault(int(record["n_agents"]), []).append(record)
        for n_agents, group in groups.items():
            n_actions = int(group[0].get("n_actions", 5))
            logits = planner.score_prompts([record_prompt(planner.prompt, r) for r in group], n_agents, n_actions)
            masks = np.array([r.get("action_mask", np.ones((n_agents, n_actions))) for r in group], dtype=bool)
            chosen = np.where(masks, logits.cpu().numpy(), -np.inf).argmax(-1)
            hits += int((chosen == np.array([r["actions"] for r in group])).sum())
            total += chosen.size
    return hits / max(total, 1)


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
    epochs: float = 1.0,
    max_steps: int = -1,
    learning_rate: float = 2e-4,
    batch_size: int = 4,
    eval_fraction: float = 0.1,
    seed: int = 0,
    prompt: PlanningPrompt | None = None,
    chat_template: Any = None,
    device: str | None = None,
    dtype: Any = "float32",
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
    :param epochs: passes over the training records (ignored when ``max_steps`` > 0)
    :param max_steps: stop after this many optimisation steps (-1: use ``epochs``)
    :param learning_rate: AdamW learning rate
    :param batch_size: records per step
    :param eval_fraction: fraction of records held out for evaluation (loss and accuracy)
    :param seed: seeds the split, LoRA initialisation and data order
    :param prompt: the prompt format the records were written with (default PlanningPrompt)
    :param chat_template: conversation template, as for :class:`~sb3_qmix.planners.LLMPlanner`
    :param device: training device (CUDA when available when None)
    :param dtype: dtype of the base weights while training (float32 is the safe choice on CPU)
    :param logging_steps: steps between loss reports
    :param progress: show the Trainer's progress bar
    :return: losses and held-out accuracy before and after
    """
    transformers = _require("transformers")
    peft = _require("peft")
    import torch

    records = read_dataset(dataset)
    if not records:
        raise ValueError("the dataset is empty; collect records with collect_expert_dataset first.")
    if not 0.0 <= eval_fraction < 1.0:
        raise ValueError(f"eval_fraction must be in [0, 1), got {eval_fraction}")
    order = np.random.default_rng(seed).permutation(len(records))
    n_eval = int(round(eval_fraction * len(records)))
    n_eval = min(max(n_eval, 1 if eval_fraction > 0 and len(records) > 1 else 0), len(records) - 1)
    eval_records = [records[i] for i in order[:n_eval]]
    train_records = [records[i] for i in order[n_eval:]]

    torch.manual_seed(seed)
    planner = LLMPlanner(
        base_model, tokenizer, prompt=prompt, chat_template=chat_template, device=device, dtype=dtype,
        use_prefix_cache=False, progress=progress,
    )  # fmt: skip
    accuracy_before = _accuracy(planner, eval_records, batch_size)
    train_set, eval_set = _Examples(planner, train_records), _Examples(planner, eval_records)

    if target_modules is None:
        present = {name.rsplit(".", 1)[-1] for name, _ in planner.model.named_modules()}
        target_modules = [m for m in DEFAULT_TARGET_MODULES if m in present] or "all-linear"
    lora = peft.LoraConfig(
        r=lora_r, lora_alpha=lora_alpha, lora_dropout=lora_dropout, target_modules=target_modules, task_type="CAUSAL_LM"
    )
    model = peft.get_peft_model(planner.model, lora)  # injects LoRA layers into planner.model in place

    class AnswerTrainer(transformers.Trainer):  # type: ignore[name-defined]
        def compute_loss(self, model: Any, inputs: dict[str, Any], return_outputs: bool = False, **kwargs: Any) -> Any:
            loss = _answer_loss(model, inputs)
            return (loss, {"loss": loss}) if return_outputs else loss

    output_dir = Path(output_dir)
    scratch = tempfile.TemporaryDirectory(prefix="sb3_qmix_trainer")  # no checkpoints are kept: only the adapter
    args = transformers.TrainingArguments(
        output_dir=scratch.name,
        per_device_train_batch_size=batch_size,
        per_device_eval_batch_size=batch_size,
        num_train_epochs=epochs,
        max_steps=max_steps,
        learning_rate=learning_rate,
        logging_steps=logging_steps,
        save_strategy="no",
        eval_strategy="no",
        report_to="none",
        remove_unused_columns=False,
        label_names=["labels"],
        prediction_loss_only=True,
        disable_tqdm=not progress,
        use_cpu=planner.device.type == "cpu",
        seed=seed,
        dataloader_num_workers=0,
    )
    trainer = AnswerTrainer(
        model=model, args=args, train_dataset=train_set, eval_dataset=eval_set if len(eval_set) else None,
        data_collator=_Collator(planner.pad_id, planner.dtype),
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
    )
    if base_model is None:
        base_name = DEFAULT_MODEL
    else:
        base_name = str(base_model) if isinstance(base_model, (str, os.PathLike)) else "<object>"
    (output_dir / PLANNER_CONFIG_FILE).write_text(
        json.dumps(
            {
                "base_model": str(base_name),
                "prompt": {"scale": planner.prompt.scale, "action_meanings": planner.prompt.action_meanings},
                "prompt_format": planner.prompt.version,
                "result": asdict(result),
            },
            indent=2,
        )
    )
    return result
