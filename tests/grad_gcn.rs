//! Backward of the GCN launchers (propagate, gcn_layer, first_layer; dense batches and
//! block-diagonal CSR; directed graphs, isolated nodes) against central differences of f64
//! forwards, and they and mean_pool (its FD test: tests/grad_pool.rs) against the numpy
//! fixture of analytic gradients.
mod common;

use common::grad::{
    assert_close_at, central_difference_sampled, every, weighted_sum, Sampled, FD_STEP,
};
use common::*;
use navagent_gpu::gpu::kernels::gcn::{first_layer, gcn_layer, propagate, Adjacency, GcnOptions};
use navagent_gpu::gpu::kernels::gcn_backward::{
    first_layer_backward, gcn_layer_backward, propagate_backward, InEdges,
};
use navagent_gpu::gpu::kernels::pool::mean_pool_backward;
use navagent_gpu::gpu::kernels::Activation;
use navagent_gpu::gpu::{Gpu, GpuError, Tensor, Variant};
use navagent_gpu::rng::SplitMix64;

/// FD of a piecewise-linear f64 forward is exact up to ~1e-9 (see STEP); what is left is the
/// GPU's f32 rounding over sums of <= 70 nodes and <= 64 features of values in [-1, 1), about
/// 1e-7 relative (measured <= 1.8e-7 on lavapipe); 1e-5 leaves room for other adapters' orders.
const TOL: f64 = 1e-5;
/// Every forward here is piecewise linear (ReLU, ReLU6 or none): central differences are exact
/// wherever no pre-activation lies within the step of a kink, and rounding adds only
/// ~1e-16·|L| / h ≈ 1e-9. A step below FD_STEP makes a kink inside it rarer (seed 8300 has a
/// pre-activation at 3.5e-6, which FD_STEP straddles).
const STEP: f64 = FD_STEP / 10.0;
/// Coordinates checked by FD per tensor: every one up to this many, else a seeded sample.
const FD_SAMPLES: usize = 96;

/// A graph case: `g` graphs of `n` nodes, features f_in -> f_out (weighted when directed).
#[derive(Clone, Copy, Debug)]
struct Case {
    g: usize,
    n: usize,
    f_in: usize,
    f_out: usize,
    directed: bool,
    weighted: bool,
    loops: bool,
    act: Activation,
    transpose_w: bool,
    f16_w: bool,
}

#[allow(clippy::too_many_arguments)]
#[rustfmt::skip]
const fn case(g: usize, n: usize, f_in: usize, f_out: usize, directed: bool, loops: bool,
              act: Activation, transpose_w: bool, f16_w: bool) -> Case {
    Case { g, n, f_in, f_out, directed, weighted: directed, loops, act, transpose_w, f16_w }
}

/// Single node, partial vec4/workgroup tails, a batch, 70-node graphs; widths 9 and 64.
/// Arguments: (g, n, f_in, f_out, directed, self_loops, activation, transpose_w, f16 W).
const CASES: &[Case] = &[
    case(1, 1, 9, 64, false, true, Activation::None, false, false),
    case(1, 5, 9, 9, true, false, Activation::Relu, false, false),
    case(3, 5, 64, 9, true, true, Activation::Relu6, true, false),
    case(1, 70, 9, 64, true, true, Activation::Relu, false, true),
    case(2, 70, 64, 9, false, false, Activation::Relu, true, false),
];

/// Dense [g, n, n]: each entry present with p = 0.3 (independently of its mirror when
/// directed), diagonal ones included; node n-1 of each graph isolated when n > 2.
fn random_graphs(seed: u64, c: &Case) -> Vec<f32> {
    let (g, n) = (c.g, c.n);
    let mut rng = SplitMix64::new(seed);
    let mut a = vec![0.0f32; g * n * n];
    for z in 0..g {
        for i in 0..n {
            for j in 0..n {
                let isolated = n > 2 && (i == n - 1 || j == n - 1);
                if isolated || (!c.directed && j > i) || rng.next_f64() >= 0.3 {
                    continue;
                }
                let w = c.weighted.then(|| rng.uniform(0.25, 2.0) as f32);
                let w = w.unwrap_or(1.0);
                a[z * n * n + i * n + j] = w;
                if !c.directed {
                    a[z * n * n + j * n + i] = w;
                }
            }
        }
    }
    a
}

/// out_i = Σ_j c_ij t_j per graph, c = D^-1/2 Â D^-1/2 (row degrees) or Â.
fn aggregate_f64(a: &[f32], c: &Case, t: &[f64], f: usize, normalize: bool) -> Vec<f64> {
    let n = c.n;
    let mut out = vec![0.0; c.g * n * f];
    for z in 0..c.g {
        let ahat =
            |i: usize, j: usize| a[z * n * n + i * n + j] as f64 + (c.loops && i == j) as u8 as f64;
        let dinv: Vec<f64> = (0..n)
            .map(|i| {
                let d: f64 = (0..n).map(|j| ahat(i, j)).sum();
                if !normalize {
                    1.0
                } else if d > 0.0 {
                    1.0 / d.sqrt()
                } else {
                    0.0
                }
            })
            .collect();
        for i in 0..n {
            for j in 0..n {
                let cij = dinv[i] * ahat(i, j) * dinv[j];
                if cij != 0.0 {
                    for k in 0..f {
                        out[(z * n + i) * f + k] += cij * t[(z * n + j) * f + k];
                    }
                }
            }
        }
    }
    out
}

fn finish(mut z: Vec<f64>, bias: &[f64], act: Activation) -> Vec<f64> {
    let f = bias.len();
    for (i, v) in z.iter_mut().enumerate() {
        *v = act.apply_f64(*v + bias[i % f]);
    }
    z
}

/// The three forwards in f64; `p` is (h or x, w or w1, w2, bias), W logical [f_in, f_out].
#[derive(Clone, Copy, PartialEq)]
enum Layer {
    Propagate,
    Gcn,
    First,
}

fn forward_f64(layer: Layer, a: &[f32], c: &Case, p: [&[f64]; 4]) -> Vec<f64> {
    let [x, w1, w2, bias] = p;
    let rows = c.g * c.n;
    match layer {
        Layer::Propagate => finish(aggregate_f64(a, c, x, c.f_in, true), bias, c.act),
        Layer::Gcn => {
            let cx = aggregate_f64(a, c, x, c.f_in, true);
            finish(matmul_f64(&cx, w1, rows, c.f_in, c.f_out), bias, c.act)
        }
        Layer::First => {
            let own = matmul_f64(x, w1, rows, c.f_in, c.f_out);
            let msg = matmul_f64(x, w2, rows, c.f_in, c.f_out);
            let agg = aggregate_f64(a, c, &msg, c.f_out, false);
            let z: Vec<f64> = own.iter().zip(&agg).map(|(o, m)| o + m).collect();
            finish(z, bias, c.act)
        }
    }
}

/// Reference gradients at some coordinates: (indices, values).
/// FD of `loss` at seeded sample coordinates of `x` (all when few), with this file's step.
fn fd_sampled(loss: &dyn Fn(&[f64]) -> f64, x: &[f64], seed: u64) -> Sampled {
    central_difference_sampled(loss, x, STEP, FD_SAMPLES, seed)
}

/// The block-diagonal CSR of a dense batch (how the topology encoder stacks maps), with one
/// out-of-range column for a directed graph (the kernels skip it).
fn csr_of(gpu: &Gpu, a: &[f32], c: &Case) -> [Tensor; 3] {
    let (n, total) = (c.n, c.g * c.n);
    let (mut rp, mut ci, mut vals) = (vec![0u32], Vec::new(), Vec::new());
    for r in 0..total {
        let (z, i) = (r / n, r % n);
        for j in 0..n {
            let v = a[z * n * n + i * n + j];
            if v != 0.0 {
                ci.push((z * n + j) as u32);
                vals.push(v);
            }
        }
        if c.directed && r == 0 {
            ci.push(total as u32 + 3);
            vals.push(5.0);
        }
        rp.push(ci.len() as u32);
    }
    [
        Tensor::from_u32(gpu, &[total + 1], &rp).unwrap(),
        Tensor::from_u32(gpu, &[ci.len()], &ci).unwrap(),
        Tensor::from_f32(gpu, &[vals.len()], &vals).unwrap(),
    ]
}

/// Runs `layer`'s forward then backward on the device; grads in order (input, w1, w2, bias),
/// W grads in logical [f_in, f_out] order.
#[allow(clippy::too_many_arguments)]
fn device_grads(
    gpu: &Gpu,
    layer: Layer,
    adj: &Adjacency,
    in_edges: Option<&InEdges>,
    c: &Case,
    shape_in: &[usize],
    p: [&[f32]; 4],
    dy: &[f32],
) -> Vec<Vec<f32>> {
    let opts = GcnOptions {
        add_self_loops: c.loops,
        activation: c.act,
        transpose_w: c.transpose_w,
    };
    let up = |shape: &[usize], v: &[f32]| Tensor::from_f32(gpu, shape, v).unwrap();
    let weight = |v: &[f32]| {
        let (stored, shape) = if c.transpose_w {
            (transpose(v, c.f_in, c.f_out), [c.f_out, c.f_in])
        } else {
            (v.to_vec(), [c.f_in, c.f_out])
        };
        if c.f16_w {
            Tensor::from_f32_as_f16(gpu, &shape, &stored).unwrap()
        } else {
            up(&shape, &stored)
        }
    };
    let x = up(shape_in, p[0]);
    let bias = up(&[p[3].len()], p[3]);
    gpu.record(|rec| {
        let mut out_shape = shape_in.to_vec();
        *out_shape.last_mut().unwrap() = p[3].len();
        let d_out = up(&out_shape, dy);
        Ok(match layer {
            Layer::Propagate => {
                let y = propagate(rec, adj, &x, Some(&bias), opts)?;
                let gr = propagate_backward(rec, adj, in_edges, Some(&bias), opts, &y, &d_out)?;
                vec![gr.d_input, gr.d_bias.unwrap()]
            }
            Layer::Gcn => {
                let w = weight(p[1]);
                let y = gcn_layer(rec, adj, &x, &w, Some(&bias), opts)?;
                let gr =
                    gcn_layer_backward(rec, adj, in_edges, &x, &w, Some(&bias), opts, &y, &d_out)?;
                vec![gr.d_input, gr.d_weight, gr.d_bias.unwrap()]
            }
            Layer::First => {
                let (w1, w2) = (weight(p[1]), weight(p[2]));
                let y = first_layer(rec, adj, &x, &w1, &w2, Some(&bias), opts)?;
                let (b, ie) = (Some(&bias), in_edges);
                let gr = first_layer_backward(rec, adj, ie, &x, &w1, &w2, b, opts, &y, &d_out)?;
                vec![gr.d_x, gr.d_w_self, gr.d_w_neighbour, gr.d_bias.unwrap()]
            }
        })
    })
    .unwrap()
    .iter()
    .enumerate()
    .map(|(k, t)| {
        let v = t.read_f32(gpu).unwrap();
        // Weight gradients come in W's stored layout.
        let stored_t = k > 0 && t.rank() == 2 && c.transpose_w;
        if stored_t {
            transpose(&v, c.f_out, c.f_in)
        } else {
            v
        }
    })
    .collect()
}

/// Every case, dense and CSR, on both variants: each gradient against FD of the f64 forward.
fn check_layer(layer: Layer, seed0: u64) {
    for (ci, &c) in CASES.iter().enumerate() {
        let mut c = c;
        if layer == Layer::Propagate {
            c.f_out = c.f_in;
        }
        let seed = seed0 + 100 * ci as u64;
        let a = random_graphs(seed, &c);
        let rows = c.g * c.n;
        let round = |v: Vec<f32>| if c.f16_w { round_f16(&v) } else { v };
        let x = random(seed + 1, rows * c.f_in);
        let w1 = round(random(seed + 2, c.f_in * c.f_out));
        let w2 = round(random(seed + 3, c.f_in * c.f_out));
        let bias = random(seed + 4, c.f_out);
        let dy = random(seed + 5, rows * c.f_out);
        let p64 = [to_f64(&x), to_f64(&w1), to_f64(&w2), to_f64(&bias)];
        // The parameters this layer has, each with FD of L = Σ dy·y.
        let slots: &[(usize, &str)] = match layer {
            Layer::Propagate => &[(0, "d_input"), (3, "d_bias")],
            Layer::Gcn => &[(0, "d_input"), (1, "d_weight"), (3, "d_bias")],
            Layer::First => &[
                (0, "d_x"),
                (1, "d_w_self"),
                (2, "d_w_neighbour"),
                (3, "d_b"),
            ],
        };
        let want: Vec<_> = slots
            .iter()
            .map(|&(s, _)| {
                let loss = |v: &[f64]| {
                    let mut p = [&p64[0][..], &p64[1][..], &p64[2][..], &p64[3][..]];
                    p[s] = v;
                    weighted_sum(&forward_f64(layer, &a, &c, p), &dy)
                };
                fd_sampled(&loss, &p64[s], seed + 10 + s as u64)
            })
            .collect();
        let p = [&x[..], &w1[..], &w2[..], &bias[..]];
        let named: Vec<_> = slots.iter().map(|&(_, name)| name).zip(want).collect();
        for variant in VARIANTS {
            check_graph(variant, layer, &a, &c, p, &dy, &named);
        }
    }
}

/// `g == 1` drops the batch dimension, as the forward launchers accept.
fn batched(c: &Case, last: usize) -> Vec<usize> {
    if c.g == 1 {
        vec![c.n, last]
    } else {
        vec![c.g, c.n, last]
    }
}

/// Dense and block-diagonal CSR runs of `layer` on `gpu`, each gradient against `want`.
#[allow(clippy::too_many_arguments)]
fn check_graph(
    variant: Setup,
    layer: Layer,
    a: &[f32],
    c: &Case,
    p: [&[f32]; 4],
    dy: &[f32],
    want: &[(&str, Sampled)],
) {
    let gpu = &gpu_with(variant);
    let dense = Tensor::from_f32(gpu, &batched(c, c.n), a).unwrap();
    let csr = csr_of(gpu, a, c);
    let (rp, ci) = (csr[0].read_u32(gpu).unwrap(), csr[1].read_u32(gpu).unwrap());
    let inv = InEdges::from_csr(gpu, &rp, &ci).unwrap();
    let csr_adj = Adjacency::Csr {
        row_ptr: &csr[0],
        col_idx: &csr[1],
        values: c.weighted.then_some(&csr[2]),
    };
    let runs = [
        ("dense", Adjacency::Dense(&dense), None, batched(c, c.f_in)),
        ("csr", csr_adj, Some(&inv), vec![c.g * c.n, c.f_in]),
    ];
    for (kind, adj, in_edges, shape) in runs {
        let got = device_grads(gpu, layer, &adj, in_edges, c, &shape, p, dy);
        for (g, (name, want)) in got.iter().zip(want) {
            let label = format!("{name} {kind}[{}] {c:?}", variant.name());
            assert_close_at(&label, g, want, TOL);
        }
    }
}

#[test]
fn propagate_backward_matches_finite_differences() {
    check_layer(Layer::Propagate, 7000);
}

#[test]
fn gcn_layer_backward_matches_finite_differences() {
    check_layer(Layer::Gcn, 8000);
}

#[test]
fn first_layer_backward_matches_finite_differences() {
    check_layer(Layer::First, 9000);
}

/// The numpy fixture (scripts/reference/grad_gcn_fixtures.py): analytic gradients of directed
/// graphs, dense and CSR, and of mean pool.
#[test]
fn backward_matches_numpy_fixture() {
    let file = "grad_gcn.json";
    let kinds = [
        ("propagate", Layer::Propagate, &["d_x", "d_bias"][..]),
        ("gcn_layer", Layer::Gcn, &["d_x", "d_w1", "d_bias"]),
        (
            "first_layer",
            Layer::First,
            &["d_x", "d_w1", "d_w2", "d_bias"],
        ),
    ];
    for variant in VARIANTS {
        let gpu = gpu_with(variant);
        for (kind, layer, outputs) in kinds {
            for fx in fixture_cases(file, kind) {
                let dim = |k: &str| fx[k].as_u64().unwrap() as usize;
                let (n, f_in) = (dim("n"), dim("f_in"));
                let c = Case {
                    g: 1,
                    n,
                    f_in,
                    f_out: dim("f_out"),
                    loops: fx["self_loops"].as_bool().unwrap(),
                    ..CASES[1]
                };
                let a = json_f32(&fx, "adjacency");
                let field = |k: &str| fx.get(k).map_or(vec![], |_| json_f32(&fx, k));
                let [x, w1, w2, bias, dy] = ["x", "w1", "w2", "bias", "dy"].map(field);
                let p = [&x[..], &w1[..], &w2[..], &bias[..]];
                let want: Vec<_> = outputs
                    .iter()
                    .map(|&k| (k, every(json_f64(&fx, k))))
                    .collect();
                check_graph(variant, layer, &a, &c, p, &dy, &want);
            }
        }
        for fx in fixture_cases(file, "mean_pool") {
            let s = json_usize(&fx, "shape");
            let (batch, rows, d) = (s[0], s[1], s[2]);
            let mask = fx
                .get("mask")
                .map(|_| Tensor::from_f32(&gpu, &[batch, rows], &json_f32(&fx, "mask")).unwrap());
            let dy = Tensor::from_f32(&gpu, &[batch, d], &json_f32(&fx, "dy")).unwrap();
            let dx = gpu
                .record(|rec| mean_pool_backward(rec, &dy, rows, mask.as_ref()))
                .unwrap();
            let label = format!("{} [{}]", fx["name"], variant.name());
            let want = every(json_f64(&fx, "d_x"));
            assert_close_at(&label, &dx.read_f32(&gpu).unwrap(), &want, TOL);
        }
    }
}

#[track_caller]
fn has(e: &str, parts: &[&str]) {
    assert!(
        parts.iter().all(|p| e.contains(p)),
        "{e:?} lacks one of {parts:?}"
    );
}

fn err<T>(r: Result<T, GpuError>) -> String {
    match r {
        Ok(_) => panic!("bad arguments were accepted"),
        Err(e) => e.to_string(),
    }
}

/// Bad shapes, a CSR graph without in-edges, an activation whose derivative needs the
/// pre-activation and a malformed CSR are errors naming the tensors, not panics.
#[test]
fn backward_rejects_bad_arguments_with_the_sizes_named() {
    let gpu = gpu_with(Variant::Register);
    let up = |shape: &[usize]| {
        Tensor::from_f32(&gpu, shape, &vec![0.0; shape.iter().product()]).unwrap()
    };
    let (a, h, w, b) = (up(&[4, 4]), up(&[4, 3]), up(&[3, 5]), up(&[5]));
    let (y, bad_dy) = (up(&[4, 5]), up(&[4, 6]));
    let dense = Adjacency::Dense(&a);
    let opts = GcnOptions::default();

    let e = err(gpu
        .record(|rec| gcn_layer_backward(rec, &dense, None, &h, &w, Some(&b), opts, &y, &bad_dy)));
    has(&e, &["d_output", "[4, 5]", "[4, 6]"]);
    has(&e, &["grad_gcn.rs"]);
    let e = err(gpu.record(|rec| {
        let silu = GcnOptions {
            activation: Activation::Silu,
            ..opts
        };
        gcn_layer_backward(rec, &dense, None, &h, &w, Some(&b), silu, &y, &y)
    }));
    has(&e, &["Silu", "Activation::None"]);
    let e = err(gpu.record(|rec| {
        first_layer_backward(rec, &dense, None, &h, &w, &up(&[3, 4]), None, opts, &y, &y)
    }));
    has(&e, &["W1", "W2"]);
    let (rp, ci) = ([0u32, 1, 2, 2, 3], [1u32, 0, 2]);
    let row_ptr = Tensor::from_u32(&gpu, &[5], &rp).unwrap();
    let col_idx = Tensor::from_u32(&gpu, &[3], &ci).unwrap();
    let csr = Adjacency::Csr {
        row_ptr: &row_ptr,
        col_idx: &col_idx,
        values: None,
    };
    let e = err(gpu.record(|rec| propagate_backward(rec, &csr, None, None, opts, &h, &h)));
    has(&e, &["in-edges"]);
    let other = InEdges::from_csr(&gpu, &[0, 1, 1], &[0]).unwrap();
    let e = err(gpu.record(|rec| propagate_backward(rec, &csr, Some(&other), None, opts, &h, &h)));
    has(&e, &["n = 4"]);
    let e = err(gpu.record(|rec| propagate_backward(rec, &dense, None, Some(&b), opts, &h, &h)));
    has(&e, &["f = 3", "bias"]);
    let e = err(InEdges::from_csr(&gpu, &[0, 2, 1], &[0, 1]));
    has(&e, &["row_ptr", "nnz = 2"]);
    let e = err(gpu.record(|rec| mean_pool_backward(rec, &up(&[2, 3]), 5, Some(&up(&[2, 4])))));
    has(&e, &["mask", "[2, 5]", "[2, 4]"]);
    let e = err(gpu.record(|rec| mean_pool_backward(rec, &up(&[2, 3, 1]), 5, None)));
    has(&e, &["d_output", "[batch, d]"]);
}
