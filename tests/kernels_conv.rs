//! Standard and depthwise convolutions, pointwise convs and the global average pool against
//! f64 CPU references on seeded random inputs: odd sizes, both strides, 3x3/5x5 kernels,
//! scalar and vec4 channel counts, with and without bias/ReLU6. Outputs start poisoned (NaN).
mod common;

use common::*;
use navagent_gpu::gpu::kernels::conv::{
    conv2d, conv_out_and_pad, depthwise_conv2d, global_avg_pool, pointwise_conv2d, ConvOptions,
    Padding,
};
use navagent_gpu::gpu::kernels::Activation;
use navagent_gpu::gpu::{Tensor, Variant};

/// f32 accumulation over at most 5*5*16 = 400 taps of values in [-1, 1): ~1e-6 relative.
const TOL: f64 = 2e-5;

/// The f64 reference: NHWC x, weights HWIO [kh, kw, cin, cout] (`depthwise`: [kh, kw, c]),
/// explicit padding computed independently from the launcher's helper.
#[allow(clippy::too_many_arguments)]
fn conv_ref(
    x: &[f64],
    [n, h, w, cin]: [usize; 4],
    wt: &[f64],
    [kh, kw, cout]: [usize; 3],
    bias: Option<&[f64]>,
    stride: usize,
    same: bool,
    depthwise: bool,
    act: Activation,
) -> (Vec<f64>, [usize; 4]) {
    // TensorFlow SAME written out from its definition, not from the launcher's code.
    let pads = |input: usize, k: usize| -> (usize, usize) {
        if !same {
            return ((input - k) / stride + 1, 0);
        }
        let out = input.div_ceil(stride);
        let need = (out - 1) * stride + k;
        let total = need.saturating_sub(input);
        (out, total - total.div_ceil(2)) // the larger half goes after
    };
    let (oh, pt) = pads(h, kh);
    let (ow, pl) = pads(w, kw);
    let mut out = vec![0.0; n * oh * ow * cout];
    for b in 0..n {
        for oy in 0..oh {
            for ox in 0..ow {
                for co in 0..cout {
                    let mut acc = bias.map_or(0.0, |bv| bv[co]);
                    for ky in 0..kh {
                        for kx in 0..kw {
                            let iy = (oy * stride + ky) as isize - pt as isize;
                            let ix = (ox * stride + kx) as isize - pl as isize;
                            if iy < 0 || ix < 0 || iy >= h as isize || ix >= w as isize {
                                continue;
                            }
                            let xb = ((b * h + iy as usize) * w + ix as usize) * cin;
                            if depthwise {
                                acc += x[xb + co] * wt[(ky * kw + kx) * cout + co];
                            } else {
                                for ci in 0..cin {
                                    acc += x[xb + ci] * wt[((ky * kw + kx) * cin + ci) * cout + co];
                                }
                            }
                        }
                    }
                    out[((b * oh + oy) * ow + ox) * cout + co] = act.apply_f64(acc);
                }
            }
        }
    }
    (out, [n, oh, ow, cout])
}

struct Case {
    n: usize,
    h: usize,
    w: usize,
    cin: usize,
    cout: usize,
    k: usize,
    stride: usize,
}

const STANDARD: &[Case] = &[
    // The stem: 3 -> 32 channels (vec4 path), 3x3 stride 2 on odd and even sizes.
    Case {
        n: 1,
        h: 17,
        w: 13,
        cin: 3,
        cout: 32,
        k: 3,
        stride: 2,
    },
    Case {
        n: 2,
        h: 16,
        w: 10,
        cin: 3,
        cout: 8,
        k: 3,
        stride: 2,
    },
    // Scalar path (cout not a multiple of 4), stride 1, a 5x5 kernel, a 1-pixel input.
    Case {
        n: 1,
        h: 9,
        w: 11,
        cin: 5,
        cout: 7,
        k: 3,
        stride: 1,
    },
    Case {
        n: 1,
        h: 7,
        w: 6,
        cin: 4,
        cout: 3,
        k: 5,
        stride: 2,
    },
    Case {
        n: 1,
        h: 1,
        w: 1,
        cin: 3,
        cout: 4,
        k: 3,
        stride: 2,
    },
];

const DEPTHWISE: &[Case] = &[
    Case {
        n: 1,
        h: 15,
        w: 15,
        cin: 16,
        cout: 16,
        k: 3,
        stride: 1,
    },
    Case {
        n: 1,
        h: 15,
        w: 13,
        cin: 12,
        cout: 12,
        k: 3,
        stride: 2,
    },
    Case {
        n: 2,
        h: 14,
        w: 9,
        cin: 8,
        cout: 8,
        k: 5,
        stride: 2,
    },
    Case {
        n: 1,
        h: 11,
        w: 7,
        cin: 20,
        cout: 20,
        k: 5,
        stride: 1,
    },
    Case {
        n: 1,
        h: 9,
        w: 10,
        cin: 7,
        cout: 7,
        k: 3,
        stride: 2,
    },
    Case {
        n: 1,
        h: 6,
        w: 5,
        cin: 5,
        cout: 5,
        k: 5,
        stride: 1,
    },
    Case {
        n: 1,
        h: 2,
        w: 3,
        cin: 4,
        cout: 4,
        k: 5,
        stride: 2,
    },
];

fn run(case: &Case, depthwise: bool, same: bool, bias: bool, act: Activation, seed: u64) {
    // Conv kernels have one variant; run them on the register device.
    let gpu = gpu_with(Variant::Register);
    let (n, h, w, cin, cout, k) = (case.n, case.h, case.w, case.cin, case.cout, case.k);
    let x = random(seed, n * h * w * cin);
    let wshape: Vec<usize> = if depthwise {
        vec![k, k, cin]
    } else {
        vec![k, k, cin, cout]
    };
    let wt = random(seed + 1, wshape.iter().product());
    let b = random(seed + 2, cout);
    let (want, oshape) = conv_ref(
        &to_f64(&x),
        [n, h, w, cin],
        &to_f64(&wt),
        [k, k, cout],
        bias.then(|| to_f64(&b)).as_deref(),
        case.stride,
        same,
        depthwise,
        act,
    );
    let tx = Tensor::from_f32(&gpu, &[n, h, w, cin], &x).unwrap();
    let tw = Tensor::from_f32(&gpu, &wshape, &wt).unwrap();
    let tb = Tensor::from_f32(&gpu, &[cout], &b).unwrap();
    let opts = ConvOptions {
        stride: case.stride,
        padding: if same { Padding::Same } else { Padding::Valid },
        activation: act,
    };
    let out = gpu
        .record(|rec| {
            let bias = bias.then_some(&tb);
            if depthwise {
                depthwise_conv2d(rec, &tx, &tw, bias, opts)
            } else {
                conv2d(rec, &tx, &tw, bias, opts)
            }
        })
        .unwrap();
    assert_eq!(out.shape(), &oshape);
    let label = format!(
        "{} n {n} {h}x{w} cin {cin} cout {cout} k {k} stride {} {} bias {bias} {act:?}",
        if depthwise { "depthwise" } else { "conv2d" },
        case.stride,
        if same { "SAME" } else { "VALID" },
    );
    assert_close(&label, &out.read_f32(&gpu).unwrap(), &want, TOL);
}

#[test]
fn conv2d_matches_f64_reference() {
    let mut seed = 1000;
    for case in STANDARD {
        for (bias, act) in [(true, Activation::Relu6), (false, Activation::None)] {
            seed += 10;
            run(case, false, true, bias, act, seed);
        }
        if case.h >= case.k && case.w >= case.k {
            seed += 10;
            run(case, false, false, true, Activation::Relu6, seed);
        }
    }
}

#[test]
fn depthwise_matches_f64_reference() {
    let mut seed = 2000;
    for case in DEPTHWISE {
        for (bias, act) in [(true, Activation::Relu6), (false, Activation::None)] {
            seed += 10;
            run(case, true, true, bias, act, seed);
        }
        if case.h >= case.k && case.w >= case.k {
            seed += 10;
            run(case, true, false, true, Activation::None, seed);
        }
    }
}

/// ReLU6 must clip at both ends: scaled-up inputs put many pre-activations beyond 6.
#[test]
fn relu6_clips_both_ends() {
    let gpu = gpu_with(Variant::Register);
    let (h, w, c) = (5, 5, 8);
    let x: Vec<f32> = random(77, h * w * c).iter().map(|v| v * 8.0).collect();
    let wt = random(78, 9 * c);
    let tx = Tensor::from_f32(&gpu, &[1, h, w, c], &x).unwrap();
    let tw = Tensor::from_f32(&gpu, &[3, 3, c], &wt).unwrap();
    let opts = ConvOptions {
        activation: Activation::Relu6,
        ..Default::default()
    };
    let got = gpu
        .record(|rec| depthwise_conv2d(rec, &tx, &tw, None, opts))
        .unwrap()
        .read_f32(&gpu)
        .unwrap();
    let (want, _) = conv_ref(
        &to_f64(&x),
        [1, h, w, c],
        &to_f64(&wt),
        [3, 3, c],
        None,
        1,
        true,
        true,
        Activation::Relu6,
    );
    assert!(
        want.iter().filter(|&&v| v == 6.0).count() > 5,
        "case does not reach 6"
    );
    assert!(
        want.iter().filter(|&&v| v == 0.0).count() > 5,
        "case does not reach 0"
    );
    assert_close("depthwise relu6 clipping", &got, &want, TOL);
}

/// TensorFlow SAME: odd total padding puts the extra row/column after (bottom/right).
#[test]
fn same_padding_puts_the_extra_pixel_after() {
    // 224 -> 112 with k3 s2: total padding 1, none before (TF), not 1 before (PyTorch pad=1).
    assert_eq!(conv_out_and_pad(224, 3, 2, Padding::Same), (112, 0));
    assert_eq!(conv_out_and_pad(112, 5, 2, Padding::Same), (56, 1));
    assert_eq!(conv_out_and_pad(15, 3, 1, Padding::Same), (15, 1));
    assert_eq!(conv_out_and_pad(15, 5, 2, Padding::Same), (8, 2));
    assert_eq!(conv_out_and_pad(1, 3, 2, Padding::Same), (1, 1));
    assert_eq!(conv_out_and_pad(9, 3, 2, Padding::Valid), (4, 0));
}

#[test]
fn pointwise_and_global_pool_match_f64_reference() {
    for variant in VARIANTS {
        let gpu = gpu_with(variant);
        let (n, h, w, cin, cout) = (2, 7, 5, 12, 9);
        let x = random(300, n * h * w * cin);
        let wt = random(301, cin * cout);
        let b = random(302, cout);
        let tx = Tensor::from_f32(&gpu, &[n, h, w, cin], &x).unwrap();
        let tw = Tensor::from_f32(&gpu, &[cin, cout], &wt).unwrap();
        let tb = Tensor::from_f32(&gpu, &[cout], &b).unwrap();
        let (y, pooled) = gpu
            .record(|rec| {
                let y = pointwise_conv2d(rec, &tx, &tw, Some(&tb), Activation::Relu6)?;
                let pooled = global_avg_pool(rec, &y)?;
                Ok((y, pooled))
            })
            .unwrap();
        assert_eq!(y.shape(), &[n, h, w, cout]);
        assert_eq!(pooled.shape(), &[n, cout]);
        let mut want = matmul_f64(&to_f64(&x), &to_f64(&wt), n * h * w, cin, cout);
        for (i, v) in want.iter_mut().enumerate() {
            *v = Activation::Relu6.apply_f64(*v + b[i % cout] as f64);
        }
        let mut want_pool = vec![0.0; n * cout];
        for bz in 0..n {
            for cell in 0..h * w {
                for c in 0..cout {
                    want_pool[bz * cout + c] +=
                        want[(bz * h * w + cell) * cout + c] / (h * w) as f64;
                }
            }
        }
        let name = variant.name();
        assert_close(
            &format!("pointwise[{name}]"),
            &y.read_f32(&gpu).unwrap(),
            &want,
            TOL,
        );
        assert_close(
            &format!("global pool[{name}]"),
            &pooled.read_f32(&gpu).unwrap(),
            &want_pool,
            TOL,
        );
    }
}

#[test]
fn bad_shapes_are_refused_before_recording() {
    let gpu = gpu_with(Variant::Register);
    let x = Tensor::from_f32(&gpu, &[1, 4, 4, 3], &[0.0; 48]).unwrap();
    let w_bad = Tensor::from_f32(&gpu, &[3, 3, 4, 8], &vec![0.0; 288]).unwrap();
    let err = gpu
        .record(|rec| conv2d(rec, &x, &w_bad, None, ConvOptions::default()))
        .unwrap_err()
        .to_string();
    assert!(
        err.contains("HWIO") && err.contains("kernels_conv.rs"),
        "{err}"
    );
    let dw_bad = Tensor::from_f32(&gpu, &[3, 3, 5], &[0.0; 45]).unwrap();
    let err = gpu
        .record(|rec| depthwise_conv2d(rec, &x, &dw_bad, None, ConvOptions::default()))
        .unwrap_err()
        .to_string();
    assert!(err.contains("depthwise weight"), "{err}");
}
