"""Fine-tuning an LLM planner: expert rollouts -> JSONL prompt/answer records -> LoRA adapter.

``finetune_planner`` is loaded on first access, so collecting a dataset needs no transformers.
"""

from typing import Any

from sb3_qmix.finetune.dataset import collect_expert_dataset, make_allocation_record, make_record, read_dataset

_LAZY = {"finetune_planner": "sb3_qmix.finetune.lora", "FinetuneResult": "sb3_qmix.finetune.lora"}


def __getattr__(name: str) -> Any:
    if name in _LAZY:
        import importlib

        return getattr(importlib.import_module(_LAZY[name]), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


__all__ = [
    "FinetuneResult",
    "collect_expert_dataset",
    "finetune_planner",
    "make_allocation_record",
    "make_record",
    "read_dataset",
]
