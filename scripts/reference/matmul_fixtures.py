#!/usr/bin/env python3
"""Independent float64 numpy references for the matmul and gemv kernels: batched products,
B stored transposed or not, f16 B (rounded with numpy's IEEE half), bias and the activation
epilogues (GELU via math.erf, tanh-GELU, SiLU, ReLU6). Shares no code with the Rust side.

Writes tests/fixtures/matmul_gemv.json. Inputs are float32-representable. Run from the
repository root:

    python3 scripts/reference/matmul_fixtures.py
"""
import json
import math
import platform
from pathlib import Path

import numpy as np

OUT = Path(__file__).resolve().parents[2] / "tests" / "fixtures" / "matmul_gemv.json"
rng = np.random.default_rng(7311)

ACTS = {
    "none": lambda x: x,
    "silu": lambda x: x / (1.0 + np.exp(-x)),
    "gelu_erf": lambda x: 0.5 * x * (1.0 + np.vectorize(math.erf)(x / math.sqrt(2.0))),
    "gelu_tanh": lambda x: 0.5 * x * (1.0 + np.tanh(math.sqrt(2.0 / math.pi) * (x + 0.044715 * x**3))),
    "relu": lambda x: np.maximum(x, 0.0),
    "relu6": lambda x: np.clip(x, 0.0, 6.0),
}


def f32(a):
    return np.asarray(a, dtype=np.float32).astype(np.float64)


def case(name, batch, m, k, n, transpose_b, f16_b, batched_b, bias, act):
    a = f32(rng.uniform(-1, 1, size=(batch, m, k)))
    nb = batch if batched_b else 1
    b = f32(rng.uniform(-1, 1, size=(nb, k, n)))
    if f16_b:
        b = b.astype(np.float16).astype(np.float64)
    bv = f32(rng.uniform(-1, 1, size=(n,)))
    c = np.einsum("zmk,zkn->zmn", a, np.broadcast_to(b, (batch, k, n)))
    if bias:
        c = c + bv
    c = ACTS[act](c)
    b_stored = np.transpose(b, (0, 2, 1)) if transpose_b else b
    if not batched_b:
        b_stored = b_stored[0]
    return {
        "kind": "matmul",
        "name": name,
        "batch": batch, "m": m, "k": k, "n": n,
        "transpose_b": transpose_b, "f16_b": f16_b, "batched_b": batched_b,
        "bias": bias, "activation": act,
        "a": a.ravel().tolist(),
        "b": b_stored.ravel().tolist(),
        "bias_values": bv.tolist(),
        "out": c.ravel().tolist(),
    }


def main():
    cases = [
        case("tiny", 1, 1, 1, 1, False, False, False, False, "none"),
        case("gemv_bt_bias_silu", 1, 1, 37, 23, True, False, False, True, "silu"),
        case("gemv_f16_cols", 1, 1, 19, 10, False, True, False, False, "none"),
        case("odd_relu6", 1, 5, 7, 9, False, False, False, True, "relu6"),
        case("bt_gelu_erf", 1, 33, 20, 17, True, False, False, True, "gelu_erf"),
        case("f16_gelu_tanh", 2, 9, 16, 12, True, True, False, True, "gelu_tanh"),
        case("batched_b", 3, 4, 8, 6, False, False, True, False, "none"),
        case("tile_edges", 1, 65, 33, 70, False, False, False, False, "none"),
    ]
    doc = {
        "made_by": {
            "script": "scripts/reference/matmul_fixtures.py",
            "command": "python3 scripts/reference/matmul_fixtures.py",
            "numpy": np.__version__,
            "python": platform.python_version(),
            "seed": 7311,
        },
        "cases": cases,
    }
    OUT.write_text(json.dumps(doc))
    print(f"wrote {OUT} ({len(cases)} cases)")


if __name__ == "__main__":
    main()
