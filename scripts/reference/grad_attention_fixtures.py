#!/usr/bin/env python3
"""Float64 numpy reference for the attention backward of navagent-gpu: analytic gradients of
L = sum(d_out * out) with out = softmax(scale * q k^T + mask) v per sequence and head
(grouped-query head map h -> h // (n_heads // n_kv_heads), causal and key-length masks,
queries at positions q_offset + i). Shares no code with the Rust side: the gradients use the
textbook softmax Jacobian on the whole score matrix,
    dP = dO V^T,  dS = P * (dP - rowsum(dP * P)),  dQ = scale dS K,  dK = scale dS^T Q,
    dV = P^T dO,
summed over the query heads of each KV head.

Writes tests/fixtures/grad_attention.json. Inputs are drawn in float64 and rounded to float32
(what the device holds); the gradients are computed in float64 from those values. Run from
the repository root:

    python3 scripts/reference/grad_attention_fixtures.py
"""
import json
import platform
from pathlib import Path

import numpy as np

OUT = Path(__file__).resolve().parents[2] / "tests" / "fixtures" / "grad_attention.json"
SEED = 20250301
rng = np.random.default_rng(SEED)


def rand(*shape):
    return rng.uniform(-1.0, 1.0, size=shape).astype(np.float32).astype(np.float64)


def flat(a):
    return [float(x) for x in np.asarray(a, dtype=np.float64).ravel()]


def flat32(a):
    """float32-valued inputs written as their shortest float32 decimal (exact when read back)."""
    return [float(str(np.float32(x))) for x in np.asarray(a).ravel()]


def backward_case(name, batch, q_len, n_heads, n_kv, d, cap, causal, kv_lens=None,
                  q_offsets=None, scale=None):
    has_seq = kv_lens is not None
    kv_lens = kv_lens if has_seq else [cap] * batch
    q_offsets = q_offsets if has_seq else [0] * batch
    q = rand(batch, q_len, n_heads, d)
    k = rand(batch, cap, n_kv, d)
    v = rand(batch, cap, n_kv, d)
    d_out = rand(batch, q_len, n_heads, d)
    s_used = 1.0 / np.sqrt(d) if scale is None else float(np.float32(scale))
    dq, dk, dv = np.zeros_like(q), np.zeros_like(k), np.zeros_like(v)
    group = n_heads // n_kv
    for b in range(batch):
        n_keys = np.arange(cap)
        for h in range(n_heads):
            kvh = h // group
            qq, kk, vv, do = q[b, :, h], k[b, :, kvh], v[b, :, kvh], d_out[b, :, h]
            visible = n_keys[None, :] < kv_lens[b]
            if causal:
                pos = q_offsets[b] + np.arange(q_len)
                visible = visible & (n_keys[None, :] <= pos[:, None])
            scores = np.where(visible, s_used * qq @ kk.T, -np.inf)
            m = scores.max(axis=1, keepdims=True)
            m = np.where(np.isfinite(m), m, 0.0)
            e = np.where(visible, np.exp(scores - m), 0.0)
            z = e.sum(axis=1, keepdims=True)
            prob = np.divide(e, z, out=np.zeros_like(e), where=z > 0)  # rows with no key: 0
            dp = do @ vv.T
            ds = prob * (dp - (dp * prob).sum(axis=1, keepdims=True))
            dq[b, :, h] = s_used * ds @ kk
            dk[b, :, kvh] += s_used * ds.T @ qq
            dv[b, :, kvh] += prob.T @ do
    return {
        "kind": "attention_backward", "name": name,
        "shape": [batch, q_len, n_heads, n_kv, d, cap],
        "causal": causal, "has_seq": has_seq, "kv_lens": kv_lens, "q_offsets": q_offsets,
        "scale": scale,
        "q": flat32(q), "k": flat32(k), "v": flat32(v), "d_out": flat32(d_out),
        "dq": flat(dq), "dk": flat(dk), "dv": flat(dv),
    }


def main():
    cases = [
        # SmolLM2's head_dim and GQA ratio (3 query heads per KV head), causal.
        backward_case("causal_gqa_d64", 1, 9, 3, 1, 64, 9, True),
        # Past one 64-key tile (and 64 (query, head) pairs) of the workgroup variant.
        backward_case("causal_long_d8", 1, 67, 2, 1, 8, 67, True),
        # A batch with cached prefixes, padded keys and a sequence that sees no key.
        backward_case("seq_offsets_padding", 3, 5, 4, 2, 6, 11, True,
                      kv_lens=[11, 4, 0], q_offsets=[6, 0, 0]),
        # Cross-attention, no mask, odd sizes, a given scale.
        backward_case("cross_scaled", 2, 3, 2, 2, 7, 17, False, scale=0.45),
    ]
    fixture = {
        "made_by": {
            "script": "scripts/reference/grad_attention_fixtures.py",
            "command": "python3 scripts/reference/grad_attention_fixtures.py",
            "numpy": np.__version__,
            "python": platform.python_version(),
            "seed": SEED,
            "precision": "float64 from float32-rounded inputs",
        },
        "cases": cases,
    }
    # One line per case keeps the file small and its diffs per case.
    made_by = json.dumps(fixture["made_by"], indent=1)
    lines = ",\n".join(json.dumps(c) for c in cases)
    OUT.write_text(f'{{"made_by": {made_by},\n"cases": [\n{lines}\n]}}\n')
    print(f"wrote {OUT}")


if __name__ == "__main__":
    main()
