#!/usr/bin/env python3
"""Independent float64 numpy references for the pointwise backward kernels and the losses:
RMSNorm's dx (weight frozen), RoPE's dx, SwiGLU's (d_gate, d_up), softmax cross-entropy's loss
and d_logits, and the squared-error map loss 0.5 * ||a - b||^2 with d_a. Shares no code with
the Rust side: the gradients are derived by hand from the forward definitions (RoPE's as the
transpose of an explicitly built 2x2 rotation per pair), not from the shaders.

Writes tests/fixtures/grad_pointwise.json. Inputs are rounded to float32 (what the device sees)
before the float64 reference runs. Made with numpy 2.4.6 on Python 3.11.7 (both recorded in the
file). Run from the repository root:

    pip install numpy
    python3 scripts/reference/grad_pointwise_fixtures.py
"""
import json
import platform
from pathlib import Path

import numpy as np

OUT = Path(__file__).resolve().parents[2] / "tests" / "fixtures" / "grad_pointwise.json"
SEED = 20250301
rng = np.random.default_rng(SEED)


def f32(a):
    """float32-representable float64 array."""
    return np.asarray(a, dtype=np.float32).astype(np.float64)


def uniform(shape, lo=-1.0, hi=1.0):
    return f32(rng.uniform(lo, hi, size=shape))


def flat(a):
    return [float(v) for v in np.asarray(a, dtype=np.float64).ravel()]


def rms_norm_dx(x, w, dy, eps):
    """y = x * r * w with r = (mean(x^2) + eps)^-1/2. dy/dx_j = r w_j dy_j + x_j dr/dx . (w dy x),
    dr/dx_j = -r^3 x_j / d, so dx = r * g - x * r^3 * mean(g * x) with g = w * dy."""
    r = 1.0 / np.sqrt(np.mean(x * x, axis=-1, keepdims=True) + eps)
    g = w * dy
    return r * g - x * r**3 * np.mean(g * x, axis=-1, keepdims=True)


def rope_dx(dy, pos, theta, rotary_dim, layout):
    """dy [tokens, heads, head_dim] -> R^T dy, with R built per (token, pair) as a 2x2 matrix."""
    dx = dy.copy()
    half = rotary_dim // 2
    for t, p in enumerate(pos):
        for i in range(half):
            ang = p * theta ** (-2.0 * i / rotary_dim)
            rot = np.array([[np.cos(ang), -np.sin(ang)], [np.sin(ang), np.cos(ang)]])
            a, b = (2 * i, 2 * i + 1) if layout == "interleaved" else (i, i + half)
            pair = np.stack([dy[t, :, a], dy[t, :, b]])  # [2, heads]
            back = rot.T @ pair
            dx[t, :, a], dx[t, :, b] = back[0], back[1]
    return dx


def swiglu_grads(gate, up, dy):
    """y = gate * sigmoid(gate) * up; silu'(g) = s + g s (1 - s)."""
    s = 0.5 * (1.0 + np.tanh(0.5 * gate))  # sigmoid without overflow at |gate| = 100
    return dy * up * (s + gate * s * (1.0 - s)), dy * gate * s


def cross_entropy(logits, targets, weight):
    m = logits.max(axis=-1, keepdims=True)
    e = np.exp(logits - m)
    lse = m[:, 0] + np.log(e.sum(axis=-1))
    rows = np.arange(len(targets))
    loss = weight * (lse - logits[rows, targets])
    onehot = np.zeros_like(logits)
    onehot[rows, targets] = 1.0
    d = weight[:, None] * (e / e.sum(axis=-1, keepdims=True) - onehot)
    return loss, d


cases = []

for name, (rows, d) in {"rms_bwd_3x10": (3, 10), "rms_bwd_2x33": (2, 33)}.items():
    x, w, dy = uniform((rows, d), -2, 2), uniform(d, 0.5, 1.5), uniform((rows, d))
    eps = 1e-5
    cases.append(dict(kind="rms_norm_backward", name=name, shape=[rows, d], x=flat(x),
                      weight=flat(w), dy=flat(dy), eps=eps,
                      dx=flat(rms_norm_dx(x, w, dy, float(np.float32(eps))))))

for layout in ["interleaved", "half_split"]:
    for tokens, heads, head_dim, rot in [(3, 2, 8, 8), (2, 3, 10, 4)]:
        dy = uniform((tokens, heads, head_dim))
        pos = [int(p) for p in rng.integers(0, 64, size=tokens)]
        theta = 10000.0
        cases.append(dict(kind="rope_backward",
                          name=f"rope_bwd_{layout}_{tokens}x{heads}x{head_dim}_rot{rot}",
                          layout=layout, shape=[tokens, heads, head_dim], positions=pos,
                          theta=theta, rotary_dim=rot, dy=flat(dy),
                          dx=flat(rope_dx(dy, pos, theta, rot, layout))))

gate = uniform((3, 10), -6, 6)
gate[0, :4] = [-100.0, 100.0, -30.0, 30.0]  # overflowing exp, saturated sigmoid
up, dy = uniform((3, 10), -2, 2), uniform((3, 10))
d_gate, d_up = swiglu_grads(gate, up, dy)
cases.append(dict(kind="swiglu_backward", name="swiglu_bwd_3x10_large_gates", shape=[3, 10],
                  gate=flat(gate), up=flat(up), dy=flat(dy), d_gate=flat(d_gate), d_up=flat(d_up)))

for name, (rows, vocab, offset, weights) in {
        "ce_3x11": (3, 11, 0.0, [1.0, 0.0, 0.5]),
        "ce_2x300_offset80": (2, 300, 80.0, [0.5, 1.0])}.items():
    logits = f32(uniform((rows, vocab), -3, 3) + offset)
    targets = rng.integers(0, vocab, size=rows)
    weight = f32(weights)
    loss, d = cross_entropy(logits, targets, weight)
    cases.append(dict(kind="cross_entropy", name=name, shape=[rows, vocab], logits=flat(logits),
                      targets=[int(t) for t in targets], row_weight=flat(weight),
                      loss=flat(loss), d_logits=flat(d)))

for n in [37, 300]:
    a, b = uniform(n), uniform(n)
    cases.append(dict(kind="squared_error", name=f"se_{n}", a=flat(a), b=flat(b),
                      loss=[float(0.5 * np.sum((a - b) ** 2))], d_a=flat(a - b)))

doc = dict(
    made_by=dict(
        script="scripts/reference/grad_pointwise_fixtures.py",
        command="python3 scripts/reference/grad_pointwise_fixtures.py",
        numpy=np.__version__,
        python=platform.python_version(),
        seed=SEED,
        note="inputs rounded to float32, analytic gradients in float64",
    ),
    cases=cases,
)
OUT.parent.mkdir(parents=True, exist_ok=True)
OUT.write_text(json.dumps(doc, indent=1) + "\n")
print(f"wrote {len(cases)} cases to {OUT}")
