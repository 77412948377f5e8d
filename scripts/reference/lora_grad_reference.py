#!/usr/bin/env python3
"""Float64 finite-difference gradients of a LoRA fine-tuning loss on the tiny LLaMA fixture
(shares no code with the Rust side; the forward pass is llama_reference.py's).

  python3 scripts/reference/lora_grad_reference.py
      reads tests/fixtures/tiny_llama/model.safetensors (f16 weights, widened to float64) and
      writes tests/fixtures/tiny_llama/lora_grad.json: for each case, seeded adapters A [r, in],
      B [out, r] (B non-zero, so dA is non-zero too), a token sequence, the rows that carry loss
      with their target tokens and weights, the loss
          L = sum_i w_i * (logsumexp(logits[row_i]) - logits[row_i, target_i])
      and dL/dA, dL/dB of every adapter by central differences (h = 1e-6) of that loss; when the
      whole stack trains, also dL/d(input embeddings) ("grad_input", [T, hidden]).
      A case with "dropout" p and "dropout_seed" drops each adapter's input with the engine's
      mask (SplitMix64 and lowbias32, written here from their published definitions): adapter
      (layer l, module index j in MODULES) uses key mix32(mix32(lo) ^ hi) of
      z = splitmix64_next(seed ^ (l << 32 | j)), and element i of its [T, in] input survives
      when mix32(key ^ i) >= floor(p * 2^32), scaled by float32(1 / (1 - p)).

Made with numpy 2.4.6, Python 3.11.
"""
import json
import struct
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from llama_reference import forward  # noqa: E402

ROOT = Path(__file__).resolve().parents[2]
TINY = ROOT / "tests/fixtures/tiny_llama"
MODULES = ["q_proj", "k_proj", "v_proj", "o_proj", "gate_proj", "up_proj", "down_proj"]
STEP = 1e-6


def read_safetensors(path):
    raw = path.read_bytes()
    n = struct.unpack("<Q", raw[:8])[0]
    header = json.loads(raw[8:8 + n])
    out = {}
    for name, info in header.items():
        if name == "__metadata__":
            continue
        a, b = info["data_offsets"]
        dt = {"F16": np.float16, "F32": np.float32}[info["dtype"]]
        out[name] = np.frombuffer(raw[8 + n + a:8 + n + b], dtype=dt).reshape(info["shape"]).astype(np.float64)
    return out


def load_weights():
    cfg_json = json.loads((TINY / "config.json").read_text())
    st = read_safetensors(TINY / "model.safetensors")
    cfg = dict(layers=cfg_json["num_hidden_layers"], hidden=cfg_json["hidden_size"],
               inter=cfg_json["intermediate_size"], heads=cfg_json["num_attention_heads"],
               kv_heads=cfg_json["num_key_value_heads"], head_dim=cfg_json["head_dim"],
               vocab=cfg_json["vocab_size"], eps=cfg_json["rms_norm_eps"],
               theta=cfg_json["rope_theta"], interleaved=False)
    W = {"embed": st["model.embed_tokens.weight"], "norm": st["model.norm.weight"],
         "lm_head": st["lm_head.weight"]}
    for l in range(cfg["layers"]):
        for m in MODULES:
            part = "mlp" if m in ("gate_proj", "up_proj", "down_proj") else "self_attn"
            W[(l, m)] = st[f"model.layers.{l}.{part}.{m}.weight"]
        W[(l, "input_layernorm")] = st[f"model.layers.{l}.input_layernorm.weight"]
        W[(l, "post_attention_layernorm")] = st[f"model.layers.{l}.post_attention_layernorm.weight"]
    return W, cfg


def loss_of(W, cfg, emb, lora, rows, targets, weights):
    logits = forward(W, cfg, emb, lora)[rows]
    mx = logits.max(axis=1, keepdims=True)
    lse = (mx + np.log(np.exp(logits - mx).sum(axis=1, keepdims=True)))[:, 0]
    return float(np.sum(weights * (lse - logits[np.arange(len(rows)), targets])))


def central_difference(L, M):
    """dL/dM by central differences, perturbing M (which L reads) in place and restoring it."""
    g = np.zeros_like(M)
    for idx in np.ndindex(M.shape):
        orig = M[idx]
        M[idx] = orig + STEP
        up = L()
        M[idx] = orig - STEP
        down = L()
        M[idx] = orig
        g[idx] = (up - down) / (2 * STEP)
    return g


M64 = (1 << 64) - 1


def splitmix64_next(state):
    z = (state + 0x9E3779B97F4A7C15) & M64
    z = ((z ^ (z >> 30)) * 0xBF58476D1CE4E5B9) & M64
    z = ((z ^ (z >> 27)) * 0x94D049BB133111EB) & M64
    return z ^ (z >> 31)


def mix32(v):
    h = np.asarray(v, dtype=np.uint64) & 0xFFFFFFFF
    h ^= h >> 16
    h = (h * 0x7FEB352D) & 0xFFFFFFFF
    h ^= h >> 15
    h = (h * 0x846CA68B) & 0xFFFFFFFF
    h ^= h >> 16
    return h


def dropout_factors(p, seed, layer, module, shape):
    z = splitmix64_next(seed ^ ((layer << 32) | MODULES.index(module)))
    key = int(mix32(int(mix32(z & 0xFFFFFFFF)) ^ (z >> 32)))
    threshold = int(np.floor(float(np.float32(p)) * 2.0**32))
    kept = mix32(np.uint64(key) ^ np.arange(int(np.prod(shape)), dtype=np.uint64)) >= threshold
    scale = np.float32(1.0) / (np.float32(1.0) - np.float32(p))
    return np.where(kept, float(scale), 0.0).reshape(shape)


def case(W, cfg, rng, name, layers, targets_modules, r, alpha, T, n_rows, dropout=None):
    shapes = {m: W[(0, m)].shape for m in MODULES}
    lora = {}
    for l in layers:
        for m in targets_modules:
            o, i = shapes[m]
            A = rng.normal(0, 0.3, (r, i)).astype(np.float32).astype(np.float64)
            B = rng.normal(0, 0.3, (o, r)).astype(np.float32).astype(np.float64)
            lora[(l, m)] = (A, B, alpha / r)
            if dropout:
                p, seed = dropout
                lora[(l, m)] += (dropout_factors(p, seed, l, m, (T, i)),)
    tokens = [int(t) for t in rng.integers(0, cfg["vocab"], T)]
    rows = sorted(int(x) for x in rng.choice(T, n_rows, replace=False))
    targets = [int(t) for t in rng.integers(0, cfg["vocab"], n_rows)]
    weights = np.array([1.0 / n_rows] * n_rows)
    emb = W["embed"][tokens]
    L = lambda: loss_of(W, cfg, emb, lora, rows, np.array(targets), weights)  # noqa: E731
    out = {"kind": "lora_grad", "name": name, "rank": r, "alpha": alpha, "first_layer": min(layers),
           "tokens": tokens, "rows": rows, "targets": targets, "weights": weights.tolist(),
           "loss": L(), "adapters": []}
    if dropout:
        out["dropout"], out["dropout_seed"] = float(np.float32(dropout[0])), str(dropout[1])
    for (l, m), (A, B, *_) in sorted(lora.items()):
        grads = [central_difference(L, M) for M in (A, B)]
        out["adapters"].append({"layer": l, "module": m, "a": A.ravel().tolist(), "b": B.ravel().tolist(),
                                "grad_a": grads[0].ravel().tolist(), "grad_b": grads[1].ravel().tolist()})
        print(name, l, m, file=sys.stderr)
    if min(layers) == 0:
        # dL/d(input embeddings): what flows into prefix embeddings (the map encoder's output).
        out["grad_input"] = central_difference(L, emb).ravel().tolist()
    return out


def main():
    W, cfg = load_weights()
    rng = np.random.default_rng(20261217)
    cases = [
        # Every projection on both layers, the whole stack trained.
        case(W, cfg, rng, "all_modules_both_layers", [0, 1], MODULES, 4, 8.0, 11, 4),
        # The paper's q, v on the top layer only, the layer below frozen.
        case(W, cfg, rng, "qv_top_layer", [1], ["q_proj", "v_proj"], 2, 16.0, 9, 3),
        # LoRA dropout on four projections of the whole stack (the input gradient crosses the
        # masks too).
        case(W, cfg, rng, "dropout_both_layers", [0, 1], ["q_proj", "v_proj", "o_proj", "down_proj"],
             2, 8.0, 10, 3, dropout=(0.25, 2**40 + 5)),
    ]
    doc = {"made_by": "python3 scripts/reference/lora_grad_reference.py (numpy %s, float64, central "
                      "differences h = %g)" % (np.__version__, STEP), "cases": cases}
    (TINY / "lora_grad.json").write_text(json.dumps(doc))
    print("wrote", TINY / "lora_grad.json")


if __name__ == "__main__":
    main()
