//! softmax against an f64 CPU reference on seeded inputs (scale, additive masks with -inf
//! entries and fully masked rows, causal offsets), both variants; plus the numpy fixtures.
mod common;

use common::*;
use navagent_gpu::gpu::kernels::softmax::{softmax, SoftmaxOptions};
use navagent_gpu::gpu::{Tensor, Variant};

/// exp and a sum of <= 1000 terms in f32: ~1e-6 relative; 1e-5 leaves room for exp's ulps.
const TOL_F32: f64 = 1e-5;

/// (heads, q, cols): 1s, odd sizes, non-multiples of 4 (vec4), 64 and 256 (workgroup).
const SHAPES: &[(usize, usize, usize)] = &[
    (1, 1, 1),
    (1, 1, 7),
    (2, 3, 5),
    (1, 5, 64),
    (3, 7, 33),
    (1, 2, 259),
    (2, 17, 128),
    (1, 3, 1000),
];

struct Mask<'a> {
    values: &'a [f32],
    rows: usize,
    group: usize,
}

/// The documented rule, written out: logit = scale*x + mask[(i / group) % rows]; causal drops
/// j > (i % q) + offset; logits <= -1e30 are masked; an empty row is zeros.
fn reference(
    x: &[f32],
    q: usize,
    cols: usize,
    scale: f32,
    mask: Option<&Mask>,
    causal: Option<usize>,
) -> Vec<f64> {
    let rows = x.len() / cols;
    let mut out = vec![0.0; x.len()];
    for i in 0..rows {
        let logits: Vec<Option<f64>> = (0..cols)
            .map(|j| {
                let mut l = scale as f64 * x[i * cols + j] as f64;
                if let Some(m) = mask {
                    l += m.values[((i / m.group) % m.rows) * cols + j] as f64;
                }
                let dropped = causal.is_some_and(|off| j > i % q + off);
                (!dropped && l > -1e30).then_some(l)
            })
            .collect();
        let max = logits
            .iter()
            .flatten()
            .cloned()
            .fold(f64::NEG_INFINITY, f64::max);
        if max == f64::NEG_INFINITY {
            continue;
        }
        let sum: f64 = logits.iter().flatten().map(|l| (l - max).exp()).sum();
        for (j, l) in logits.iter().enumerate() {
            if let Some(l) = l {
                out[i * cols + j] = (l - max).exp() / sum;
            }
        }
    }
    out
}

/// Mask values in [-2, 2) with every 7th entry -inf and row 0 entirely -inf.
fn random_mask(seed: u64, rows: usize, cols: usize) -> Vec<f32> {
    let mut m: Vec<f32> = random(seed, rows * cols).iter().map(|v| 2.0 * v).collect();
    for (i, v) in m.iter_mut().enumerate() {
        if i % 7 == 3 || i < cols {
            *v = f32::NEG_INFINITY;
        }
    }
    m
}

#[derive(Clone, Copy, Debug)]
enum MaskKind {
    None,
    PerQuery, // [q, cols], mask row = i % q
    PerHead,  // [heads, cols], mask_group = q
    OneRow,   // [1, cols]
}

fn run_case(
    variant: Variant,
    shape: (usize, usize, usize),
    kind: MaskKind,
    causal: Option<usize>,
    scale: f32,
    seed: u64,
) {
    let gpu = gpu_with(variant);
    let (heads, q, cols) = shape;
    let x = random(seed, heads * q * cols);
    let (mask_rows, group) = match kind {
        MaskKind::None | MaskKind::OneRow => (1, 1),
        MaskKind::PerQuery => (q, 1),
        MaskKind::PerHead => (heads, q),
    };
    let mask_values = random_mask(seed + 1, mask_rows, cols);
    let mask = Mask {
        values: &mask_values,
        rows: mask_rows,
        group,
    };
    let has_mask = !matches!(kind, MaskKind::None);
    let want = reference(&x, q, cols, scale, has_mask.then_some(&mask), causal);
    let tx = Tensor::from_f32(&gpu, &[heads, q, cols], &x).unwrap();
    let tm = Tensor::from_f32(&gpu, &[mask_rows, cols], &mask_values).unwrap();
    let opts = SoftmaxOptions {
        scale,
        mask: has_mask.then_some(&tm),
        mask_group: group,
        causal: causal.is_some(),
        causal_offset: causal.unwrap_or(0),
    };
    let out = gpu.record(|rec| softmax(rec, &tx, opts)).unwrap();
    assert_eq!(out.shape(), &[heads, q, cols]);
    let got = out.read_f32(&gpu).unwrap();
    let label = format!(
        "softmax[{}] {shape:?} mask {kind:?} causal {causal:?} scale {scale}",
        variant.name()
    );
    assert_close(&label, &got, &want, TOL_F32);
}

fn sweep(variant: Variant) {
    let mut seed = 300;
    for &shape in SHAPES {
        for (kind, causal, scale) in [
            (MaskKind::None, None, 1.0),
            (MaskKind::None, None, 40.0), // logits up to 40: overflows without the max shift
            (MaskKind::PerQuery, None, 0.125),
            (MaskKind::None, Some(0), 1.0),
            (MaskKind::OneRow, Some(3), 2.0),
            (MaskKind::PerHead, Some(1), 1.0),
        ] {
            seed += 10;
            run_case(variant, shape, kind, causal, scale, seed);
        }
    }
}

#[test]
fn softmax_register_variant_matches_f64_reference() {
    sweep(Variant::Register);
}

#[test]
fn softmax_workgroup_variant_matches_f64_reference() {
    sweep(Variant::Workgroup);
}

#[test]
fn fully_masked_rows_are_zeros_not_nan() {
    for variant in VARIANTS {
        let gpu = gpu_with(variant);
        for cols in [3, 8] {
            let x = random(77, 2 * cols);
            // Row 0 all -inf, row 1 all f32::MIN: both count as masked.
            let mut mask = vec![f32::NEG_INFINITY; cols];
            mask.extend(vec![f32::MIN; cols]);
            let tx = Tensor::from_f32(&gpu, &[2, cols], &x).unwrap();
            let tm = Tensor::from_f32(&gpu, &[2, cols], &mask).unwrap();
            let opts = SoftmaxOptions {
                mask: Some(&tm),
                ..Default::default()
            };
            let got = gpu
                .record(|rec| softmax(rec, &tx, opts))
                .unwrap()
                .read_f32(&gpu)
                .unwrap();
            assert!(
                got.iter().all(|&v| v == 0.0),
                "[{}] cols {cols}: {got:?}",
                variant.name()
            );
        }
    }
}

#[test]
fn softmax_matches_numpy_fixtures() {
    for case in fixture_cases("norm_rope_softmax.json", "softmax") {
        let shape = json_usize(&case, "shape");
        let mask_shape = json_usize(&case, "mask_shape");
        let x = json_f32(&case, "x");
        let mask: Vec<f32> = case["mask"]
            .as_array()
            .unwrap()
            .iter()
            .map(|v| v.as_f64().map_or(f32::NEG_INFINITY, |v| v as f32))
            .collect();
        let want = json_f64(&case, "expected");
        for variant in VARIANTS {
            let gpu = gpu_with(variant);
            let tx = Tensor::from_f32(&gpu, &shape, &x).unwrap();
            let tm = Tensor::from_f32(&gpu, &mask_shape, &mask).unwrap();
            let opts = SoftmaxOptions {
                scale: case["scale"].as_f64().unwrap() as f32,
                mask: Some(&tm),
                mask_group: 1,
                causal: case["causal"].as_bool().unwrap(),
                causal_offset: case["causal_offset"].as_u64().unwrap() as usize,
            };
            let got = gpu
                .record(|rec| softmax(rec, &tx, opts))
                .unwrap()
                .read_f32(&gpu)
                .unwrap();
            let label = format!("softmax fixture {} [{}]", case["name"], variant.name());
            assert_close(&label, &got, &want, TOL_F32);
        }
    }
}

#[test]
fn softmax_rejects_a_mask_of_the_wrong_width() {
    let gpu = gpu_with(Variant::Register);
    let x = Tensor::from_f32(&gpu, &[4, 6], &[0.0; 24]).unwrap();
    let mask = Tensor::from_f32(&gpu, &[4, 5], &[0.0; 20]).unwrap();
    let opts = SoftmaxOptions {
        mask: Some(&mask),
        ..Default::default()
    };
    let msg = gpu
        .record(|rec| softmax(rec, &x, opts))
        .unwrap_err()
        .to_string();
    assert!(msg.contains("[.., 6]") && msg.contains("[4, 5]"), "{msg}");
    assert!(
        msg.contains("kernels_softmax.rs"),
        "error should name the caller: {msg}"
    );
    // 3 mask rows do not tile 4 rows of x.
    let mask = Tensor::from_f32(&gpu, &[3, 6], &[0.0; 18]).unwrap();
    let opts = SoftmaxOptions {
        mask: Some(&mask),
        ..Default::default()
    };
    let msg = gpu
        .record(|rec| softmax(rec, &x, opts))
        .unwrap_err()
        .to_string();
    assert!(msg.contains("4 rows") && msg.contains("3 rows"), "{msg}");
}
