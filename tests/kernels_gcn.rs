//! GCN propagation and layers (dense and CSR adjacency, with and without self-loops, batched
//! dense graphs, the paper's first layer) against f64 references on seeded random graphs; both
//! matmul variants underneath.
mod common;

use common::*;
use navagent_gpu::gpu::kernels::gcn::{
    first_layer, gcn_layer, inv_sqrt_degree, propagate, Adjacency, GcnOptions,
};
use navagent_gpu::gpu::kernels::Activation;
use navagent_gpu::gpu::{Gpu, Tensor, Variant};
use navagent_gpu::rng::SplitMix64;

/// f32 sums over <= 70 neighbours and matmuls over <= 33 features of values in [-1, 1)
/// stay near 1e-6 relative.
const TOL_F32: f64 = 2e-5;
/// f16 W is compared against the f16-rounded reference, leaving only f32 accumulation error.
const TOL_F16: f64 = 2e-5;

/// A random symmetric weighted adjacency [g, n, n] with no self-loops; node n-1 of every
/// graph is isolated when n > 2, so the zero-degree rule is exercised.
fn random_graphs(seed: u64, g: usize, n: usize, weighted: bool) -> Vec<f32> {
    let mut rng = SplitMix64::new(seed);
    let mut a = vec![0.0f32; g * n * n];
    for z in 0..g {
        for i in 0..n {
            for j in 0..i {
                if n > 2 && (i == n - 1 || j == n - 1) {
                    continue;
                }
                if rng.next_f64() < 0.35 {
                    let w = if weighted {
                        rng.uniform(0.25, 2.0) as f32
                    } else {
                        1.0
                    };
                    a[z * n * n + i * n + j] = w;
                    a[z * n * n + j * n + i] = w;
                }
            }
        }
    }
    a
}

/// D^-1/2 (A + I?) D^-1/2 H for each graph, in f64.
fn propagate_f64(a: &[f32], h: &[f32], g: usize, n: usize, f: usize, loops: bool) -> Vec<f64> {
    let mut out = vec![0.0; g * n * f];
    for z in 0..g {
        let ahat =
            |i: usize, j: usize| a[z * n * n + i * n + j] as f64 + (loops && i == j) as u8 as f64;
        let dinv: Vec<f64> = (0..n)
            .map(|i| {
                let d: f64 = (0..n).map(|j| ahat(i, j)).sum();
                if d > 0.0 {
                    1.0 / d.sqrt()
                } else {
                    0.0
                }
            })
            .collect();
        for i in 0..n {
            for j in 0..n {
                let c = dinv[i] * ahat(i, j) * dinv[j];
                for t in 0..f {
                    out[(z * n + i) * f + t] += c * h[(z * n + j) * f + t] as f64;
                }
            }
        }
    }
    out
}

/// Rows of a row-major [r, k] times W [k, m] for a stack of graphs.
fn times_w(x: &[f64], w: &[f32], k: usize, m: usize) -> Vec<f64> {
    let rows = x.len() / k;
    matmul_f64(x, &to_f64(w), rows, k, m)
}

fn csr_of(a: &[f32], n: usize) -> (Vec<u32>, Vec<u32>, Vec<f32>) {
    let (mut rp, mut ci, mut vals) = (vec![0u32], Vec::new(), Vec::new());
    for i in 0..n {
        for j in 0..n {
            if a[i * n + j] != 0.0 {
                ci.push(j as u32);
                vals.push(a[i * n + j]);
            }
        }
        rp.push(ci.len() as u32);
    }
    (rp, ci, vals)
}

struct DeviceGraph {
    dense: Tensor,
    row_ptr: Tensor,
    col_idx: Tensor,
    values: Tensor,
}

impl DeviceGraph {
    fn new(gpu: &Gpu, a: &[f32], g: usize, n: usize) -> Self {
        let dense_shape: Vec<usize> = if g == 1 { vec![n, n] } else { vec![g, n, n] };
        // CSR only for the first graph (a batch of graphs is a block-diagonal CSR).
        let (rp, ci, vals) = csr_of(&a[..n * n], n);
        DeviceGraph {
            dense: Tensor::from_f32(gpu, &dense_shape, a).unwrap(),
            row_ptr: Tensor::from_u32(gpu, &[n + 1], &rp).unwrap(),
            col_idx: Tensor::from_u32(gpu, &[ci.len()], &ci).unwrap(),
            values: Tensor::from_f32(gpu, &[vals.len()], &vals).unwrap(),
        }
    }
    fn csr(&self, weighted: bool) -> Adjacency<'_> {
        Adjacency::Csr {
            row_ptr: &self.row_ptr,
            col_idx: &self.col_idx,
            values: weighted.then_some(&self.values),
        }
    }
}

fn features_shape(g: usize, n: usize, f: usize) -> Vec<usize> {
    if g == 1 {
        vec![n, f]
    } else {
        vec![g, n, f]
    }
}

const GRAPHS: &[(usize, usize, usize)] = &[
    // (graphs, nodes, features)
    (1, 1, 1),
    (1, 2, 3),
    (1, 5, 4),
    (1, 17, 9),
    (3, 6, 5),
    (1, 70, 33),
];

#[test]
fn propagation_matches_reference_dense_and_csr() {
    let mut seed = 300;
    for variant in VARIANTS {
        let gpu = gpu_with(variant);
        for &(g, n, f) in GRAPHS {
            for weighted in [false, true] {
                seed += 10;
                let a = random_graphs(seed, g, n, weighted);
                let h = random(seed + 1, g * n * f);
                let dg = DeviceGraph::new(&gpu, &a, g, n);
                let th = Tensor::from_f32(&gpu, &features_shape(g, n, f), &h).unwrap();
                for loops in [false, true] {
                    let opts = GcnOptions {
                        add_self_loops: loops,
                        ..Default::default()
                    };
                    let want = propagate_f64(&a, &h, g, n, f, loops);
                    let label = format!(
                        "propagate[{}] g {g} n {n} f {f} weighted {weighted} self_loops {loops}",
                        variant.name()
                    );
                    let out = gpu
                        .record(|rec| propagate(rec, &Adjacency::Dense(&dg.dense), &th, None, opts))
                        .unwrap();
                    assert_close(
                        &format!("{label} dense"),
                        &out.read_f32(&gpu).unwrap(),
                        &want,
                        TOL_F32,
                    );
                    // CSR of the first graph against the first graph's rows.
                    let th1 = Tensor::from_f32(&gpu, &[n, f], &h[..n * f]).unwrap();
                    let out = gpu
                        .record(|rec| propagate(rec, &dg.csr(weighted), &th1, None, opts))
                        .unwrap();
                    assert_close(
                        &format!("{label} csr"),
                        &out.read_f32(&gpu).unwrap(),
                        &want[..n * f],
                        TOL_F32,
                    );
                    // Unweighted CSR without values equals the 0/1 dense graph.
                    if !weighted {
                        let dinv = gpu
                            .record(|rec| inv_sqrt_degree(rec, &dg.csr(false), loops))
                            .unwrap()
                            .read_f32(&gpu)
                            .unwrap();
                        let want_dinv: Vec<f64> = (0..n)
                            .map(|i| {
                                let d = (0..n).map(|j| a[i * n + j] as f64).sum::<f64>()
                                    + loops as u8 as f64;
                                if d > 0.0 {
                                    1.0 / d.sqrt()
                                } else {
                                    0.0
                                }
                            })
                            .collect();
                        if want_dinv.iter().any(|&x| x != 0.0) {
                            assert_close(&format!("{label} dinv"), &dinv, &want_dinv, TOL_F32);
                        } else {
                            assert!(dinv.iter().all(|&x| x == 0.0), "{label}: dinv {dinv:?}");
                        }
                    }
                }
            }
        }
    }
}

#[test]
fn gcn_layer_matches_reference() {
    let mut seed = 900;
    for variant in VARIANTS {
        let gpu = gpu_with(variant);
        for &(g, n, f_in) in GRAPHS {
            // f_out below and above f_in exercise both multiplication orders.
            for f_out in [1.max(f_in / 2), f_in + 3] {
                for (transpose_w, f16_w) in [(false, false), (true, true), (true, false)] {
                    seed += 10;
                    let a = random_graphs(seed, g, n, true);
                    let h = random(seed + 1, g * n * f_in);
                    let mut w = random(seed + 2, f_in * f_out); // logical [f_in, f_out]
                    if f16_w {
                        w = round_f16(&w);
                    }
                    let bias = random(seed + 3, f_out);
                    let act = Activation::Relu;
                    let prop = propagate_f64(&a, &h, g, n, f_in, true);
                    let mut want = times_w(&prop, &w, f_in, f_out);
                    for (i, v) in want.iter_mut().enumerate() {
                        *v = act.apply_f64(*v + bias[i % f_out] as f64);
                    }
                    let (w_dev, w_shape) = if transpose_w {
                        (transpose(&w, f_in, f_out), [f_out, f_in])
                    } else {
                        (w.clone(), [f_in, f_out])
                    };
                    let tw = if f16_w {
                        Tensor::from_f32_as_f16(&gpu, &w_shape, &w_dev)
                    } else {
                        Tensor::from_f32(&gpu, &w_shape, &w_dev)
                    }
                    .unwrap();
                    let tb = Tensor::from_f32(&gpu, &[f_out], &bias).unwrap();
                    let dg = DeviceGraph::new(&gpu, &a, g, n);
                    let th = Tensor::from_f32(&gpu, &features_shape(g, n, f_in), &h).unwrap();
                    let opts = GcnOptions {
                        add_self_loops: true,
                        activation: act,
                        transpose_w,
                    };
                    let out = gpu
                        .record(|rec| {
                            gcn_layer(rec, &Adjacency::Dense(&dg.dense), &th, &tw, Some(&tb), opts)
                        })
                        .unwrap();
                    assert_eq!(out.shape(), features_shape(g, n, f_out).as_slice());
                    let label = format!(
                        "gcn_layer[{}] g {g} n {n} f_in {f_in} f_out {f_out} transpose_w {transpose_w} f16 {f16_w}",
                        variant.name()
                    );
                    let tol = if f16_w { TOL_F16 } else { TOL_F32 };
                    assert_close(&label, &out.read_f32(&gpu).unwrap(), &want, tol);
                }
            }
        }
    }
}

#[test]
fn first_layer_matches_reference_dense_and_csr() {
    let mut seed = 1500;
    for variant in VARIANTS {
        let gpu = gpu_with(variant);
        for &(g, n, f_in) in GRAPHS {
            for loops in [false, true] {
                seed += 10;
                let f_out = f_in + 2;
                let a = random_graphs(seed, g, n, true);
                let x = random(seed + 1, g * n * f_in);
                let w1 = random(seed + 2, f_in * f_out);
                let w2 = random(seed + 3, f_in * f_out);
                let bias = random(seed + 4, f_out);
                let act = Activation::Silu;
                let own = times_w(&to_f64(&x), &w1, f_in, f_out);
                let msg = times_w(&to_f64(&x), &w2, f_in, f_out);
                let mut want = vec![0.0; g * n * f_out];
                for z in 0..g {
                    for i in 0..n {
                        for t in 0..f_out {
                            let mut s = own[(z * n + i) * f_out + t] + bias[t] as f64;
                            for j in 0..n {
                                let aij = a[z * n * n + i * n + j] as f64
                                    + (loops && i == j) as u8 as f64;
                                s += aij * msg[(z * n + j) * f_out + t];
                            }
                            want[(z * n + i) * f_out + t] = act.apply_f64(s);
                        }
                    }
                }
                let dg = DeviceGraph::new(&gpu, &a, g, n);
                let tx = Tensor::from_f32(&gpu, &features_shape(g, n, f_in), &x).unwrap();
                let tw1 = Tensor::from_f32(&gpu, &[f_in, f_out], &w1).unwrap();
                let tw2 = Tensor::from_f32(&gpu, &[f_in, f_out], &w2).unwrap();
                let tb = Tensor::from_f32(&gpu, &[f_out], &bias).unwrap();
                let opts = GcnOptions {
                    add_self_loops: loops,
                    activation: act,
                    transpose_w: false,
                };
                let label = format!(
                    "first_layer[{}] g {g} n {n} f_in {f_in} self_loops {loops}",
                    variant.name()
                );
                let out = gpu
                    .record(|rec| {
                        first_layer(
                            rec,
                            &Adjacency::Dense(&dg.dense),
                            &tx,
                            &tw1,
                            &tw2,
                            Some(&tb),
                            opts,
                        )
                    })
                    .unwrap();
                assert_close(
                    &format!("{label} dense"),
                    &out.read_f32(&gpu).unwrap(),
                    &want,
                    TOL_F32,
                );
                let tx1 = Tensor::from_f32(&gpu, &[n, f_in], &x[..n * f_in]).unwrap();
                let out = gpu
                    .record(|rec| {
                        first_layer(rec, &dg.csr(true), &tx1, &tw1, &tw2, Some(&tb), opts)
                    })
                    .unwrap();
                assert_close(
                    &format!("{label} csr"),
                    &out.read_f32(&gpu).unwrap(),
                    &want[..n * f_out],
                    TOL_F32,
                );
            }
        }
    }
}

#[test]
fn gcn_rejects_mismatched_shapes_with_the_sizes_named() {
    let gpu = gpu_with(Variant::Register);
    let a = Tensor::from_f32(&gpu, &[4, 4], &[0.0; 16]).unwrap();
    let h = Tensor::from_f32(&gpu, &[5, 3], &[0.0; 15]).unwrap();
    let err = gpu
        .record(|rec| propagate(rec, &Adjacency::Dense(&a), &h, None, GcnOptions::default()))
        .unwrap_err()
        .to_string();
    assert!(err.contains("n = 4") && err.contains("[5, 3]"), "{err}");
    assert!(err.contains("kernels_gcn.rs"), "{err}");
    let h = Tensor::from_f32(&gpu, &[4, 3], &[0.0; 12]).unwrap();
    let w = Tensor::from_f32(&gpu, &[2, 6], &[0.0; 12]).unwrap();
    let err = gpu
        .record(|rec| {
            gcn_layer(
                rec,
                &Adjacency::Dense(&a),
                &h,
                &w,
                None,
                GcnOptions::default(),
            )
        })
        .unwrap_err()
        .to_string();
    assert!(err.contains("f_in = 3") && err.contains("not 2"), "{err}");
}

/// The numpy fixture (scripts/reference/attention_gcn_lora_fixtures.py), dense and CSR.
#[test]
fn gcn_matches_numpy_fixture() {
    let text = std::fs::read_to_string(concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/tests/fixtures/attention_gcn_lora.json"
    ))
    .unwrap();
    let doc: serde_json::Value = serde_json::from_str(&text).unwrap();
    assert!(doc["made_by"].as_str().unwrap().contains("numpy"));
    let fx = &doc["gcn"];
    let dim = |k: &str| fx[k].as_u64().unwrap() as usize;
    let (n, f_in, f_out) = (dim("n"), dim("f_in"), dim("f_out"));
    for variant in VARIANTS {
        let gpu = gpu_with(variant);
        let up =
            |k: &str, shape: &[usize]| Tensor::from_f32(&gpu, shape, &json_f32(fx, k)).unwrap();
        let dense = up("adjacency", &[n, n]);
        let nnz = json_usize(fx, "col_idx").len();
        let as_u32 =
            |k: &str| -> Vec<u32> { json_usize(fx, k).iter().map(|&x| x as u32).collect() };
        let row_ptr = Tensor::from_u32(&gpu, &[n + 1], &as_u32("row_ptr")).unwrap();
        let col_idx = Tensor::from_u32(&gpu, &[nnz], &as_u32("col_idx")).unwrap();
        let values = up("values", &[nnz]);
        let (h, w, w1, w2) = (
            up("h", &[n, f_in]),
            up("w", &[f_in, f_out]),
            up("w1", &[f_in, f_out]),
            up("w2", &[f_in, f_out]),
        );
        let bias = up("bias", &[f_out]);
        let relu = GcnOptions {
            add_self_loops: true,
            activation: Activation::Relu,
            transpose_w: false,
        };
        let csr = Adjacency::Csr {
            row_ptr: &row_ptr,
            col_idx: &col_idx,
            values: Some(&values),
        };
        for (name, adj) in [("dense", Adjacency::Dense(&dense)), ("csr", csr)] {
            let label = |what: &str| format!("gcn fixture {what} {name}[{}]", variant.name());
            let out = gpu
                .record(|rec| gcn_layer(rec, &adj, &h, &w, Some(&bias), relu))
                .unwrap();
            assert_close(
                &label("layer"),
                &out.read_f32(&gpu).unwrap(),
                &json_f64(fx, "gcn_layer_self_loops_relu"),
                TOL_F32,
            );
            let out = gpu
                .record(|rec| propagate(rec, &adj, &h, None, GcnOptions::default()))
                .unwrap();
            assert_close(
                &label("propagate"),
                &out.read_f32(&gpu).unwrap(),
                &json_f64(fx, "propagate_no_self_loops"),
                TOL_F32,
            );
            let first = GcnOptions {
                add_self_loops: false,
                ..relu
            };
            let out = gpu
                .record(|rec| first_layer(rec, &adj, &h, &w1, &w2, Some(&bias), first))
                .unwrap();
            assert_close(
                &label("first layer"),
                &out.read_f32(&gpu).unwrap(),
                &json_f64(fx, "first_layer_relu"),
                TOL_F32,
            );
        }
    }
}
