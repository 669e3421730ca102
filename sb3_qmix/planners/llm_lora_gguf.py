"""A PEFT LoRA adapter (from :func:`~sb3_qmix.finetune.finetune_planner`) written as a GGUF LoRA for llama.cpp.

Why a GGUF LoRA and not a merged GGUF: merging changes every adapted weight, so a merged model
would have to be written in float16/float32 (several times the 250 MB of the Q4_K_M file and
slower on CPU) or quantised again (new rounding the torch backend does not see). A LoRA file
leaves the base model's quantised weights exactly as shipped, which the torch backend also
runs (dequantised), and adds the same float32 low-rank update on both backends; it is a few
megabytes and converts in well under a second.

The file follows llama.cpp's adapter format: ``general.type = "adapter"``,
``adapter.type = "lora"``, ``adapter.lora.alpha`` and, for each adapted projection,
``blk.{i}.{tensor}.weight.lora_a`` (shape ``(r, in)``) and ``.lora_b`` (``(out, r)``); llama.cpp
scales the update by ``alpha / r`` as PEFT does.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import re
from pathlib import Path

#: Hugging Face projection names -> llama.cpp tensor names (Llama, Gemma, Qwen, Mistral layouts)
TENSOR_NAMES = {
    "self_attn.q_proj": "attn_q",
    "self_attn.k_proj": "attn_k",
    "self_attn.v_proj": "attn_v",
    "self_attn.o_proj": "attn_output",
    "mlp.gate_proj": "ffn_gate",
    "mlp.up_proj": "ffn_up",
    "mlp.down_proj": "ffn_down",
}
_KEY = re.compile(r".*\blayers\.(\d+)\.(self_attn\.\w+|mlp\.\w+)\.lora_([AB])(?:\.default)?\.weight$")


def _architecture(base_gguf: Path) -> str:
    from gguf import GGUFReader

    field = GGUFReader(str(base_gguf)).fields["general.architecture"]
    return bytes(field.parts[field.data[0]]).decode()


def lora_to_gguf(adapter: str | os.PathLike, base_gguf: str | os.PathLike, output: str | os.PathLike) -> Path:
    """Write the LoRA adapter in ``adapter`` as a GGUF LoRA for the GGUF model ``base_gguf``.

    :param adapter: a PEFT adapter folder (``adapter_config.json`` and ``adapter_model.safetensors``)
    :param base_gguf: the base model's GGUF file (its architecture is recorded in the adapter)
    :param output: the ``.gguf`` file to write (written to a temporary sibling, then renamed)
    :return: ``output``
    :raises ValueError: for an adapter llama.cpp cannot apply as a plain LoRA (DoRA, per-module
        ranks or alphas, adapted embeddings or heads), naming the fix
    """
    import numpy as np
    from gguf import GGUFWriter
    from safetensors.numpy import load_file

    adapter, output = Path(adapter), Path(output)
    config = json.loads((adapter / "adapter_config.json").read_text())
    if config.get("use_dora") or config.get("rank_pattern") or config.get("alpha_pattern"):
        raise ValueError(
            f"The adapter in {adapter} uses DoRA or per-module ranks/alphas, which a llama.cpp LoRA file cannot express. "
            "Fix: backend='torch', or fine-tune a plain LoRA."
        )
    rank, alpha = int(config["r"]), float(config["lora_alpha"])
    if config.get("use_rslora"):
        alpha = alpha * math.sqrt(rank)  # rsLoRA scales by alpha / sqrt(r); llama.cpp by alpha / r
    weights_file = adapter / "adapter_model.safetensors"
    if not weights_file.exists():
        raise ValueError(
            f"No adapter_model.safetensors in {adapter}. Fix: save the adapter with safetensors (PEFT's default)."
        )
    tensors = load_file(str(weights_file))
    out: dict[str, np.ndarray] = {}
    for key, value in tensors.items():
        match = _KEY.match(key)
        if match is None or match.group(2) not in TENSOR_NAMES:
            raise ValueError(
                f"The adapter in {adapter} adapts {key!r}, which has no llama.cpp LoRA counterpart here "
                f"(supported: {sorted(TENSOR_NAMES)}). Fix: backend='torch', or fine-tune with those target_modules."
            )
        layer, module, ab = match.groups()
        out[f"blk.{layer}.{TENSOR_NAMES[module]}.weight.lora_{ab.lower()}"] = np.ascontiguousarray(value, dtype=np.float32)
    output.parent.mkdir(parents=True, exist_ok=True)
    partial = output.with_name(output.name + f".partial{os.getpid()}")
    writer = GGUFWriter(str(partial), _architecture(Path(base_gguf)))
    writer.add_string("general.type", "adapter")
    writer.add_string("adapter.type", "lora")
    writer.add_float32("adapter.lora.alpha", alpha)
    for name in sorted(out):
        writer.add_tensor(name, out[name])
    writer.write_header_to_file()
    writer.write_kv_data_to_file()
    writer.write_tensors_to_file()
    writer.close()
    os.replace(partial, output)
    return output


def cached_lora_gguf(adapter: str | os.PathLike, base_gguf: str | os.PathLike, cache: str | os.PathLike | None = None) -> Path:
    """The adapter's GGUF LoRA file, converted once into the cache folder (keyed by the adapter's contents).

    :param adapter: the PEFT adapter folder
    :param base_gguf: the base model's GGUF file
    :param cache: cache folder (see :func:`~sb3_qmix.planners.llm_loading.cache_dir`)
    :return: the GGUF LoRA file
    """
    from sb3_qmix.planners.llm_loading import cache_dir

    digest = hashlib.sha256()
    for name in ("adapter_config.json", "adapter_model.safetensors"):
        path = Path(adapter) / name
        if path.exists():
            digest.update(name.encode() + path.read_bytes())
    target = cache_dir(cache) / "lora-gguf" / f"{digest.hexdigest()[:24]}.gguf"
    if not target.exists():
        lora_to_gguf(adapter, base_gguf, target)
    return target
