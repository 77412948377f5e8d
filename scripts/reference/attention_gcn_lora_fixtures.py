#!/usr/bin/env python3
"""Float64 numpy references for the attention, GCN and LoRA kernels of navagent-gpu.

Writes tests/fixtures/attention_gcn_lora.json (inputs and expected outputs). Independent of
the Rust code: the math is written here from the definitions (softmax attention with a
grouped-query head map and causal / key-length masks; Kipf & Welling's D^-1/2 (A + I) D^-1/2
H W; the NavAgent first layer sigma(W1 x_i + sum_j A_ij W2 x_j); PEFT LoRA
y = x W^T + b + (alpha / r) x A^T B^T).

Inputs are drawn in float64, rounded to float32 (what the device holds) and the references
computed in float64 from those rounded values.

    python3 scripts/reference/attention_gcn_lora_fixtures.py   # from the repository root
"""
import json
import os
import sys

import numpy as np

OUT = os.path.join(os.path.dirname(__file__), "..", "..", "tests", "fixtures",
                   "attention_gcn_lora.json")
rng = np.random.default_rng(20240611)


def rand(*shape):
    return rng.uniform(-1.0, 1.0, size=shape).astype(np.float32).astype(np.float64)


def flat(a):
    return [float(x) for x in np.asarray(a, dtype=np.float64).ravel()]


def attention_case(name, batch, q_len, n_heads, n_kv, d, cap, kv_lens, q_offsets, causal):
    q = rand(batch, q_len, n_heads, d)
    k = rand(batch, cap, n_kv, d)
    v = rand(batch, cap, n_kv, d)
    out = np.zeros_like(q)
    group = n_heads // n_kv
    scale = 1.0 / np.sqrt(d)
    for b in range(batch):
        for i in range(q_len):
            n = min(kv_lens[b], q_offsets[b] + i + 1) if causal else kv_lens[b]
            for h in range(n_heads):
                if n == 0:
                    continue
                kk = k[b, :n, h // group, :]
                vv = v[b, :n, h // group, :]
                s = kk @ q[b, i, h] * scale
                w = np.exp(s - s.max())
                out[b, i, h] = (w / w.sum()) @ vv
    return {
        "name": name, "causal": causal,
        "q_shape": list(q.shape), "kv_shape": list(k.shape),
        "kv_lens": kv_lens, "q_offsets": q_offsets,
        "q": flat(q), "k": flat(k), "v": flat(v), "out": flat(out),
    }


def relu(x):
    return np.maximum(x, 0.0)


def gcn_case():
    n, f_in, f_out = 6, 3, 4
    # An undirected weighted graph with one isolated node (5) and no self-loops.
    a = np.zeros((n, n))
    for i, j, w in [(0, 1, 1.0), (1, 2, 0.5), (2, 3, 2.0), (0, 3, 1.0), (3, 4, 1.5)]:
        a[i, j] = a[j, i] = w
    h = rand(n, f_in)
    w = rand(f_in, f_out)
    w1 = rand(f_in, f_out)
    w2 = rand(f_in, f_out)
    bias = rand(f_out)
    a_hat = a + np.eye(n)
    deg = a_hat.sum(axis=1)
    dinv = np.where(deg > 0, 1.0 / np.sqrt(np.where(deg > 0, deg, 1.0)), 0.0)
    norm = dinv[:, None] * a_hat * dinv[None, :]
    gcn_out = relu(norm @ h @ w + bias)
    # Without self-loops node 5 has degree 0 and its row is zero.
    deg0 = a.sum(axis=1)
    dinv0 = np.where(deg0 > 0, 1.0 / np.sqrt(np.where(deg0 > 0, deg0, 1.0)), 0.0)
    propagate_no_loops = dinv0[:, None] * a * dinv0[None, :] @ h
    first = relu(h @ w1 + bias + a @ (h @ w2))
    rows, cols = np.nonzero(a)
    row_ptr = [0]
    for i in range(n):
        row_ptr.append(row_ptr[-1] + int((rows == i).sum()))
    return {
        "n": n, "f_in": f_in, "f_out": f_out,
        "adjacency": flat(a), "row_ptr": row_ptr, "col_idx": [int(c) for c in cols],
        "values": flat(a[rows, cols]),
        "h": flat(h), "w": flat(w), "w1": flat(w1), "w2": flat(w2), "bias": flat(bias),
        "gcn_layer_self_loops_relu": flat(gcn_out),
        "propagate_no_self_loops": flat(propagate_no_loops),
        "first_layer_relu": flat(first),
    }


def lora_case():
    rows, d_in, d_out, r, alpha = 3, 6, 5, 2, 4.0
    x = rand(rows, d_in)
    w = rand(d_out, d_in)          # torch Linear weight [out, in]
    bias = rand(d_out)
    lora_a = rand(r, d_in)         # PEFT lora_A.weight [r, in]
    lora_b = rand(d_out, r)        # PEFT lora_B.weight [out, r]
    scale = alpha / r
    y = x @ w.T + bias + scale * (x @ lora_a.T) @ lora_b.T
    merged = w + scale * lora_b @ lora_a  # still [out, in]
    return {
        "rows": rows, "in": d_in, "out": d_out, "r": r, "alpha": alpha,
        "x": flat(x), "w_out_in": flat(w), "bias": flat(bias),
        "lora_a_r_in": flat(lora_a), "lora_b_out_r": flat(lora_b),
        "y": flat(y), "merged_w_out_in": flat(merged),
    }


def main():
    fixture = {
        "made_by": "scripts/reference/attention_gcn_lora_fixtures.py, run as "
                   "`python3 scripts/reference/attention_gcn_lora_fixtures.py` with numpy "
                   f"{np.__version__} (Python {sys.version.split()[0]}), float64",
        "attention": [
            attention_case("gqa_causal_batch", 2, 3, 4, 2, 6, 6, [5, 3], [2, 0], True),
            attention_case("cross_padded", 2, 2, 2, 2, 4, 9, [9, 4], [0, 0], False),
        ],
        "gcn": gcn_case(),
        "lora": lora_case(),
    }
    with open(OUT, "w") as f:
        json.dump(fixture, f, indent=1)
        f.write("\n")
    print(f"wrote {os.path.normpath(OUT)}")


if __name__ == "__main__":
    main()
