//! The matmul backward kernels (gpu::kernels::matmul_backward) against f64 references: the
//! products against f64 products, the Linear-layer gradients against central differences of
//! an f64 forward Y = X·Wᵀ (L = Σ w·Y, so dY = w), every weight dtype of linear_input_grad
//! with the weights dequantized on the host by this file's own block decoder, and the float64
//! numpy fixture of scripts/reference/grad_matmul_fixtures.py.
mod common;

use common::grad::{central_difference, weighted_sum, FD_STEP};
use common::{assert_close, gpu_with, matmul_f64, random, to_f64, transpose, VARIANTS};
use navagent_gpu::gpu::kernels::matmul_backward::{
    linear_input_grad, matmul_product, ProductOptions,
};
use navagent_gpu::gpu::{DType, Gpu, Tensor};
use navagent_gpu::rng::SplitMix64;

/// f32 sums of k sign-mixed terms (split ranges included) err by ~sqrt(k)·6e-8 relative to
/// the result at worst (measured: ≤ 2.1e-7 for k ≤ 700, 4.3e-7 for the LM head's 49,152);
/// central differences of a function linear in the probed input have no truncation error and
/// ~1e-16·|L|/h ≈ 1e-10 rounding error. 1e-5 leaves headroom over both, yet one wrong,
/// missing or doubled term of even 49,152 moves the result by ~1/sqrt(k) ≥ 4e-3.
const TOL: f64 = 1e-5;

/// y[r, o] = Σ_i x[r, i] · w[o, i]: the Linear forward in f64.
fn linear_forward(x: &[f64], w: &[f64], rows: usize, n_in: usize, n_out: usize) -> Vec<f64> {
    let mut y = vec![0.0; rows * n_out];
    for r in 0..rows {
        for o in 0..n_out {
            let (xr, wo) = (&x[r * n_in..(r + 1) * n_in], &w[o * n_in..(o + 1) * n_in]);
            y[r * n_out + o] = xr.iter().zip(wo).map(|(a, b)| a * b).sum();
        }
    }
    y
}

/// Random GGUF blocks of `ty` for an [n_out, n_in] weight and their values, decoded here from
/// ggml's definitions (Q8_0 d·q; Q4_0 d·(q − 8); Q4_1 d·q + m; byte j of a 4-bit block holds
/// element j in its low nibble and j + 16 in its high one).
fn random_blocks(ty: DType, n_out: usize, n_in: usize, seed: u64) -> (Vec<u8>, Vec<f64>) {
    let mut rng = SplitMix64::new(seed);
    let (mut bytes, mut vals) = (Vec::new(), Vec::new());
    for _ in 0..n_out * n_in / 32 {
        let d = half::f16::from_f32(rng.uniform(0.001, 0.05) as f32);
        bytes.extend(d.to_le_bytes());
        if ty == DType::Q8_0 {
            let qs: Vec<i8> = (0..32)
                .map(|_| (rng.below(256) as i32 - 128) as i8)
                .collect();
            bytes.extend(qs.iter().map(|&q| q as u8));
            vals.extend(qs.iter().map(|&q| q as f64 * d.to_f64()));
            continue;
        }
        let m = half::f16::from_f32(rng.uniform(-0.2, 0.2) as f32);
        if ty == DType::Q4_1 {
            bytes.extend(m.to_le_bytes());
        }
        let nib: Vec<u8> = (0..32).map(|_| rng.below(16) as u8).collect();
        bytes.extend((0..16).map(|j| nib[j] | (nib[j + 16] << 4)));
        vals.extend(nib.iter().map(|&q| match ty {
            DType::Q4_0 => (q as f64 - 8.0) * d.to_f64(),
            _ => q as f64 * d.to_f64() + m.to_f64(),
        }));
    }
    (bytes, vals)
}

/// A frozen [n_out, n_in] weight of `ty` from seeded values, and the values the device holds.
fn weight(gpu: &Gpu, ty: DType, n_out: usize, n_in: usize, seed: u64) -> (Tensor, Vec<f64>) {
    let shape = [n_out, n_in];
    let (t, vals) = match ty {
        DType::F32 | DType::F16 => {
            let v = random(seed, n_out * n_in);
            if ty == DType::F16 {
                let t = Tensor::from_f32_as_f16(gpu, &shape, &v).unwrap();
                (t, to_f64(&common::round_f16(&v)))
            } else {
                (Tensor::from_f32(gpu, &shape, &v).unwrap(), to_f64(&v))
            }
        }
        _ => {
            let (bytes, vals) = random_blocks(ty, n_out, n_in, seed);
            (
                Tensor::from_ggml_blocks(gpu, &shape, ty, &bytes).unwrap(),
                vals,
            )
        }
    };
    (t.into_weight(gpu), vals)
}

/// The stored shape of a logical [rows, cols] operand.
fn stored(transposed: bool, rows: usize, cols: usize) -> [usize; 2] {
    if transposed {
        [cols, rows]
    } else {
        [rows, cols]
    }
}

fn upload(gpu: &Gpu, shape: &[usize], v: &[f32]) -> Tensor {
    Tensor::from_f32(gpu, shape, v).unwrap()
}

/// `t` read back is within TOL of `want`.
#[track_caller]
fn check(gpu: &Gpu, what: &str, t: &Tensor, want: &[f64]) {
    assert_close(what, &t.read_f32(gpu).unwrap(), want, TOL);
}

/// op(A)·op(B) (+ C0) for all four transpose combinations, f32 and f16 B, with shapes that
/// leave partial register and workgroup tiles, take the skinny (m ≤ 16) paths, and have
/// reductions long enough to be split (k 130, 200, 300).
#[test]
fn products_match_f64_for_every_transpose_and_accumulate() {
    let shapes = [
        (1, 7, 5),
        (3, 130, 17),
        (17, 70, 33),
        (65, 9, 70),
        (5, 300, 64),
        (33, 200, 20),
    ];
    for variant in VARIANTS {
        let gpu = gpu_with(variant);
        for (si, &(m, k, n)) in shapes.iter().enumerate() {
            let seed = 100 * si as u64;
            let a = random(seed + 1, m * k);
            let b32 = random(seed + 2, k * n);
            let c0 = random(seed + 3, m * n);
            for f16_b in [false, true] {
                let b = if f16_b {
                    common::round_f16(&b32)
                } else {
                    b32.clone()
                };
                let exact = matmul_f64(&to_f64(&a), &to_f64(&b), m, k, n);
                for (ta, tb) in [(false, false), (true, false), (false, true), (true, true)] {
                    let a_stored = if ta { transpose(&a, m, k) } else { a.clone() };
                    let b_stored = if tb { transpose(&b, k, n) } else { b.clone() };
                    let at = upload(&gpu, &stored(ta, m, k), &a_stored);
                    let b_shape = &stored(tb, k, n);
                    let bt = if f16_b {
                        Tensor::from_f32_as_f16(&gpu, b_shape, &b_stored).unwrap()
                    } else {
                        upload(&gpu, b_shape, &b_stored)
                    };
                    let opts = ProductOptions {
                        transpose_a: ta,
                        transpose_b: tb,
                    };
                    let what = format!("{variant:?} {m}x{k}x{n} ta={ta} tb={tb} f16={f16_b}");
                    let got = gpu
                        .record(|rec| matmul_product(rec, &at, &bt, opts, None))
                        .unwrap();
                    assert_eq!(got.shape(), [m, n], "{what}");
                    check(&gpu, &what, &got, &exact);
                    let ct = upload(&gpu, &[m, n], &c0);
                    let back = gpu
                        .record(|rec| matmul_product(rec, &at, &bt, opts, Some(&ct)))
                        .unwrap();
                    let want: Vec<f64> =
                        exact.iter().zip(&c0).map(|(e, &c)| e + c as f64).collect();
                    // The target itself holds the sum; the returned handle is the same tensor.
                    check(&gpu, &format!("{what} += C0"), &ct, &want);
                    assert_eq!(back.read_f32(&gpu).unwrap(), ct.read_f32(&gpu).unwrap());
                }
            }
        }
    }
}

/// Y = X·Wᵀ: dX = dY·W (product nn) and dW = dYᵀ·X (transpose_a) against central differences
/// of the f64 forward; dW also accumulated over two micro-batches against the FD of their sum.
#[test]
fn linear_layer_gradients_match_central_differences() {
    for (ci, &(rows, n_in, n_out)) in [(1, 5, 3), (3, 33, 17), (17, 20, 70)].iter().enumerate() {
        let seed = 1000 + 10 * ci as u64;
        let (x1, x2) = (random(seed, rows * n_in), random(seed + 1, rows * n_in));
        let w = random(seed + 2, n_out * n_in);
        let (g1, g2) = (
            random(seed + 3, rows * n_out),
            random(seed + 4, rows * n_out),
        );
        let (x64, w64) = (to_f64(&x1), to_f64(&w));
        let loss_x = |x: &[f64]| weighted_sum(&linear_forward(x, &w64, rows, n_in, n_out), &g1);
        let want_dx = central_difference(&loss_x, &x64, FD_STEP);
        let loss_w = |w: &[f64]| weighted_sum(&linear_forward(&x64, w, rows, n_in, n_out), &g1);
        let want_dw = central_difference(&loss_w, &w64, FD_STEP);
        let x2_64 = to_f64(&x2);
        let loss_both = |w: &[f64]| {
            loss_w(w) + weighted_sum(&linear_forward(&x2_64, w, rows, n_in, n_out), &g2)
        };
        let want_dw_sum = central_difference(&loss_both, &w64, FD_STEP);
        for variant in VARIANTS {
            let gpu = gpu_with(variant);
            let what = format!("{variant:?} rows={rows} in={n_in} out={n_out}");
            let (xt, x2t) = (
                upload(&gpu, &[rows, n_in], &x1),
                upload(&gpu, &[rows, n_in], &x2),
            );
            let wt = upload(&gpu, &[n_out, n_in], &w);
            let (gt, g2t) = (
                upload(&gpu, &[rows, n_out], &g1),
                upload(&gpu, &[rows, n_out], &g2),
            );
            let ta = ProductOptions {
                transpose_a: true,
                ..Default::default()
            };
            let (dx, dw, dw_sum) = gpu
                .record(|rec| {
                    let dx = matmul_product(rec, &gt, &wt, ProductOptions::default(), None)?;
                    let dw = matmul_product(rec, &gt, &xt, ta, None)?;
                    let acc = matmul_product(rec, &gt, &xt, ta, None)?;
                    let acc = matmul_product(rec, &g2t, &x2t, ta, Some(&acc))?;
                    Ok((dx, dw, acc))
                })
                .unwrap();
            check(&gpu, &format!("{what} dX"), &dx, &want_dx);
            check(&gpu, &format!("{what} dW"), &dw, &want_dw);
            check(
                &gpu,
                &format!("{what} dW accumulated"),
                &dw_sum,
                &want_dw_sum,
            );
        }
    }
}

/// dX = dY·W through a frozen weight of every dtype qmatmul takes against central differences
/// of y = x·Wᵀ with the host-dequantized W; rows 1, 3, 17 (partial row groups), out 5, 70, 130
/// and 68, 132 (multiples of 4: dY and scales read four at a time), within and past the
/// 64-row tiles of the quant plane, with and without a split reduction; dense in 37 (read
/// element by element), 300 (16-byte reads, a partial 8-column group) and 64, 96; the
/// accumulate path on the 17-row case. On the register device W and dY are read through
/// texture copies where they are whole texels (rows · out, out · in multiples of 4): dY by
/// vec4 (out 68, 132) and by element (2x70, 4x70), a dense W by element (37x68).
#[test]
fn linear_input_grad_matches_central_differences_for_every_dtype() {
    let dtypes = [
        DType::F32,
        DType::F16,
        DType::Q8_0,
        DType::Q4_0,
        DType::Q4_1,
    ];
    for (ti, ty) in dtypes.into_iter().enumerate() {
        let shapes = if ty.is_quantized() {
            [
                (1, 64, 5),
                (3, 96, 132),
                (17, 64, 70),
                (2, 32, 68),
                (3, 96, 130),
                (2, 64, 70),
                (4, 32, 70),
            ]
        } else {
            [
                (1, 37, 5),
                (3, 300, 132),
                (17, 96, 70),
                (2, 64, 68),
                (3, 300, 130),
                (2, 37, 68),
                (4, 37, 70),
            ]
        };
        for (ci, &(rows, n_in, n_out)) in shapes.iter().enumerate() {
            let seed = 5000 + 100 * ti as u64 + 10 * ci as u64;
            let x = to_f64(&random(seed, rows * n_in));
            let g = random(seed + 1, rows * n_out);
            let c0 = random(seed + 2, rows * n_in);
            let accumulate = rows == 17;
            let mut per_variant = Vec::new();
            let mut w_vals = None;
            for variant in VARIANTS {
                let gpu = gpu_with(variant);
                let (wt, vals) = weight(&gpu, ty, n_out, n_in, seed + 3);
                // The device layout dequantizes back to this file's decoded values.
                assert_close(
                    &format!("{} readback", ty.name()),
                    &wt.read_f32(&gpu).unwrap(),
                    &vals,
                    1e-7,
                );
                let gt = upload(&gpu, &[rows, n_out], &g);
                let ct = upload(&gpu, &[rows, n_in], &c0);
                let acc = accumulate.then_some(&ct);
                let dx = gpu
                    .record(|rec| linear_input_grad(rec, &gt, &wt, acc))
                    .unwrap();
                assert_eq!(dx.shape(), [rows, n_in]);
                per_variant.push((variant, dx.read_f32(&gpu).unwrap()));
                w_vals = Some(vals);
            }
            let w = w_vals.unwrap();
            let loss = |x: &[f64]| weighted_sum(&linear_forward(x, &w, rows, n_in, n_out), &g);
            let mut want = central_difference(&loss, &x, FD_STEP);
            if accumulate {
                want.iter_mut().zip(&c0).for_each(|(v, &c)| *v += c as f64);
            }
            for (variant, got) in per_variant {
                let what = format!(
                    "{} {variant:?} rows={rows} in={n_in} out={n_out}",
                    ty.name()
                );
                assert_close(&what, &got, &want, TOL);
            }
        }
    }
}

/// The LM head's dH = dLogits·E (E [49152, 576] Q4_1, 1 and 16 rows) against an f64 product:
/// the split reduction at full size, which must not take long.
#[test]
fn lm_head_input_grad_at_full_size() {
    let (n_out, n_in) = (49152, 576);
    let (bytes, e) = random_blocks(DType::Q4_1, n_out, n_in, 77);
    for variant in VARIANTS {
        let gpu = gpu_with(variant);
        let et = Tensor::from_ggml_blocks(&gpu, &[n_out, n_in], DType::Q4_1, &bytes)
            .unwrap()
            .into_weight(&gpu);
        for rows in [1, 16] {
            let g = random(78 + rows as u64, rows * n_out);
            let gt = upload(&gpu, &[rows, n_out], &g);
            let start = std::time::Instant::now();
            let dh = gpu
                .record(|rec| linear_input_grad(rec, &gt, &et, None))
                .unwrap();
            let got = dh.read_f32(&gpu).unwrap();
            eprintln!(
                "{variant:?} rows {rows}: dH of the LM head in {:?}",
                start.elapsed()
            );
            let mut want = vec![0.0f64; rows * n_in];
            for r in 0..rows {
                for o in 0..n_out {
                    let gv = g[r * n_out + o] as f64;
                    let row = &e[o * n_in..(o + 1) * n_in];
                    for (acc, &ev) in want[r * n_in..(r + 1) * n_in].iter_mut().zip(row) {
                        *acc += gv * ev;
                    }
                }
            }
            assert_close(
                &format!("{variant:?} LM head rows={rows}"),
                &got,
                &want,
                TOL,
            );
        }
    }
}

/// The numpy fixture: products, the Linear gradients and linear_input_grad for every dtype.
#[test]
fn backward_matches_numpy_fixture() {
    let file = "grad_matmul.json";
    let field = |c: &serde_json::Value, key: &str| c[key].as_u64().unwrap() as usize;
    let flag = |c: &serde_json::Value, key: &str| c[key].as_bool().unwrap();
    for variant in VARIANTS {
        let gpu = gpu_with(variant);
        for c in common::fixture_cases(file, "product") {
            let (m, k, n) = (field(&c, "m"), field(&c, "k"), field(&c, "n"));
            let (ta, tb) = (flag(&c, "transpose_a"), flag(&c, "transpose_b"));
            let at = upload(&gpu, &stored(ta, m, k), &common::json_f32(&c, "a"));
            let b = common::json_f32(&c, "b");
            let b_shape = &stored(tb, k, n);
            let bt = if flag(&c, "f16_b") {
                Tensor::from_f32_as_f16(&gpu, b_shape, &b).unwrap()
            } else {
                upload(&gpu, b_shape, &b)
            };
            let ct = upload(&gpu, &[m, n], &common::json_f32(&c, "c0"));
            let acc = flag(&c, "accumulate").then_some(&ct);
            let opts = ProductOptions {
                transpose_a: ta,
                transpose_b: tb,
            };
            let got = gpu
                .record(|rec| matmul_product(rec, &at, &bt, opts, acc))
                .unwrap();
            let what = format!("{variant:?} fixture {}", c["name"]);
            check(&gpu, &what, &got, &common::json_f64(&c, "out"));
        }
        for c in common::fixture_cases(file, "linear_grad") {
            let (rows, n_in, n_out) = (field(&c, "rows"), field(&c, "in"), field(&c, "out"));
            let xt = upload(&gpu, &[rows, n_in], &common::json_f32(&c, "x"));
            let wt = upload(&gpu, &[n_out, n_in], &common::json_f32(&c, "w"));
            let gt = upload(&gpu, &[rows, n_out], &common::json_f32(&c, "dy"));
            let ta = ProductOptions {
                transpose_a: true,
                ..Default::default()
            };
            let (dx, dx_linear, dw) = gpu
                .record(|rec| {
                    let dx = matmul_product(rec, &gt, &wt, ProductOptions::default(), None)?;
                    let dx_linear = linear_input_grad(rec, &gt, &wt, None)?;
                    Ok((dx, dx_linear, matmul_product(rec, &gt, &xt, ta, None)?))
                })
                .unwrap();
            let what = format!("{variant:?} fixture {}", c["name"]);
            let want_dx = common::json_f64(&c, "dx");
            check(&gpu, &format!("{what} dX"), &dx, &want_dx);
            check(&gpu, &format!("{what} dX (linear)"), &dx_linear, &want_dx);
            check(
                &gpu,
                &format!("{what} dW"),
                &dw,
                &common::json_f64(&c, "dw"),
            );
        }
        for c in common::fixture_cases(file, "linear_input_grad") {
            let (rows, n_in, n_out) = (field(&c, "rows"), field(&c, "in"), field(&c, "out"));
            let shape = [n_out, n_in];
            let wt = match c["dtype"].as_str().unwrap() {
                "f32" => upload(&gpu, &shape, &common::json_f32(&c, "w")),
                "f16" => Tensor::from_f32_as_f16(&gpu, &shape, &common::json_f32(&c, "w")).unwrap(),
                name => {
                    let ty = [DType::Q8_0, DType::Q4_0, DType::Q4_1]
                        .into_iter()
                        .find(|t| t.name() == name)
                        .unwrap_or_else(|| panic!("fixture dtype {name}"));
                    let bytes: Vec<u8> = common::json_usize(&c, "blocks")
                        .iter()
                        .map(|&b| b as u8)
                        .collect();
                    Tensor::from_ggml_blocks(&gpu, &shape, ty, &bytes).unwrap()
                }
            }
            .into_weight(&gpu);
            // As given, and stacked four times: rows · out is then a multiple of 4, so on the
            // register device dY is also read through a texture copy (whole texels only).
            let (dy, want) = (common::json_f32(&c, "dy"), common::json_f64(&c, "dx"));
            for copies in [1, 4] {
                let gt = upload(&gpu, &[copies * rows, n_out], &dy.repeat(copies));
                let dx = gpu
                    .record(|rec| linear_input_grad(rec, &gt, &wt, None))
                    .unwrap();
                let what = format!("{variant:?} fixture {} x{copies}", c["name"]);
                check(&gpu, &what, &dx, &want.repeat(copies));
            }
        }
    }
}

/// Bad operands give an Err naming the tensors and the caller, before anything is recorded.
#[test]
fn mismatched_operands_are_errors_naming_both_tensors() {
    let gpu = gpu_with(VARIANTS[0]);
    let t = |shape: &[usize]| upload(&gpu, shape, &random(9, shape.iter().product()));
    let (a, b, sq) = (t(&[3, 5]), t(&[6, 4]), t(&[4, 4]));
    let (dy, w) = (t(&[2, 7]), t(&[5, 64]));
    let (c_bad, a_half) = (
        t(&[3, 3]),
        Tensor::from_f32_as_f16(&gpu, &[3, 5], &random(9, 15)).unwrap(),
    );
    let errors = gpu
        .record(|rec| {
            let nn = ProductOptions::default();
            let tb = ProductOptions {
                transpose_b: true,
                ..nn
            };
            // Each failing call with what its message must mention, '|'-separated.
            let mut errs = vec![];
            errs.push((matmul_product(rec, &a, &b, nn, None), "[3, 5]|[6, 4]"));
            errs.push((matmul_product(rec, &a, &b, tb, None), "[3, 5]|[6, 4]"));
            errs.push((linear_input_grad(rec, &dy, &w, None), "[2, 7]|[5, 64]"));
            errs.push((matmul_product(rec, &a_half, &b, nn, None), "f16"));
            let b54 = t(&[5, 4]);
            errs.push((
                matmul_product(rec, &a, &b54, nn, Some(&c_bad)),
                "[3, 3]|[3, 4]",
            ));
            errs.push((matmul_product(rec, &sq, &sq, nn, Some(&sq)), "also A"));
            let dy25 = t(&[2, 5]);
            errs.push((linear_input_grad(rec, &dy25, &w, Some(&c_bad)), "[2, 64]"));
            let count = rec.dispatch_count();
            assert_eq!(count, 0, "a guard recorded work before failing");
            Ok(errs)
        })
        .unwrap();
    for (result, needles) in errors {
        let text = result.unwrap_err().to_string();
        for needle in needles.split('|').chain(["grad_matmul.rs"]) {
            assert!(
                text.contains(needle),
                "{text:?} does not mention {needle:?}"
            );
        }
    }
}
