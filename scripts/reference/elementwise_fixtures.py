#!/usr/bin/env python3
"""Independent float64 numpy references for the norm, rope, softmax, activation, SwiGLU and
pool kernels. Shares no code with the Rust side: the formulas here are written from the papers
and the PyTorch / Hugging Face definitions, not from the shaders.

Writes tests/fixtures/norm_rope_softmax.json. Inputs are rounded to float32 (what the device
sees) before the float64 reference runs. Run from the repository root:

    python3 scripts/reference/elementwise_fixtures.py
"""
import json
import math
import platform
from pathlib import Path

import numpy as np

OUT = Path(__file__).resolve().parents[2] / "tests" / "fixtures" / "norm_rope_softmax.json"
rng = np.random.default_rng(20240611)


def f32(a):
    """float32-representable float64 array."""
    return np.asarray(a, dtype=np.float32).astype(np.float64)


def uniform(shape, lo=-1.0, hi=1.0):
    return f32(rng.uniform(lo, hi, size=shape))


def flat(a):
    return [float(v) for v in np.asarray(a, dtype=np.float64).ravel()]


def rmsnorm(x, w, eps):
    return x / np.sqrt(np.mean(x * x, axis=-1, keepdims=True) + eps) * w


def layernorm(x, w, b, eps):
    mu = np.mean(x, axis=-1, keepdims=True)
    var = np.mean((x - mu) ** 2, axis=-1, keepdims=True)
    return (x - mu) / np.sqrt(var + eps) * w + b


def rope(x, pos, theta, rotary_dim, layout):
    """x [tokens, heads, head_dim]; HF rotate_half for 'half_split', GGUF pairs for 'interleaved'."""
    out = x.copy()
    half = rotary_dim // 2
    inv_freq = theta ** (-np.arange(0, rotary_dim, 2, dtype=np.float64) / rotary_dim)
    ang = np.asarray(pos, dtype=np.float64)[:, None] * inv_freq[None, :]  # [tokens, half]
    cos = np.cos(ang)[:, None, :]
    sin = np.sin(ang)[:, None, :]
    if layout == "interleaved":
        a = x[..., 0:rotary_dim:2]
        b = x[..., 1:rotary_dim:2]
        out[..., 0:rotary_dim:2] = a * cos - b * sin
        out[..., 1:rotary_dim:2] = b * cos + a * sin
    else:
        a = x[..., :half]
        b = x[..., half:rotary_dim]
        out[..., :half] = a * cos - b * sin
        out[..., half:rotary_dim] = b * cos + a * sin
    return out


def masked_softmax(x, scale, mask, causal_offset):
    """x [heads, q, k]; mask [q, k] with -inf entries; causal: key j > query i + offset dropped.
    A row with nothing left is all zeros."""
    logits = x * scale + mask[None, :, :]
    q, k = x.shape[1], x.shape[2]
    keep = np.isfinite(logits)
    if causal_offset is not None:
        keep &= np.arange(k)[None, None, :] <= np.arange(q)[None, :, None] + causal_offset
    out = np.zeros_like(x)
    for idx in np.ndindex(x.shape[:2]):
        row_keep = keep[idx]
        if not row_keep.any():
            continue
        l = logits[idx][row_keep]
        e = np.exp(l - l.max())
        out[idx][row_keep] = e / e.sum()
    return out


def gelu_erf(x):
    return np.array([0.5 * v * (1.0 + math.erf(v / math.sqrt(2.0))) for v in x])


def gelu_tanh(x):
    return 0.5 * x * (1.0 + np.tanh(math.sqrt(2.0 / math.pi) * (x + 0.044715 * x**3)))


def silu(x):
    return x / (1.0 + np.exp(-x))


def mean_pool(x, mask):
    m = mask.astype(np.float64)[:, :, None]
    s = m.sum(axis=1)
    return np.where(s > 0, (x * m).sum(axis=1) / np.where(s > 0, s, 1.0), 0.0)


def max_pool(x, mask):
    out = np.zeros((x.shape[0], x.shape[2]))
    for b in range(x.shape[0]):
        rows = x[b][mask[b] != 0]
        if len(rows):
            out[b] = rows.max(axis=0)
    return out


cases = []

for name, (rows, d) in {"rms_3x10": (3, 10), "rms_1x8": (1, 8)}.items():
    x, w = uniform((rows, d), -2, 2), uniform(d, 0.5, 1.5)
    eps = 1e-6
    cases.append(dict(kind="rmsnorm", name=name, shape=[rows, d], x=flat(x), weight=flat(w),
                      eps=eps, expected=flat(rmsnorm(x, w, float(np.float32(eps))))))

for name, (rows, d, offset) in {"ln_2x9_offset5": (2, 9, 5.0), "ln_4x16": (4, 16, 0.0)}.items():
    x = f32(uniform((rows, d)) + offset)
    w, b = uniform(d, 0.5, 1.5), uniform(d)
    eps = 1e-5
    cases.append(dict(kind="layernorm", name=name, shape=[rows, d], x=flat(x), weight=flat(w),
                      bias=flat(b), eps=eps,
                      expected=flat(layernorm(x, w, b, float(np.float32(eps))))))

for layout in ["interleaved", "half_split"]:
    for tokens, heads, head_dim, rot in [(3, 2, 8, 8), (2, 3, 10, 4)]:
        x = uniform((tokens, heads, head_dim))
        pos = [int(p) for p in rng.integers(0, 64, size=tokens)]
        theta = 10000.0
        cases.append(dict(kind="rope", name=f"rope_{layout}_{tokens}x{heads}x{head_dim}_rot{rot}",
                          layout=layout, shape=[tokens, heads, head_dim], positions=pos,
                          theta=theta, rotary_dim=rot, x=flat(x),
                          expected=flat(rope(x, pos, theta, rot, layout))))

for name, (heads, q, k, offset) in {"softmax_2x3x6_causal2": (2, 3, 6, 2),
                                    "softmax_1x4x5_nocausal": (1, 4, 5, None)}.items():
    x = uniform((heads, q, k), -3, 3)
    mask = uniform((q, k))
    mask[0, 1] = -np.inf
    mask[q - 1, :] = -np.inf  # a fully masked row must give zeros
    scale = 0.5
    expected = masked_softmax(x, scale, mask, offset)
    cases.append(dict(kind="softmax", name=name, shape=[heads, q, k], x=flat(x), scale=scale,
                      # JSON has no -inf: masked entries are null.
                      mask=[None if math.isinf(v) else float(v) for v in mask.ravel()],
                      mask_shape=[q, k], causal=offset is not None,
                      causal_offset=offset or 0, expected=flat(expected)))

xa = f32(np.concatenate([np.linspace(-6, 6, 13), uniform(10, -3, 3)]))
for kind, fn in [("gelu_erf", gelu_erf), ("gelu_tanh", gelu_tanh), ("silu", silu)]:
    cases.append(dict(kind=kind, name=f"{kind}_23", x=flat(xa), expected=flat(fn(xa))))

gu = uniform((3, 10), -3, 3)
gate, up = gu[:, :5], gu[:, 5:]
cases.append(dict(kind="swiglu_fused", name="swiglu_gate_then_up_3x10", shape=[3, 10],
                  gate_up=flat(gu), expected=flat(silu(gate) * up)))

x = uniform((3, 4, 5))
mask = np.array([[1, 1, 0, 1], [0, 0, 0, 0], [1, 1, 1, 1]], dtype=np.uint32)
cases.append(dict(kind="mean_pool", name="mean_3x4x5_masked", shape=[3, 4, 5], x=flat(x),
                  mask=[int(v) for v in mask.ravel()], expected=flat(mean_pool(x, mask))))
cases.append(dict(kind="max_pool", name="max_3x4x5_masked", shape=[3, 4, 5], x=flat(x),
                  mask=[int(v) for v in mask.ravel()], expected=flat(max_pool(x, mask))))

doc = dict(
    made_by=dict(
        script="scripts/reference/elementwise_fixtures.py",
        command="python3 scripts/reference/elementwise_fixtures.py",
        numpy=np.__version__,
        python=platform.python_version(),
        seed=20240611,
        note="inputs rounded to float32, references in float64; null in a softmax mask is -inf",
    ),
    cases=cases,
)
OUT.parent.mkdir(parents=True, exist_ok=True)
OUT.write_text(json.dumps(doc, indent=1) + "\n")
print(f"wrote {len(cases)} cases to {OUT}")
