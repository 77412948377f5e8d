//! Gradients of the topology-map encoder's training path: the activations' backward and the
//! map loss's inner-product decoder against central differences of f64 forwards, and the whole
//! encoder + cross-attention + projector (and its map loss) against float64 finite differences
//! of the independent numpy forward of scripts/reference/map_encoder_grad_reference.py.
mod common;

use common::grad::{central_difference, weighted_sum, FD_STEP};
use common::*;
use navagent_gpu::gpu::kernels::elementwise::activation_backward;
use navagent_gpu::gpu::kernels::map_decoder::{adjacency_loss, MapBlocks};
use navagent_gpu::gpu::kernels::Activation;
use navagent_gpu::gpu::{Gpu, Recorder, Tensor};
use navagent_gpu::model::topo_encoder::training::CompleteAdjacency;
use navagent_gpu::model::topo_encoder::{HostWeights, MapInput, TopoEncoder, TopoEncoderConfig};

/// exp/erf and a few products per element: a few ulps of f32 (GELU's erf_approx is within
/// 1.5e-7 of erf, below that; the reference is `Activation::apply_f64` with an erf to ~1e-15).
const TOL_ACT: f64 = 2e-6;
/// Sums of <= 40 pair terms of f32 dot products of width <= 64: ~1e-6 relative.
const TOL_DECODER: f64 = 1e-5;
/// The whole encoder in f32 (a dozen chained products of width <= 12) against f64.
const TOL_ENCODER: f64 = 1e-4;

fn upload(gpu: &Gpu, shape: &[usize], data: &[f32]) -> Tensor {
    Tensor::from_f32(gpu, shape, data).unwrap()
}

fn read(gpu: &Gpu, t: &Tensor) -> Vec<f32> {
    t.read_f32(gpu).unwrap()
}

#[test]
fn activation_backward_matches_central_differences() {
    let acts = [
        Activation::None,
        Activation::Silu,
        Activation::GeluErf,
        Activation::GeluTanh,
        Activation::Relu,
        Activation::Relu6,
    ];
    for variant in VARIANTS {
        let gpu = gpu_with(variant);
        for (k, act) in acts.into_iter().enumerate() {
            let n = 203;
            // Spread over [-4, 8) so ReLU6's upper kink and GELU's tails are crossed; keep clear
            // of the kinks, where central differences mean nothing.
            let x: Vec<f32> = random(7100 + k as u64, n)
                .iter()
                .map(|v| 6.0 * v + 2.0)
                .map(|v: f32| {
                    if v.abs() < 1e-2 || (v - 6.0).abs() < 1e-2 {
                        v + 0.05
                    } else {
                        v
                    }
                })
                .collect();
            let w = random(7200 + k as u64, n);
            let (tx, tw) = (upload(&gpu, &[n], &x), upload(&gpu, &[n], &w));
            let dx = gpu
                .record(|rec| activation_backward(rec, &tx, &tw, act))
                .unwrap();
            let loss = |xs: &[f64]| {
                let y: Vec<f64> = xs.iter().map(|&v| act.apply_f64(v)).collect();
                weighted_sum(&y, &w)
            };
            let want = central_difference(&loss, &to_f64(&x), FD_STEP);
            let label = format!("activation_backward {act:?} [{}]", variant.name());
            assert_close(&label, &read(&gpu, &dx), &want, TOL_ACT);
        }
    }
}

/// Maps as (nodes, target edges) over stacked rows.
struct Blocks {
    offsets: Vec<usize>,
    /// Per node, its target neighbours (global rows).
    targets: Vec<Vec<usize>>,
}

fn decoder_loss_f64(z: &[f64], d: usize, blocks: &Blocks, weight: f64) -> f64 {
    let s = 1.0 / (d as f64).sqrt();
    let mut loss = 0.0;
    for b in 0..blocks.offsets.len() - 1 {
        let (lo, hi) = (blocks.offsets[b], blocks.offsets[b + 1]);
        let n = hi - lo;
        if n < 2 {
            continue;
        }
        let w = weight / (n * (n - 1)) as f64;
        for i in lo..hi {
            for j in (lo..hi).filter(|&j| j != i) {
                let dot: f64 = (0..d).map(|k| z[i * d + k] * z[j * d + k]).sum();
                let p = 1.0 / (1.0 + (-s * dot).exp());
                let c = blocks.targets[i].contains(&j) as u8 as f64;
                loss += w * (p - c) * (p - c);
            }
        }
    }
    loss
}

#[test]
fn adjacency_loss_matches_central_differences_and_is_deterministic() {
    // A one-node map (no pairs), a map whose targets are all links, odd and wide widths.
    let sizes = [vec![1, 4, 7], vec![3, 2], vec![65]];
    for variant in VARIANTS {
        let gpu = gpu_with(variant);
        for (case, (maps, d)) in sizes.iter().zip([5usize, 16, 64]).enumerate() {
            let mut offsets = vec![0];
            let mut targets = Vec::new();
            let mut next = 1234u64 + case as u64;
            for &n in maps {
                let lo = *offsets.last().unwrap();
                for i in 0..n {
                    let mut row = Vec::new();
                    for j in 0..n {
                        // A symmetric pseudo-random pattern (the kernel never assumes symmetry).
                        next = next.wrapping_mul(6364136223846793005).wrapping_add(1);
                        if j != i && ((i * 7 + j * 7 + (next >> 60) as usize) % 3 == 0 || n == 2) {
                            row.push(lo + j);
                        }
                    }
                    targets.push(row);
                }
                offsets.push(lo + n);
            }
            let nodes = *offsets.last().unwrap();
            let blocks = Blocks { offsets, targets };
            let z: Vec<f32> = random(8100 + case as u64, nodes * d)
                .iter()
                .map(|v| 2.0 * v)
                .collect();
            let map_of: Vec<u32> = (0..maps.len())
                .flat_map(|b| {
                    std::iter::repeat_n(b as u32, blocks.offsets[b + 1] - blocks.offsets[b])
                })
                .collect();
            let mut row_ptr = vec![0u32];
            let mut col = Vec::new();
            for row in &blocks.targets {
                col.extend(row.iter().map(|&j| j as u32));
                row_ptr.push(col.len() as u32);
            }
            let u = |v: &[u32]| Tensor::from_u32(&gpu, &[v.len()], v).unwrap();
            let offsets_u32: Vec<u32> = blocks.offsets.iter().map(|&o| o as u32).collect();
            let (t_map, t_off, t_rp, t_col) = (u(&map_of), u(&offsets_u32), u(&row_ptr), u(&col));
            let mb = MapBlocks {
                map_of: &t_map,
                offsets: &t_off,
                row_ptr: &t_rp,
                col: &t_col,
            };
            let tz = upload(&gpu, &[nodes, d], &z);
            let weight = 0.25;
            let run = || {
                gpu.record(|rec: &mut Recorder| adjacency_loss(rec, &tz, &mb, weight))
                    .unwrap()
            };
            let (row_loss, d_z) = run();
            let label = |what| format!("adjacency_loss case {case} {what} [{}]", variant.name());
            let f = |zs: &[f64]| decoder_loss_f64(zs, d, &blocks, weight as f64);
            let got: f64 = read(&gpu, &row_loss).iter().map(|&v| v as f64).sum();
            let want = f(&to_f64(&z));
            assert!(
                (got - want).abs() <= TOL_DECODER * want.abs(),
                "{}: {got} vs {want}",
                label("loss")
            );
            let want_dz = central_difference(&f, &to_f64(&z), FD_STEP);
            assert_close(&label("d_z"), &read(&gpu, &d_z), &want_dz, TOL_DECODER);
            let (again, _) = run();
            let bits = |t: &Tensor| {
                read(&gpu, t)
                    .iter()
                    .map(|v| v.to_bits())
                    .collect::<Vec<_>>()
            };
            assert_eq!(bits(&again), bits(&row_loss), "{}", label("rerun"));
        }
    }
}

// ---------------------------------------------------------------- whole encoder vs numpy

fn fixture() -> serde_json::Value {
    let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("tests/fixtures/map_encoder_grad.json");
    let doc: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&path).unwrap()).unwrap();
    assert!(
        doc.get("made_by").is_some(),
        "the fixture says how it was made"
    );
    doc
}

fn json_u32(v: &serde_json::Value, key: &str) -> Vec<u32> {
    json_usize(v, key).iter().map(|&x| x as u32).collect()
}

#[test]
fn encoder_gradients_match_numpy_finite_differences() {
    let doc = fixture();
    let cfg = &doc["config"];
    let dim = |k: &str| cfg[k].as_u64().unwrap() as usize;
    let config = TopoEncoderConfig {
        node_features: dim("node_features"),
        hidden: dim("hidden"),
        image_dim: dim("image_dim"),
        attn_dim: dim("attn_dim"),
        projector_hidden: dim("projector_hidden"),
        prefix_tokens: dim("prefix_tokens"),
        llm_hidden: dim("llm_hidden"),
    };
    let host: HostWeights = config
        .tensor_shapes()
        .into_iter()
        .map(|(name, _)| (name.to_string(), json_f32(&doc["weights"], name)))
        .collect();
    let maps = doc["maps"].as_array().unwrap();
    let features: Vec<Vec<f32>> = maps.iter().map(|m| json_f32(m, "features")).collect();
    let csr: Vec<[Vec<u32>; 4]> = maps
        .iter()
        .map(|m| ["row_ptr", "col", "complete_row_ptr", "complete_col"].map(|k| json_u32(m, k)))
        .collect();
    let regions: Vec<Option<Vec<f32>>> = maps
        .iter()
        .map(|m| (!m["regions"].is_null()).then(|| json_f32(m, "regions")))
        .collect();
    let inputs: Vec<MapInput> = (0..maps.len())
        .map(|b| MapInput {
            features: &features[b],
            row_ptr: &csr[b][0],
            col: &csr[b][1],
            regions: regions[b].as_deref(),
        })
        .collect();
    let complete: Vec<CompleteAdjacency> = csr
        .iter()
        .map(|c| CompleteAdjacency {
            row_ptr: &c[2],
            col: &c[3],
        })
        .collect();
    let lambda = doc["map_loss_weight"].as_f64().unwrap() as f32;
    for variant in VARIANTS {
        let gpu = gpu_with(variant);
        let label = |what: &str| format!("encoder {what} [{}]", variant.name());
        let enc = TopoEncoder::from_host(&gpu, config.clone(), &host).unwrap();
        let grads = enc.zeros_like(&gpu).unwrap();
        let mut rec = Recorder::new(&gpu);
        let pass = enc.forward_for_training(&mut rec, &inputs).unwrap();
        let (row_loss, d_z) = enc.map_loss(&mut rec, &pass, &complete, lambda).unwrap();
        let w_prefix = upload(&gpu, pass.prefix.shape(), &json_f32(&doc, "w_prefix"));
        enc.backward(&mut rec, &pass, Some(&w_prefix), Some(&d_z), &grads)
            .unwrap();
        rec.submit();
        assert_close(
            &label("prefix"),
            &read(&gpu, &pass.prefix),
            &json_f64(&doc, "prefix"),
            TOL_ENCODER,
        );
        let got: f64 = read(&gpu, &row_loss).iter().map(|&v| v as f64).sum();
        let want = doc["map_loss"].as_f64().unwrap();
        assert!(
            (got - want).abs() <= TOL_ENCODER * want,
            "{}: {got} vs {want}",
            label("map loss")
        );
        // The same forward as inference.
        let plain = gpu
            .record(|rec| enc.forward(rec, &inputs).map_err(|e| panic!("{e}")))
            .unwrap();
        assert_eq!(
            read(&gpu, &plain),
            read(&gpu, &pass.prefix),
            "{}",
            label("inference forward")
        );
        for (name, g) in &grads {
            assert_close(
                &label(name),
                &read(&gpu, g),
                &json_f64(&doc["grads"], name),
                TOL_ENCODER,
            );
        }
    }
}
