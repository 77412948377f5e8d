#!/usr/bin/env python3
"""numpy reference for the dropout kernel (shaders/dropout.wgsl): the mask hash (Chris
Wellons' lowbias32, written here from its published constants in uint32 arithmetic), the key
derivation from a 64-bit seed, and inverted dropout y = x * mask / (1 - p) in float32.

Writes tests/fixtures/dropout.json. Run from the repository root:

    python3 scripts/reference/dropout_fixtures.py
"""
import json
from pathlib import Path

import numpy as np

OUT = Path(__file__).resolve().parents[2] / "tests" / "fixtures" / "dropout.json"
rng = np.random.default_rng(20261217)
M32 = 0xFFFFFFFF


def mix32(v):
    """lowbias32 over a uint64 array holding uint32 values."""
    h = np.asarray(v, dtype=np.uint64) & M32
    h ^= h >> 16
    h = (h * 0x7FEB352D) & M32
    h ^= h >> 15
    h = (h * 0x846CA68B) & M32
    h ^= h >> 16
    return h


def key_of(seed):
    lo, hi = seed & M32, seed >> 32
    return int(mix32(int(mix32(lo)) ^ hi))


def case(name, seed, p, n, accumulate):
    key = key_of(seed)
    threshold = min(int(np.floor(np.float64(np.float32(p)) * 2.0**32)), M32)
    kept = mix32(np.uint64(key) ^ np.arange(n, dtype=np.uint64)) >= threshold
    p32 = np.float32(p)
    scale = np.float32(1.0) / (np.float32(1.0) - p32)
    x = rng.standard_normal(n).astype(np.float32)
    y = np.where(kept, x * scale, np.float32(0.0)).astype(np.float32)
    c = {
        "kind": "dropout",
        "name": name,
        "seed": str(seed),
        "key": key,
        "p": float(p32),
        "n": n,
        "x": [float(v) for v in x],
        "kept": [int(k) for k in kept],
    }
    if accumulate:
        y0 = rng.standard_normal(n).astype(np.float32)
        c["into"] = [float(v) for v in y0]
        y = (y0 + y).astype(np.float32)
    c["y"] = [float(v) for v in y]
    return c


cases = [
    case("p0.1_vec4", 7, 0.1, 1024, False),
    case("p0.5_odd", 2**40 + 3, 0.5, 333, False),
    case("p0.05_accumulate", 123456789, 0.05, 640, True),
    case("p0.3_accumulate_odd", 2**63 + 11, 0.3, 77, True),
]
OUT.write_text(json.dumps({"made_by": "scripts/reference/dropout_fixtures.py", "cases": cases}) + "\n")
print(f"wrote {OUT} ({len(cases)} cases)")
