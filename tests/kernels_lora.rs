//! LoRA (unmerged) and the merge, against f64 references on seeded random inputs: PEFT and
//! plain layouts, W f32/f16 and transposed or not, one row (the GEMV path) and many, ranks 1
//! and 8, odd sizes; both matmul variants underneath.
mod common;

use common::*;
use navagent_gpu::gpu::kernels::lora::{
    lora_linear, merge_lora, merge_lora_host, LoraAdapter, LoraLayout, LoraOptions,
};
use navagent_gpu::gpu::kernels::Activation;
use navagent_gpu::gpu::{Tensor, Variant};

/// f32 matmuls over in <= 257 of values in [-1, 1) plus a rank-8 update: ~1e-6 relative.
const TOL_F32: f64 = 2e-5;
/// f16 W is compared against the f16-rounded reference, leaving only f32 accumulation error.
const TOL_F16: f64 = 2e-5;
/// A merged f16 W is rounded to f16 once more on output: 2^-11 relative per element.
const TOL_F16_MERGED: f64 = 1e-3;

/// Logical A [in, r], B [r, out], W [in, out] in f64 -> y [rows, out] and merged W [in, out].
struct Reference {
    y: Vec<f64>,
    merged: Vec<f64>,
}

#[allow(clippy::too_many_arguments)]
fn reference(
    x: &[f32],
    w: &[f32],
    bias: &[f32],
    a: &[f32],
    b: &[f32],
    rows: usize,
    n_in: usize,
    n_out: usize,
    r: usize,
    scale: f64,
    act: Activation,
) -> Reference {
    let ab = matmul_f64(&to_f64(a), &to_f64(b), n_in, r, n_out);
    let merged: Vec<f64> = w
        .iter()
        .zip(&ab)
        .map(|(&w, d)| w as f64 + scale * d)
        .collect();
    let xw = matmul_f64(&to_f64(x), &to_f64(w), rows, n_in, n_out);
    let xa = matmul_f64(&to_f64(x), &to_f64(a), rows, n_in, r);
    let xab = matmul_f64(&xa, &to_f64(b), rows, r, n_out);
    let y = (0..rows * n_out)
        .map(|e| act.apply_f64(xw[e] + bias[e % n_out] as f64 + scale * xab[e]))
        .collect();
    Reference { y, merged }
}

#[test]
fn lora_linear_and_merge_match_reference() {
    let mut seed = 4000;
    for variant in VARIANTS {
        let gpu = gpu_with(variant);
        for &(rows, n_in, n_out, r) in &[
            (1, 1, 1, 1),
            (1, 64, 96, 8),
            (3, 5, 7, 2),
            (8, 257, 129, 8),
            (17, 40, 33, 1),
        ] {
            for layout in [LoraLayout::Peft, LoraLayout::Plain] {
                for (transpose_w, f16_w) in
                    [(true, false), (true, true), (false, false), (false, true)]
                {
                    seed += 10;
                    let x = random(seed, rows * n_in);
                    let mut w = random(seed + 1, n_in * n_out); // logical [in, out]
                    if f16_w {
                        w = round_f16(&w);
                    }
                    let bias = random(seed + 2, n_out);
                    let a = random(seed + 3, n_in * r); // logical [in, r]
                    let b = random(seed + 4, r * n_out); // logical [r, out]
                    let alpha = 16.0f32;
                    let act = if seed % 20 == 0 {
                        Activation::Silu
                    } else {
                        Activation::None
                    };
                    let want = reference(
                        &x,
                        &w,
                        &bias,
                        &a,
                        &b,
                        rows,
                        n_in,
                        n_out,
                        r,
                        alpha as f64 / r as f64,
                        act,
                    );
                    let (w_dev, w_shape) = if transpose_w {
                        (transpose(&w, n_in, n_out), [n_out, n_in])
                    } else {
                        (w.clone(), [n_in, n_out])
                    };
                    let ((a_dev, a_shape), (b_dev, b_shape)) = match layout {
                        LoraLayout::Peft => (
                            (transpose(&a, n_in, r), [r, n_in]),
                            (transpose(&b, r, n_out), [n_out, r]),
                        ),
                        LoraLayout::Plain => ((a.clone(), [n_in, r]), (b.clone(), [r, n_out])),
                    };
                    let tw = if f16_w {
                        Tensor::from_f32_as_f16(&gpu, &w_shape, &w_dev)
                    } else {
                        Tensor::from_f32(&gpu, &w_shape, &w_dev)
                    }
                    .unwrap();
                    let tx = Tensor::from_f32(&gpu, &[rows, n_in], &x).unwrap();
                    let tbias = Tensor::from_f32(&gpu, &[n_out], &bias).unwrap();
                    let ta = Tensor::from_f32(&gpu, &a_shape, &a_dev).unwrap();
                    let tb = Tensor::from_f32(&gpu, &b_shape, &b_dev).unwrap();
                    let adapter = LoraAdapter {
                        a: &ta,
                        b: &tb,
                        layout,
                        alpha,
                    };
                    let opts = LoraOptions {
                        transpose_w,
                        activation: act,
                    };
                    let label = format!(
                        "[{}] rows {rows} in {n_in} out {n_out} r {r} {layout:?} transpose_w {transpose_w} f16 {f16_w}",
                        variant.name()
                    );
                    let y = gpu
                        .record(|rec| lora_linear(rec, &tx, &tw, Some(&tbias), &adapter, opts))
                        .unwrap();
                    assert_eq!(y.shape(), &[rows, n_out]);
                    let tol = if f16_w { TOL_F16 } else { TOL_F32 };
                    assert_close(
                        &format!("lora_linear{label}"),
                        &y.read_f32(&gpu).unwrap(),
                        &want.y,
                        tol,
                    );
                    // Merge, in W's layout and dtype.
                    let merged = gpu
                        .record(|rec| merge_lora(rec, &tw, &adapter, transpose_w))
                        .unwrap();
                    assert_eq!(merged.shape(), tw.shape());
                    assert_eq!(merged.dtype(), tw.dtype());
                    let want_merged = if transpose_w {
                        transpose(&want.merged, n_in, n_out)
                    } else {
                        want.merged.clone()
                    };
                    let tol = if f16_w { TOL_F16_MERGED } else { TOL_F32 };
                    assert_close(
                        &format!("merge_lora{label}"),
                        &merged.read_f32(&gpu).unwrap(),
                        &want_merged,
                        tol,
                    );
                    // The host merge agrees.
                    let mut host = w_dev.clone();
                    merge_lora_host(
                        &mut host,
                        &a_dev,
                        &b_dev,
                        n_in,
                        n_out,
                        r,
                        layout,
                        alpha,
                        transpose_w,
                    );
                    assert_close(
                        &format!("merge_lora_host{label}"),
                        &host,
                        &want_merged,
                        TOL_F32,
                    );
                }
            }
        }
    }
}

/// x of rank 1 and rank 3 keep their leading shape.
#[test]
fn lora_linear_keeps_leading_dims() {
    let gpu = gpu_with(Variant::Register);
    let (n_in, n_out, r) = (6, 4, 2);
    let x = random(61, 2 * 3 * n_in);
    let w = random(62, n_in * n_out);
    let a = random(63, n_in * r);
    let b = random(64, r * n_out);
    let want = reference(
        &x,
        &w,
        &vec![0.0; n_out],
        &a,
        &b,
        6,
        n_in,
        n_out,
        r,
        0.5,
        Activation::None,
    );
    let tw = Tensor::from_f32(&gpu, &[n_in, n_out], &w).unwrap();
    let ta = Tensor::from_f32(&gpu, &[n_in, r], &a).unwrap();
    let tb = Tensor::from_f32(&gpu, &[r, n_out], &b).unwrap();
    let adapter = LoraAdapter {
        a: &ta,
        b: &tb,
        layout: LoraLayout::Plain,
        alpha: 1.0,
    };
    let x3 = Tensor::from_f32(&gpu, &[2, 3, n_in], &x).unwrap();
    let y = gpu
        .record(|rec| lora_linear(rec, &x3, &tw, None, &adapter, LoraOptions::default()))
        .unwrap();
    assert_eq!(y.shape(), &[2, 3, n_out]);
    assert_close("rank-3 x", &y.read_f32(&gpu).unwrap(), &want.y, TOL_F32);
    let x1 = Tensor::from_f32(&gpu, &[n_in], &x[..n_in]).unwrap();
    let y = gpu
        .record(|rec| lora_linear(rec, &x1, &tw, None, &adapter, LoraOptions::default()))
        .unwrap();
    assert_eq!(y.shape(), &[n_out]);
    assert_close(
        "rank-1 x",
        &y.read_f32(&gpu).unwrap(),
        &want.y[..n_out],
        TOL_F32,
    );
}

#[test]
fn lora_rejects_mismatched_shapes_with_the_sizes_named() {
    let gpu = gpu_with(Variant::Register);
    let x = Tensor::from_f32(&gpu, &[2, 6], &[0.0; 12]).unwrap();
    let w = Tensor::from_f32(&gpu, &[4, 6], &[0.0; 24]).unwrap(); // [out, in]
    let a = Tensor::from_f32(&gpu, &[2, 5], &[0.0; 10]).unwrap(); // wrong in
    let b = Tensor::from_f32(&gpu, &[4, 2], &[0.0; 8]).unwrap();
    let adapter = LoraAdapter {
        a: &a,
        b: &b,
        layout: LoraLayout::Peft,
        alpha: 8.0,
    };
    let opts = LoraOptions {
        transpose_w: true,
        activation: Activation::None,
    };
    let err = gpu
        .record(|rec| lora_linear(rec, &x, &w, None, &adapter, opts))
        .unwrap_err()
        .to_string();
    assert!(err.contains("in = 6") && err.contains("in 5"), "{err}");
    assert!(err.contains("kernels_lora.rs"), "{err}");
    let err = gpu
        .record(|rec| lora_linear(rec, &x, &w, None, &adapter, LoraOptions::default()))
        .unwrap_err()
        .to_string();
    assert!(err.contains("in = 6") && err.contains("in = 4"), "{err}");
}

/// The numpy fixture (scripts/reference/attention_gcn_lora_fixtures.py): PEFT layout, Linear W.
#[test]
fn lora_matches_numpy_fixture() {
    let text = std::fs::read_to_string(concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/tests/fixtures/attention_gcn_lora.json"
    ))
    .unwrap();
    let doc: serde_json::Value = serde_json::from_str(&text).unwrap();
    assert!(doc["made_by"].as_str().unwrap().contains("numpy"));
    let fx = &doc["lora"];
    let dim = |k: &str| fx[k].as_u64().unwrap() as usize;
    let (rows, n_in, n_out, r) = (dim("rows"), dim("in"), dim("out"), dim("r"));
    for variant in VARIANTS {
        let gpu = gpu_with(variant);
        let up =
            |k: &str, shape: &[usize]| Tensor::from_f32(&gpu, shape, &json_f32(fx, k)).unwrap();
        let (x, w, bias) = (
            up("x", &[rows, n_in]),
            up("w_out_in", &[n_out, n_in]),
            up("bias", &[n_out]),
        );
        let (a, b) = (
            up("lora_a_r_in", &[r, n_in]),
            up("lora_b_out_r", &[n_out, r]),
        );
        let adapter = LoraAdapter {
            a: &a,
            b: &b,
            layout: LoraLayout::Peft,
            alpha: fx["alpha"].as_f64().unwrap() as f32,
        };
        let opts = LoraOptions {
            transpose_w: true,
            activation: Activation::None,
        };
        let y = gpu
            .record(|rec| lora_linear(rec, &x, &w, Some(&bias), &adapter, opts))
            .unwrap();
        let label = format!("lora fixture[{}]", variant.name());
        assert_close(
            &label,
            &y.read_f32(&gpu).unwrap(),
            &json_f64(fx, "y"),
            TOL_F32,
        );
        let merged = gpu
            .record(|rec| merge_lora(rec, &w, &adapter, true))
            .unwrap();
        assert_close(
            &format!("{label} merged"),
            &merged.read_f32(&gpu).unwrap(),
            &json_f64(fx, "merged_w_out_in"),
            TOL_F32,
        );
    }
}
