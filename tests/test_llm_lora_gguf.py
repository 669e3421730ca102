"""A PEFT LoRA adapter written as a GGUF LoRA for llama.cpp (the gguf package only; llama.cpp itself is in the slow tests)."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("transformers", reason="the LLM extra is not installed (pip install 'sb3_qmix[llm]')")
peft = pytest.importorskip("peft")
gguf = pytest.importorskip("gguf")

from sb3_qmix.planners.llm import tiny_random_llm  # noqa: E402
from sb3_qmix.planners.llm_lora_gguf import lora_to_gguf  # noqa: E402


def _base_gguf(path: Path, arch: str = "gemma3") -> Path:
    writer = gguf.GGUFWriter(str(path), arch)
    writer.add_tensor("token_embd.weight", np.zeros((4, 4), dtype=np.float32))
    writer.write_header_to_file()
    writer.write_kv_data_to_file()
    writer.write_tensors_to_file()
    writer.close()
    return path


def _adapter(tmp_path: Path, **lora: object) -> tuple[Path, object]:
    model, _ = tiny_random_llm(seed=0)
    config = peft.LoraConfig(r=2, lora_alpha=8, target_modules=["q_proj", "down_proj"], init_lora_weights=False, **lora)
    wrapped = peft.get_peft_model(model, config)
    wrapped.save_pretrained(tmp_path / "adapter")
    return tmp_path / "adapter", wrapped


def test_lora_gguf_names_shapes_and_alpha(tmp_path: Path) -> None:
    adapter, wrapped = _adapter(tmp_path)
    out = lora_to_gguf(adapter, _base_gguf(tmp_path / "base.gguf"), tmp_path / "lora.gguf")
    reader = gguf.GGUFReader(str(out))

    def text(key: str) -> str:
        field = reader.fields[key]
        return bytes(field.parts[field.data[0]]).decode()

    assert text("general.architecture") == "gemma3" and text("general.type") == "adapter" and text("adapter.type") == "lora"
    assert float(reader.fields["adapter.lora.alpha"].parts[-1][0]) == 8.0
    tensors = {t.name: t for t in reader.tensors}
    assert sorted(tensors) == sorted(
        f"blk.{i}.{name}.weight.lora_{ab}" for i in range(2) for name in ("attn_q", "ffn_down") for ab in "ab"
    )
    q = wrapped.base_model.model.model.layers[1].self_attn.q_proj  # type: ignore[attr-defined]
    a, b = q.lora_A["default"].weight.detach().numpy(), q.lora_B["default"].weight.detach().numpy()
    # llama.cpp wants ne = [in, r] for lora_a and [r, out] for lora_b: numpy shapes (r, in) and (out, r)
    np.testing.assert_array_equal(np.asarray(tensors["blk.1.attn_q.weight.lora_a"].data).reshape(a.shape), a)
    np.testing.assert_array_equal(np.asarray(tensors["blk.1.attn_q.weight.lora_b"].data).reshape(b.shape), b)
    assert list(tensors["blk.1.attn_q.weight.lora_a"].shape) == [a.shape[1], a.shape[0]]


def test_rslora_alpha_keeps_peft_scale(tmp_path: Path) -> None:
    adapter, _ = _adapter(tmp_path, use_rslora=True)
    out = lora_to_gguf(adapter, _base_gguf(tmp_path / "base.gguf"), tmp_path / "lora.gguf")
    alpha = float(gguf.GGUFReader(str(out)).fields["adapter.lora.alpha"].parts[-1][0])
    assert math.isclose(alpha / 2, 8 / math.sqrt(2), rel_tol=1e-6)  # llama.cpp's alpha / r == rsLoRA's alpha / sqrt(r)


def test_adapters_llama_cpp_cannot_express_are_refused(tmp_path: Path) -> None:
    adapter, _ = _adapter(tmp_path)
    config = json.loads((adapter / "adapter_config.json").read_text())
    config["rank_pattern"] = {"q_proj": 4}
    (adapter / "adapter_config.json").write_text(json.dumps(config))
    with pytest.raises(ValueError, match="per-module ranks.*backend='torch'"):
        lora_to_gguf(adapter, _base_gguf(tmp_path / "base.gguf"), tmp_path / "lora.gguf")
