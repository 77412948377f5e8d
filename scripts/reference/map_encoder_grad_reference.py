#!/usr/bin/env python3
"""Float64 numpy reference for training NavAgent's topology-map encoder in navagent-gpu.

Writes tests/fixtures/map_encoder_grad.json: a small encoder config, seeded weights, three maps
(one with image regions, two attending to the learned no-image token), the prefix embeddings
of the forward and the gradient of
    L = sum(w_prefix * prefix) + lambda * Loss_T
with respect to every weight, by central finite differences of the forward below (float64,
step 1e-6). Independent of the Rust code; the forward follows the docs of
src/model/topo_encoder/mod.rs and src/gpu/kernels/map_decoder.rs:
  h1 = relu(X W_self + b1 + A X W_neighbour)                 (A: built links, unnormalized)
  h2 = relu(D^-1/2 (A + I) D^-1/2 h1 W + b2)                  (D: row sums of A + I)
  P_b = mean of map b's rows of h2;  q = P Wq
  keys/values: the map's regions times Wk / Wv, or the no-image token's when it has none
  m = q + softmax(q K^T / sqrt(attn_dim)) V
  prefix = gelu_erf(m W1 + c1) W2 + c2,  viewed [maps, prefix_tokens, llm_hidden]
  Loss_T = 1/B sum_b 1/(n_b (n_b - 1)) sum_{i != j} (sigmoid(z_i . z_j / sqrt(d)) - C_ij)^2,
  z = h2, C the map's complete adjacency.
Inputs are drawn in float64 and rounded to float32 (what the device holds).

    pip install numpy
    python3 scripts/reference/map_encoder_grad_reference.py   # from the repository root
"""
import json
import math
import os

import numpy as np

OUT = os.path.join(os.path.dirname(__file__), "..", "..", "tests", "fixtures",
                   "map_encoder_grad.json")
rng = np.random.default_rng(20261217)
CONFIG = dict(node_features=9, hidden=8, image_dim=6, attn_dim=4, projector_hidden=8,
              prefix_tokens=2, llm_hidden=6)
LAMBDA = 0.5
STEP = 1e-6


def f32(a):
    return np.asarray(a, dtype=np.float64).astype(np.float32).astype(np.float64)


def shapes(c):
    return {
        "gcn1.w_self": (c["node_features"], c["hidden"]),
        "gcn1.w_neighbour": (c["node_features"], c["hidden"]),
        "gcn1.bias": (c["hidden"],),
        "gcn2.weight": (c["hidden"], c["hidden"]),
        "gcn2.bias": (c["hidden"],),
        "xattn.w_q": (c["hidden"], c["attn_dim"]),
        "xattn.w_k": (c["image_dim"], c["attn_dim"]),
        "xattn.w_v": (c["image_dim"], c["attn_dim"]),
        "xattn.no_image_token": (c["image_dim"],),
        "proj.fc1.weight": (c["attn_dim"], c["projector_hidden"]),
        "proj.fc1.bias": (c["projector_hidden"],),
        "proj.fc2.weight": (c["projector_hidden"], c["prefix_tokens"] * c["llm_hidden"]),
        "proj.fc2.bias": (c["prefix_tokens"] * c["llm_hidden"],),
    }


def edges_to_dense(n, edges):
    a = np.zeros((n, n))
    for i, j in edges:
        a[i, j] = a[j, i] = 1.0
    return a


def csr(a):
    row_ptr, col = [0], []
    for i in range(a.shape[0]):
        col += [int(j) for j in np.nonzero(a[i])[0]]
        row_ptr.append(len(col))
    return row_ptr, col


# Built links (what the agent saw) and complete links (the street graph among the nodes).
MAPS = [
    dict(n=4, built=[(0, 1), (1, 2), (1, 3)], complete=[(0, 1), (1, 2), (1, 3), (2, 3)],
         regions=0),
    dict(n=3, built=[(0, 1), (0, 2)], complete=[(0, 1), (0, 2)], regions=2),
    dict(n=5, built=[(0, 1), (1, 2), (2, 3)], complete=[(0, 1), (1, 2), (2, 3), (3, 4), (0, 4)],
         regions=0),
]


def gelu(x):
    return 0.5 * x * (1.0 + np.vectorize(math.erf)(x / math.sqrt(2.0)))


def forward(w, maps, c, keep=None):
    prefixes, loss_t = [], 0.0
    for m in maps:
        a, x = m["a"], m["x"]
        pre1 = x @ w["gcn1.w_self"] + w["gcn1.bias"] + a @ x @ w["gcn1.w_neighbour"]
        h1 = np.maximum(pre1, 0.0)
        ah = a + np.eye(a.shape[0])
        dinv = 1.0 / np.sqrt(ah.sum(axis=1))
        pre2 = (dinv[:, None] * ah * dinv[None, :]) @ h1 @ w["gcn2.weight"] + w["gcn2.bias"]
        h2 = np.maximum(pre2, 0.0)
        if keep is not None:
            keep.append(np.concatenate([pre1.ravel(), pre2.ravel()]))
        q = h2.mean(axis=0) @ w["xattn.w_q"]
        kv_in = m["regions"] if m["regions"] is not None else w["xattn.no_image_token"][None, :]
        k, v = kv_in @ w["xattn.w_k"], kv_in @ w["xattn.w_v"]
        s = k @ q / math.sqrt(c["attn_dim"])
        p = np.exp(s - s.max())
        p /= p.sum()
        mm = q + p @ v
        hidden = gelu(mm @ w["proj.fc1.weight"] + w["proj.fc1.bias"])
        prefixes.append(hidden @ w["proj.fc2.weight"] + w["proj.fc2.bias"])
        n = h2.shape[0]
        logits = h2 @ h2.T / math.sqrt(c["hidden"])
        err = (1.0 / (1.0 + np.exp(-logits)) - m["c"]) ** 2
        np.fill_diagonal(err, 0.0)
        loss_t += err.sum() / (n * (n - 1))
    return np.stack(prefixes), loss_t / len(maps)


def main():
    c = CONFIG
    w = {k: f32(rng.normal(0.0, 0.6, size=s)) for k, s in shapes(c).items()}
    maps = []
    for spec in MAPS:
        n = spec["n"]
        regions = f32(rng.uniform(-1, 1, size=(spec["regions"], c["image_dim"]))) \
            if spec["regions"] else None
        maps.append(dict(n=n, a=edges_to_dense(n, spec["built"]),
                         c=edges_to_dense(n, spec["complete"]),
                         x=f32(rng.uniform(-1, 1, size=(n, c["node_features"]))),
                         regions=regions))
    keep = []
    prefix, loss_t = forward(w, maps, c, keep)
    # Finite differences across a ReLU kink would be meaningless: the draw must keep clear.
    assert min(abs(v).min() for v in keep) > 1e-3, "a pre-activation sits on the ReLU kink"
    w_prefix = f32(rng.uniform(-1, 1, size=prefix.shape))

    def total(wt):
        p, lt = forward(wt, maps, c)
        return float((w_prefix * p).sum() + LAMBDA * lt)

    grads = {}
    for name, value in w.items():
        g = np.zeros(value.size)
        for i in range(value.size):
            probe = {k: v.copy() for k, v in w.items()}
            probe[name].ravel()[i] += STEP
            up = total(probe)
            probe[name].ravel()[i] -= 2 * STEP
            down = total(probe)
            g[i] = (up - down) / (2 * STEP)
        grads[name] = [float(v) for v in g]

    out = dict(
        made_by="scripts/reference/map_encoder_grad_reference.py, numpy " + np.__version__,
        config=c,
        map_loss_weight=LAMBDA,
        weights={k: [float(v) for v in a.ravel()] for k, a in w.items()},
        maps=[dict(features=[float(v) for v in m["x"].ravel()],
                   row_ptr=csr(m["a"])[0], col=csr(m["a"])[1],
                   complete_row_ptr=csr(m["c"])[0], complete_col=csr(m["c"])[1],
                   regions=None if m["regions"] is None else [float(v) for v in m["regions"].ravel()])
              for m in maps],
        w_prefix=[float(v) for v in w_prefix.ravel()],
        prefix=[float(v) for v in prefix.ravel()],
        map_loss=float(LAMBDA * loss_t),
        grads=grads,
    )
    with open(OUT, "w") as f:
        json.dump(out, f, indent=1)
    print(f"wrote {OUT}: loss_T {loss_t:.6f}")


if __name__ == "__main__":
    main()
