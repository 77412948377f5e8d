//! RoPE against an f64 CPU reference (exact angles) on seeded inputs: both layouts, partial
//! rotary_dim, per-token positions (batched sequences at different offsets); plus the numpy
//! fixtures.
mod common;

use common::*;
use navagent_gpu::gpu::kernels::rope::{rope, RopeLayout, RopeOptions};
use navagent_gpu::gpu::{Tensor, Variant};

/// Positions < 64: the f32 angle pos·inv_freq (as HF and llama.cpp form it) is off by
/// ~pos·1e-7 rad, so sin/cos and the rotation stay near 1e-6 relative.
const TOL_F32_SHORT: f64 = 1e-5;
/// Positions < 4096: that phase error grows to ~4e-4 rad on the fastest pair; averaged over a
/// head it stays below 1e-4 (seen ~3e-5).
const TOL_F32_LONG: f64 = 2e-4;

fn reference(
    x: &[f32],
    pos: &[u32],
    heads: usize,
    head_dim: usize,
    rot: usize,
    layout: RopeLayout,
    theta: f64,
) -> Vec<f64> {
    let mut out = to_f64(x);
    let half = rot / 2;
    for (t, &p) in pos.iter().enumerate() {
        for h in 0..heads {
            let base = (t * heads + h) * head_dim;
            for i in 0..half {
                let angle = p as f64 * theta.powf(-((2 * i) as f64) / rot as f64);
                let (s, c) = angle.sin_cos();
                let (a, b) = match layout {
                    RopeLayout::Interleaved => (base + 2 * i, base + 2 * i + 1),
                    RopeLayout::HalfSplit => (base + i, base + i + half),
                };
                let (xa, xb) = (x[a] as f64, x[b] as f64);
                out[a] = xa * c - xb * s;
                out[b] = xb * c + xa * s;
            }
        }
    }
    out
}

struct Case {
    tokens: usize,
    heads: usize,
    head_dim: usize,
    rotary_dim: Option<usize>,
    max_pos: u32,
}

const CASES: &[Case] = &[
    Case {
        tokens: 1,
        heads: 1,
        head_dim: 2,
        rotary_dim: None,
        max_pos: 1,
    },
    Case {
        tokens: 3,
        heads: 2,
        head_dim: 8,
        rotary_dim: None,
        max_pos: 64,
    },
    Case {
        tokens: 7,
        heads: 5,
        head_dim: 10,
        rotary_dim: Some(4),
        max_pos: 64,
    },
    Case {
        tokens: 5,
        heads: 3,
        head_dim: 18,
        rotary_dim: Some(18),
        max_pos: 64,
    },
    Case {
        tokens: 9,
        heads: 4,
        head_dim: 64,
        rotary_dim: None,
        max_pos: 4096,
    },
    Case {
        tokens: 33,
        heads: 3,
        head_dim: 128,
        rotary_dim: Some(64),
        max_pos: 4096,
    },
    Case {
        tokens: 2,
        heads: 1,
        head_dim: 6,
        rotary_dim: Some(0),
        max_pos: 64,
    },
];

fn run(variant: impl Into<Setup>, c: &Case, layout: RopeLayout, pos: &[u32], seed: u64) {
    let variant: Setup = variant.into();
    let gpu = gpu_with(variant);
    let x = random(seed, c.tokens * c.heads * c.head_dim);
    let theta = 10000.0;
    let rot = c.rotary_dim.unwrap_or(c.head_dim);
    let want = reference(&x, pos, c.heads, c.head_dim, rot, layout, theta as f64);
    let tx = Tensor::from_f32(&gpu, &[c.tokens, c.heads, c.head_dim], &x).unwrap();
    let tp = Tensor::from_u32(&gpu, &[c.tokens], pos).unwrap();
    let opts = RopeOptions {
        layout,
        theta,
        rotary_dim: c.rotary_dim,
    };
    let out = gpu.record(|rec| rope(rec, &tx, &tp, opts)).unwrap();
    assert_eq!(out.shape(), &[c.tokens, c.heads, c.head_dim]);
    let tol = if pos.iter().all(|&p| p < 64) {
        TOL_F32_SHORT
    } else {
        TOL_F32_LONG
    };
    let label = format!(
        "rope[{}] {:?} tokens {} heads {} head_dim {} rotary_dim {rot} positions < {}",
        variant.name(),
        layout,
        c.tokens,
        c.heads,
        c.head_dim,
        pos.iter().max().unwrap() + 1
    );
    assert_close(&label, &out.read_f32(&gpu).unwrap(), &want, tol);
}

#[test]
fn rope_matches_f64_reference_for_both_layouts() {
    // RoPE has one variant; run it on both devices so a forced variant never breaks it.
    for variant in VARIANTS {
        let mut seed = 1200;
        for c in CASES {
            for layout in [RopeLayout::Interleaved, RopeLayout::HalfSplit] {
                seed += 10;
                let pos: Vec<u32> = random(seed + 5, c.tokens)
                    .iter()
                    .map(|v| ((v + 1.0) / 2.0 * c.max_pos as f32) as u32 % c.max_pos.max(1))
                    .collect();
                run(variant, c, layout, &pos, seed);
            }
        }
    }
}

#[test]
fn rope_takes_a_position_per_token_for_batched_sequences() {
    // Two sequences in one batch: one continuing at KV offset 100, one starting at 0.
    let c = Case {
        tokens: 6,
        heads: 2,
        head_dim: 16,
        rotary_dim: None,
        max_pos: 0,
    };
    let pos = [100, 101, 102, 0, 1, 2];
    for layout in [RopeLayout::Interleaved, RopeLayout::HalfSplit] {
        run(Variant::Register, &c, layout, &pos, 1700);
    }
}

#[test]
fn rope_matches_numpy_fixtures() {
    let gpu = gpu_with(Variant::Register);
    for case in fixture_cases("norm_rope_softmax.json", "rope") {
        let shape = json_usize(&case, "shape");
        let pos: Vec<u32> = json_usize(&case, "positions")
            .iter()
            .map(|&p| p as u32)
            .collect();
        let layout = match case["layout"].as_str().unwrap() {
            "interleaved" => RopeLayout::Interleaved,
            "half_split" => RopeLayout::HalfSplit,
            other => panic!("unknown layout {other}"),
        };
        let opts = RopeOptions {
            layout,
            theta: case["theta"].as_f64().unwrap() as f32,
            rotary_dim: Some(case["rotary_dim"].as_u64().unwrap() as usize),
        };
        let tx = Tensor::from_f32(&gpu, &shape, &json_f32(&case, "x")).unwrap();
        let tp = Tensor::from_u32(&gpu, &[shape[0]], &pos).unwrap();
        let got = gpu.record(|rec| rope(rec, &tx, &tp, opts)).unwrap();
        let label = format!("rope fixture {}", case["name"]);
        assert_close(
            &label,
            &got.read_f32(&gpu).unwrap(),
            &json_f64(&case, "expected"),
            TOL_F32_SHORT,
        );
    }
}

#[test]
fn rope_rejects_bad_shapes_with_the_sizes_named() {
    let gpu = gpu_with(Variant::Register);
    let x = Tensor::from_f32(&gpu, &[3, 2, 8], &[0.0; 48]).unwrap();
    let pos = Tensor::from_u32(&gpu, &[2], &[0, 1]).unwrap();
    let msg = gpu
        .record(|rec| rope(rec, &x, &pos, RopeOptions::default()))
        .unwrap_err()
        .to_string();
    assert!(msg.contains("u32 [3]") && msg.contains("[2]"), "{msg}");
    assert!(
        msg.contains("kernels_rope.rs"),
        "error should name the caller: {msg}"
    );
    let pos = Tensor::from_u32(&gpu, &[3], &[0, 1, 2]).unwrap();
    let opts = RopeOptions {
        rotary_dim: Some(10),
        ..Default::default()
    };
    let msg = gpu
        .record(|rec| rope(rec, &x, &pos, opts))
        .unwrap_err()
        .to_string();
    assert!(msg.contains("head_dim = 8") && msg.contains("10"), "{msg}");
    let odd = Tensor::from_f32(&gpu, &[3, 1, 5], &[0.0; 15]).unwrap();
    let msg = gpu
        .record(|rec| rope(rec, &odd, &pos, RopeOptions::default()))
        .unwrap_err()
        .to_string();
    assert!(msg.contains("even") && msg.contains('5'), "{msg}");
}
