#!/usr/bin/env python3
"""Independent float64 numpy references for the matmul backward kernels of navagent-gpu
(gpu::kernels::matmul_backward). Shares no code with the Rust side.

For a Linear layer Y = X W^T and L = sum(G * Y) (G the upstream gradient dY) the analytic
gradients are dX = G W and dW = G^T X. Cases:
  product           C = op(A) op(B) (+ C0) for every transpose combination, f32 or f16 B;
  linear_grad       X, W, G and the analytic dX, dW;
  linear_input_grad dX = G W for a frozen W in f32, f16 (numpy's IEEE half), or GGUF
                    Q8_0 / Q4_0 / Q4_1 blocks (bytes as in a .gguf file), dequantized here
                    from ggml's block definitions: Q8_0 d*q, Q4_0 d*(q - 8), Q4_1 d*q + m, with
                    byte j of a 4-bit block holding element j (low nibble) and j + 16 (high).

Inputs are float32-representable (f16 for the block scales), so the device sees exactly the
values the references use. Writes tests/fixtures/grad_matmul.json. Made with numpy 2.4.6 on
Python 3.11.7; run from the repository root:

    python3 scripts/reference/grad_matmul_fixtures.py
"""
import json
import platform
from pathlib import Path

import numpy as np

OUT = Path(__file__).resolve().parents[2] / "tests" / "fixtures" / "grad_matmul.json"
SEED = 20250301
rng = np.random.default_rng(SEED)


def f32(a):
    return np.asarray(a, dtype=np.float32).astype(np.float64)


def rand(*shape):
    return f32(rng.uniform(-1.0, 1.0, size=shape))


def flat(a):
    return [float(x) for x in np.asarray(a, dtype=np.float64).ravel()]


def product_case(name, m, k, n, ta, tb, f16_b=False, accumulate=False):
    a = rand(m, k)
    b = rand(k, n)
    if f16_b:
        b = b.astype(np.float16).astype(np.float64)
    c0 = rand(m, n) if accumulate else np.zeros((m, n))
    return {
        "kind": "product", "name": name, "m": m, "k": k, "n": n,
        "transpose_a": ta, "transpose_b": tb, "f16_b": f16_b, "accumulate": accumulate,
        "a": flat(a.T if ta else a), "b": flat(b.T if tb else b),
        "c0": flat(c0), "out": flat(c0 + a @ b),
    }


def linear_grad_case(name, rows, n_in, n_out):
    x = rand(rows, n_in)
    w = rand(n_out, n_in)
    g = rand(rows, n_out)
    return {
        "kind": "linear_grad", "name": name, "rows": rows, "in": n_in, "out": n_out,
        "x": flat(x), "w": flat(w), "dy": flat(g), "dx": flat(g @ w), "dw": flat(g.T @ x),
    }


def f16_bytes(v):
    return list(np.float16(v).tobytes())


def ggml_blocks(dtype, n_out, n_in):
    """Random GGUF blocks of an [n_out, n_in] weight: (bytes, dequantized values)."""
    data = []
    vals = np.zeros((n_out, n_in))
    for r in range(n_out):
        for j in range(n_in // 32):
            d = np.float16(rng.uniform(0.001, 0.05))
            data += f16_bytes(d)
            if dtype == "q8_0":
                q = rng.integers(-128, 128, size=32)
                data += list(q.astype(np.int8).tobytes())
                v = q * np.float64(d)
            else:
                q = rng.integers(0, 16, size=32)
                if dtype == "q4_1":
                    m = np.float16(rng.uniform(-0.2, 0.2))
                    data += f16_bytes(m)
                    v = q * np.float64(d) + np.float64(m)
                else:
                    v = (q - 8) * np.float64(d)
                data += [int(q[i] | (q[i + 16] << 4)) for i in range(16)]
            vals[r, 32 * j:32 * (j + 1)] = v
    return [int(b) for b in data], vals


def linear_input_grad_case(name, dtype, rows, n_in, n_out):
    case = {"kind": "linear_input_grad", "name": name, "dtype": dtype,
            "rows": rows, "in": n_in, "out": n_out}
    if dtype in ("f32", "f16"):
        w = rand(n_out, n_in)
        if dtype == "f16":
            w = w.astype(np.float16).astype(np.float64)
        case["w"] = flat(w)
    else:
        case["blocks"], w = ggml_blocks(dtype, n_out, n_in)
    g = rand(rows, n_out)
    case["dy"] = flat(g)
    case["dx"] = flat(g @ w)
    return case


def main():
    cases = [
        product_case("nn", 5, 37, 9, False, False),
        product_case("tn_accumulate", 65, 9, 20, True, False, accumulate=True),
        product_case("nt_f16", 7, 130, 12, False, True, f16_b=True),
        product_case("tt", 66, 3, 17, True, True),
        product_case("nn_long_k", 2, 400, 9, False, False, accumulate=True),
        linear_grad_case("linear_3x40x33", 3, 40, 33),
        linear_input_grad_case("f32_300", "f32", 3, 300, 13),
        linear_input_grad_case("f16_96", "f16", 17, 96, 5),
        linear_input_grad_case("q8_0_96", "q8_0", 3, 96, 130),
        linear_input_grad_case("q4_0_64", "q4_0", 17, 64, 70),
        linear_input_grad_case("q4_1_64", "q4_1", 1, 64, 130),
    ]
    doc = {
        "made_by": {
            "script": "scripts/reference/grad_matmul_fixtures.py",
            "command": "python3 scripts/reference/grad_matmul_fixtures.py",
            "numpy": np.__version__,
            "python": platform.python_version(),
            "seed": SEED,
            "precision": "float64",
        },
        "cases": cases,
    }
    OUT.write_text(json.dumps(doc))
    print(f"wrote {OUT} ({len(cases)} cases)")


if __name__ == "__main__":
    main()
