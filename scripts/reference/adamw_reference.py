#!/usr/bin/env python3
"""Independent float64 numpy reference for the device optimizer (AdamW with global-norm
clipping, and the sum of squares it clips by). Shares no code with the Rust side and does not
use torch: the update is written by hand from torch.optim.AdamW's documented algorithm
(amsgrad off, the single-tensor path) and torch.nn.utils.clip_grad_norm_'s formula.

Writes tests/fixtures/adamw.json. Inputs and hyper-parameters are rounded to float32 (what the
device sees) before the float64 reference runs. Run from the repository root:

    python3 scripts/reference/adamw_reference.py
"""
import json
import platform
from pathlib import Path

import numpy as np

OUT = Path(__file__).resolve().parents[2] / "tests" / "fixtures" / "adamw.json"
SEED = 20240917
rng = np.random.default_rng(SEED)


def f32(a):
    """float32-representable float64 value or array."""
    return np.asarray(a, dtype=np.float32).astype(np.float64)


def uniform(n, lo=-1.0, hi=1.0):
    return f32(rng.uniform(lo, hi, size=n))


def flat(a):
    return [float(v) for v in np.asarray(a, dtype=np.float64).ravel()]


def clip_coef(grads, max_norm):
    """clip_grad_norm_ (norm_type 2): the factor every gradient is multiplied by."""
    if max_norm is None:
        return 1.0
    total_norm = np.sqrt(sum(np.sum(g * g) for g in grads))
    return min(1.0, max_norm / (total_norm + 1e-6))


def adamw_step(params, grads, ms, vs, lr, step, beta1, beta2, eps, weight_decay, max_norm):
    """torch.optim.AdamW's step (amsgrad off, maximize off) on lists of arrays, in place."""
    c = clip_coef(grads, max_norm)
    bias_correction1 = 1.0 - beta1**step
    bias_correction2 = 1.0 - beta2**step
    for p, g, m, v in zip(params, grads, ms, vs):
        g = g * c
        p *= 1.0 - lr * weight_decay
        m[:] = beta1 * m + (1.0 - beta1) * g
        v[:] = beta2 * v + (1.0 - beta2) * g * g
        denom = np.sqrt(v) / np.sqrt(bias_correction2) + eps
        p -= (lr / bias_correction1) * m / denom


def adamw_case(name, sizes, steps, first_step, lrs, beta1, beta2, eps, weight_decay, max_norm,
               grad_scale=1.0, resume=False):
    """`steps` AdamW steps from step `first_step` on tensors of `sizes`; `resume` starts from
    non-zero moments, as after loading a checkpoint."""
    beta1, beta2, eps, weight_decay = (float(f32(x)) for x in (beta1, beta2, eps, weight_decay))
    lrs = [float(f32(x)) for x in lrs]
    assert len(lrs) == steps
    p0 = [uniform(n) for n in sizes]
    m0 = [uniform(n, -0.1, 0.1) if resume else np.zeros(n) for n in sizes]
    v0 = [f32(rng.uniform(0.0, 0.05, size=n)) if resume else np.zeros(n) for n in sizes]
    grads = [[uniform(n) * grad_scale for n in sizes] for _ in range(steps)]
    grads = [[f32(g) for g in step] for step in grads]
    p, m, v = ([a.copy() for a in xs] for xs in (p0, m0, v0))
    for s in range(steps):
        adamw_step(p, grads[s], m, v, lrs[s], first_step + s, beta1, beta2, eps, weight_decay,
                   max_norm)
    cat = np.concatenate
    return dict(
        kind="adamw",
        name=name,
        sizes=list(sizes),
        first_step=first_step,
        beta1=beta1,
        beta2=beta2,
        eps=eps,
        weight_decay=weight_decay,
        max_norm=max_norm,
        lrs=lrs,
        p0=flat(cat(p0)),
        m0=flat(cat(m0)),
        v0=flat(cat(v0)),
        grads=flat(cat([cat(step) for step in grads])),
        expected_p=flat(cat(p)),
        expected_m=flat(cat(m)),
        expected_v=flat(cat(v)),
    )


def sumsq_case(name, sizes):
    xs = [uniform(n, -3.0, 3.0) for n in sizes]
    return dict(
        kind="sum_of_squares",
        name=name,
        sizes=list(sizes),
        x=flat(np.concatenate(xs)),
        expected=[float(sum(np.sum(x * x) for x in xs))],
    )


cases = [
    # Global clipping binds (norm ~ 4 > 0.5) across two tensors, torch's default betas.
    adamw_case("clip_two_tensors", [5, 33], 3, 1, [1e-3, 2e-3, 1.5e-3],
               0.9, 0.999, 1e-8, 0.01, 0.5),
    # No clipping, strong decay, resumed at step 11 with non-zero moments; vec4 and odd sizes.
    adamw_case("resume_no_clip", [17, 64], 4, 11, [3e-2, 2e-2, 1e-2, 5e-3],
               0.8, 0.99, 1e-6, 0.1, None, resume=True),
    # Tiny gradients, where eps matters in the denominator; no decay; clipping too loose to bind.
    adamw_case("small_grads_eps", [3, 130], 2, 1, [1e-2, 1e-2],
               0.9, 0.95, 1e-5, 0.0, 10.0, grad_scale=1e-4),
    sumsq_case("sumsq_three", [1, 255, 4099]),
]

doc = dict(
    made_by=dict(
        script="scripts/reference/adamw_reference.py",
        command="python3 scripts/reference/adamw_reference.py",
        numpy=np.__version__,
        python=platform.python_version(),
        seed=SEED,
        note="inputs and hyper-parameters rounded to float32, references in float64; "
             "grads are step-major, each step the concatenation of the tensors in `sizes`; "
             "max_norm null means no clipping",
    ),
    cases=cases,
)
OUT.parent.mkdir(parents=True, exist_ok=True)
OUT.write_text(json.dumps(doc, indent=1) + "\n")
print(f"wrote {len(cases)} cases to {OUT}")
