#!/usr/bin/env python3
"""What a PEFT LoRA adapter of ours means to PEFT and `transformers`, in float64 numpy.

  python3 scripts/reference/peft_adapter_reference.py [ADAPTER_DIR [GGUF]]
      (defaults: weights/navagent-lora, weights/cache/SmolLM2-135M-Instruct-Q4_1.gguf)
      writes tests/fixtures/navagent_lora_peft.json: for a decision prompt laid out as the
      agent lays it out, the last position's top logits of the base model and of the model with
      the adapter, and the adapter's greedy continuation.

The engine trains over the GGUF file, whose q_proj and k_proj rows llama.cpp's converter
permuted for the interleaved RoPE layout, and saves the adapter in the Hugging Face layout. This
script takes that claim at its word and checks it independently: it undoes the permutation of
the dequantized GGUF weights (giving the checkpoint `transformers` would load), runs the
half-split RoPE forward of that checkpoint, and applies the adapter exactly as PEFT's LoRA
layer does (y = W x + (lora_alpha / r) * B (A x), A [r, in], B [out, r], on the layers in
`layers_to_transform`). An adapter saved with q/k rows in the wrong order gives other logits.

Made with numpy 2.4.6, gguf 0.17.1, regex (pip install numpy gguf regex), Python 3.11.
"""
import json
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from llama_reference import ROOT, bpe_tokenize, forward, load_smollm2  # noqa: E402
from lora_grad_reference import read_safetensors  # noqa: E402

# A decision prompt as the agent writes it with VELMA's rule (src/agent/prompt.rs): the header,
# the instruction, Map2seq's automatic first forward, then steps, each observation on its own
# line, ending at the number of the step to decide.
PROMPT = (
    "Navigate to the described target location!\n"
    "Action Space: forward, left, right, turn_around, stop\n"
    "Navigation Instructions: \"Go straight to the light and turn left. Pass the bank on your "
    "right and stop at the second light, just before the pharmacy.\"\n"
    "Action Sequence:\n"
    "1. forward\n"
    "2. forward\n"
    "There is a 4-way intersection.\n"
    "3. left\n"
    "4. forward\n"
    "5. forward\n"
    "There is a 3-way intersection.\n"
    "6."
)
N_NEW = 6
TOP = 20


def gguf_to_hf_rows(w, n_head):
    """Undo llama.cpp's q/k permutation: GGUF row h*D + 2i + s holds HF row h*D + s*D/2 + i."""
    out_dim = w.shape[0]
    half = out_dim // n_head // 2
    return w.reshape(n_head, half, 2, *w.shape[1:]).swapaxes(1, 2).reshape(w.shape)


def peft_lora(adapter_dir, layers):
    """{(layer, module): (A, B, scale)} as PEFT's LoraLayer applies them."""
    cfg = json.loads((Path(adapter_dir) / "adapter_config.json").read_text())
    tensors = read_safetensors(Path(adapter_dir) / "adapter_model.safetensors")
    scale = float(cfg["lora_alpha"]) / int(cfg["r"])
    allowed = set(cfg.get("layers_to_transform") or range(layers))
    lora = {}
    for l in range(layers):
        for m in cfg["target_modules"]:
            part = "mlp" if m in ("gate_proj", "up_proj", "down_proj") else "self_attn"
            key = f"base_model.model.model.layers.{l}.{part}.{m}"
            if l not in allowed:
                assert key + ".lora_A.weight" not in tensors, key
                continue
            A, B = tensors[key + ".lora_A.weight"], tensors[key + ".lora_B.weight"]
            assert A.shape[0] == cfg["r"] and B.shape[1] == cfg["r"], key
            lora[(l, m)] = (A, B, scale)
    assert len(lora) * 2 == len(tensors), "adapter tensors this script did not place"
    return cfg, lora


def top(logits):
    return [[int(i), float(logits[i])] for i in np.argsort(-logits)[:TOP]]


def main():
    adapter = Path(sys.argv[1]) if len(sys.argv) > 1 else ROOT / "weights/navagent-lora"
    gguf_path = sys.argv[2] if len(sys.argv) > 2 else str(ROOT / "weights/cache/SmolLM2-135M-Instruct-Q4_1.gguf")
    W, cfg, (toks, merges, specials), _, _ = load_smollm2(gguf_path)
    ids = bpe_tokenize(PROMPT, toks, merges, specials)

    # The checkpoint `transformers` would load: q/k rows back in HF order, half-split RoPE.
    W_hf = dict(W)
    for l in range(cfg["layers"]):
        W_hf[(l, "q_proj")] = gguf_to_hf_rows(W[(l, "q_proj")], cfg["heads"])
        W_hf[(l, "k_proj")] = gguf_to_hf_rows(W[(l, "k_proj")], cfg["kv_heads"])
    cfg_hf = dict(cfg, interleaved=False)
    base_gguf = forward(W, cfg, W["embed"][ids])[-1]
    base_hf = forward(W_hf, cfg_hf, W["embed"][ids])[-1]
    # The un-permutation is right: both layouts are the same model.
    assert np.max(np.abs(base_gguf - base_hf)) < 1e-8, np.max(np.abs(base_gguf - base_hf))

    adapter_cfg, lora = peft_lora(adapter, cfg["layers"])
    seq = list(ids)
    adapted, margins = None, []
    for step in range(N_NEW):
        logits = forward(W_hf, cfg_hf, W["embed"][seq], lora)[-1]
        if step == 0:
            adapted = logits
        srt = np.sort(logits)
        margins.append(float(srt[-1] - srt[-2]))
        seq.append(int(np.argmax(logits)))
    effect = float(np.max(np.abs(adapted - base_hf)))
    fx = {
        "made_by": "python3 scripts/reference/peft_adapter_reference.py (numpy %s, float64)" % np.__version__,
        "adapter": str(adapter.relative_to(ROOT)) if adapter.is_relative_to(ROOT) else str(adapter),
        "adapter_r": adapter_cfg["r"], "adapter_alpha": adapter_cfg["lora_alpha"],
        "prompt": PROMPT, "prompt_ids": ids,
        "base_top": top(base_hf), "adapted_top": top(adapted),
        "adapted_continuation": seq[len(ids):],
        "adapter_max_logit_change": effect,
        "continuation_margins": margins,
    }
    out = ROOT / "tests/fixtures/navagent_lora_peft.json"
    out.write_text(json.dumps(fx))
    print(f"wrote {out}: {len(ids)} prompt tokens, adapter moves a logit by up to {effect:.3f}, "
          f"continuation {fx['adapted_continuation']}, top-2 margins {np.round(margins, 3).tolist()}")


if __name__ == "__main__":
    main()
