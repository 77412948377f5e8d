#!/usr/bin/env python3
"""Float64 numpy analytic gradients for the GCN and mean-pool backward kernels of navagent-gpu.

Writes tests/fixtures/grad_gcn.json. Independent of the Rust code: the backward is derived here
by hand from the forward definitions (docs of src/gpu/kernels/gcn.rs and pool.rs):
  propagate   Y = relu(C H + b),               C = D^-1/2 Â D^-1/2, Â = A (+ I), D = rowsum(Â)
  gcn_layer   Y = relu(C H W + b)
  first_layer Y = relu(X W1 + b + Â X W2)      (Â unnormalized)
  mean_pool   y[b] = sum_r m_br x[b, r] / sum_r m_br (zeros when sum_r m_br == 0)
with dZ = dY * (Z > 0): dH = Cᵀ dZ (Cᵀ ≠ C: the graphs here are directed), dW = (C H)ᵀ dZ,
db = sum_nodes dZ, and so on. Node degrees <= 0 give D^-1/2 = 0. Inputs are drawn in float64
and rounded to float32 (what the device holds); the gradients are computed in float64.

    pip install numpy
    python3 scripts/reference/grad_gcn_fixtures.py   # from the repository root
"""
import json
import os
import sys

import numpy as np

OUT = os.path.join(os.path.dirname(__file__), "..", "..", "tests", "fixtures", "grad_gcn.json")
rng = np.random.default_rng(20240917)


def rand(*shape):
    return rng.uniform(-1.0, 1.0, size=shape).astype(np.float32).astype(np.float64)


def flat(a):
    return [float(x) for x in np.asarray(a, dtype=np.float64).ravel()]


def directed_graph(n):
    """Weighted directed adjacency, no symmetry; the last node is isolated when n > 2."""
    a = np.where(rng.uniform(size=(n, n)) < 0.35, rng.uniform(0.25, 2.0, size=(n, n)), 0.0)
    a = a.astype(np.float32).astype(np.float64)
    if n > 2:
        a[-1, :] = 0.0
        a[:, -1] = 0.0
    return a


def normalized(a, loops):
    ahat = a + np.eye(len(a)) * loops
    deg = ahat.sum(axis=1)
    dinv = np.where(deg > 0, 1.0 / np.sqrt(np.where(deg > 0, deg, 1.0)), 0.0)
    return dinv[:, None] * ahat * dinv[None, :]


def graph_case(kind, name, n, f_in, f_out, loops):
    a = directed_graph(n)
    # Every kind names its input x, its (first) weight w1 and the gradients d_<name>.
    case = {"kind": kind, "name": name, "n": n, "f_in": f_in, "f_out": f_out,
            "self_loops": loops, "adjacency": flat(a)}
    if kind == "propagate":
        c = normalized(a, loops)
        h, b = rand(n, f_in), rand(f_in)
        z = c @ h + b
        dy = rand(*z.shape)
        dz = dy * (z > 0)
        case.update(x=flat(h), bias=flat(b), dy=flat(dy),
                    d_x=flat(c.T @ dz), d_bias=flat(dz.sum(axis=0)))
    elif kind == "gcn_layer":
        c = normalized(a, loops)
        h, w, b = rand(n, f_in), rand(f_in, f_out), rand(f_out)
        z = c @ h @ w + b
        dy = rand(*z.shape)
        dz = dy * (z > 0)
        case.update(x=flat(h), w1=flat(w), bias=flat(b), dy=flat(dy),
                    d_x=flat(c.T @ dz @ w.T), d_w1=flat((c @ h).T @ dz),
                    d_bias=flat(dz.sum(axis=0)))
    else:  # first_layer
        ahat = a + np.eye(n) * loops
        x, w1, w2, b = rand(n, f_in), rand(f_in, f_out), rand(f_in, f_out), rand(f_out)
        z = x @ w1 + b + ahat @ (x @ w2)
        dy = rand(*z.shape)
        dz = dy * (z > 0)
        m = ahat.T @ dz
        case.update(x=flat(x), w1=flat(w1), w2=flat(w2), bias=flat(b), dy=flat(dy),
                    d_x=flat(dz @ w1.T + m @ w2.T), d_w1=flat(x.T @ dz), d_w2=flat(x.T @ m),
                    d_bias=flat(dz.sum(axis=0)))
    return case


def mean_pool_case(name, batch, rows, d, masked):
    dy = rand(batch, d)
    if masked:
        # f32 row weights, about half zero; the last batch entry keeps no row.
        m = np.where(rng.uniform(size=(batch, rows)) < 0.5, 0.0, rand(batch, rows) + 1.25)
        m[-1, :] = 0.0
        m = m.astype(np.float32).astype(np.float64)
    else:
        m = np.ones((batch, rows))
    s = m.sum(axis=1, keepdims=True)
    dx = np.where(s[:, :, None] > 0, m[:, :, None] / np.where(s > 0, s, 1.0)[:, :, None], 0.0)
    dx = dx * dy[:, None, :]
    case = {"kind": "mean_pool", "name": name, "shape": [batch, rows, d], "dy": flat(dy),
            "d_x": flat(dx)}
    if masked:
        case["mask"] = flat(m)
    return case


cases = [
    graph_case("propagate", "propagate_directed_5x9_self_loops", 5, 9, 9, True),
    graph_case("propagate", "propagate_directed_7x6", 7, 6, 6, False),
    graph_case("gcn_layer", "gcn_layer_directed_6x9_to_5_self_loops", 6, 9, 5, True),
    graph_case("gcn_layer", "gcn_layer_directed_5x3_to_7", 5, 3, 7, False),
    graph_case("first_layer", "first_layer_directed_6x9_to_8", 6, 9, 8, False),
    graph_case("first_layer", "first_layer_directed_4x5_to_3_self_loops", 4, 5, 3, True),
    mean_pool_case("mean_pool_3x5x7_f32_mask", 3, 5, 7, True),
    mean_pool_case("mean_pool_2x4x6_no_mask", 2, 4, 6, False),
]

with open(OUT, "w") as f:
    json.dump({
        "made_by": "scripts/reference/grad_gcn_fixtures.py, run as "
                   "`python3 scripts/reference/grad_gcn_fixtures.py` with numpy "
                   f"{np.__version__} (Python {sys.version.split()[0]}), float64 analytic gradients",
        "cases": cases,
    }, f, indent=1)
print(f"wrote {len(cases)} cases to {os.path.normpath(OUT)}")
