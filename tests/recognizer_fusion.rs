//! GLIP-style fusion against an f64 reference of the module's equations on random weights: a
//! grid of 2 views x 3 phrases of different lengths, R = 1 and R = 2, one and two heads; the
//! fused region and token features and the scores. Plus save/load and a missing tensor.
mod common;

use common::*;
use navagent_gpu::gpu::Variant;
use navagent_gpu::model::error::ModelError;
use navagent_gpu::model::recognizer::{FusionConfig, FusionHostWeights, GlipFusion};

/// f32 through R rounds of attention, LayerNorm and MLPs of width <= 24.
const TOL: f64 = 2e-4;

fn config(rounds: usize, heads: usize) -> FusionConfig {
    FusionConfig {
        region_dim: 12,
        text_dim: 10,
        hidden: 8,
        heads,
        mlp_hidden: 24,
        rounds,
    }
}

fn random_weights(c: &FusionConfig, seed: u64) -> FusionHostWeights {
    c.tensor_shapes()
        .into_iter()
        .enumerate()
        .map(|(i, (name, shape))| {
            let n: usize = shape.iter().product();
            let mut v: Vec<f32> = random(seed + i as u64, n).iter().map(|x| x * 0.6).collect();
            if name.ends_with("ln1.weight") || name.ends_with("ln2.weight") {
                v.iter_mut().for_each(|x| *x += 1.0);
            }
            (name, v)
        })
        .collect()
}

type M = Vec<f64>;

fn lin(x: &M, rows: usize, w: &FusionHostWeights, wn: &str, bn: Option<&str>, k: usize) -> M {
    let wv = to_f64(&w[wn]);
    let n = wv.len() / k;
    let mut y = matmul_f64(x, &wv, rows, k, n);
    if let Some(b) = bn {
        let bv = to_f64(&w[b]);
        for r in 0..rows {
            for j in 0..n {
                y[r * n + j] += bv[j];
            }
        }
    }
    y
}

/// Multi-head softmax(q kᵀ/√d) v over the first `kv_len` keys.
fn attend(q: &M, lq: usize, k: &M, v: &M, kv_len: usize, hidden: usize, heads: usize) -> M {
    let d = hidden / heads;
    let mut out = vec![0.0; lq * hidden];
    for h in 0..heads {
        for i in 0..lq {
            let s: Vec<f64> = (0..kv_len)
                .map(|j| {
                    (0..d)
                        .map(|t| q[i * hidden + h * d + t] * k[j * hidden + h * d + t])
                        .sum::<f64>()
                        / (d as f64).sqrt()
                })
                .collect();
            let mx = s.iter().cloned().fold(f64::NEG_INFINITY, f64::max);
            let e: Vec<f64> = s.iter().map(|x| (x - mx).exp()).collect();
            let z: f64 = e.iter().sum();
            for j in 0..kv_len {
                for t in 0..d {
                    out[i * hidden + h * d + t] += e[j] / z * v[j * hidden + h * d + t];
                }
            }
        }
    }
    out
}

fn layer_norm(x: &M, rows: usize, w: &FusionHostWeights, p: &str) -> M {
    let (g, b) = (
        to_f64(&w[&format!("{p}.weight")]),
        to_f64(&w[&format!("{p}.bias")]),
    );
    let d = g.len();
    let mut y = x.clone();
    for r in 0..rows {
        let row = &x[r * d..][..d];
        let mean = row.iter().sum::<f64>() / d as f64;
        let var = row.iter().map(|v| (v - mean) * (v - mean)).sum::<f64>() / d as f64;
        for j in 0..d {
            y[r * d + j] = (row[j] - mean) / (var + 1e-12).sqrt() * g[j] + b[j];
        }
    }
    y
}

fn gelu(x: f64) -> f64 {
    navagent_gpu::gpu::kernels::Activation::GeluErf.apply_f64(x)
}

fn layer(x: &M, rows: usize, c: &FusionConfig, w: &FusionHostWeights, p: &str) -> M {
    let h = c.hidden;
    let n = |t: &str| format!("{p}.{t}");
    let q = lin(x, rows, w, &n("attn.w_q"), Some(&n("attn.b_q")), h);
    let k = lin(x, rows, w, &n("attn.w_k"), Some(&n("attn.b_k")), h);
    let v = lin(x, rows, w, &n("attn.w_v"), Some(&n("attn.b_v")), h);
    let a = attend(&q, rows, &k, &v, rows, h, c.heads);
    let a = lin(&a, rows, w, &n("attn.w_o"), Some(&n("attn.b_o")), h);
    let s: M = x.iter().zip(&a).map(|(x, a)| x + a).collect();
    let x1 = layer_norm(&s, rows, w, &n("ln1"));
    let f: M = lin(
        &x1,
        rows,
        w,
        &n("mlp.fc1.weight"),
        Some(&n("mlp.fc1.bias")),
        h,
    )
    .into_iter()
    .map(gelu)
    .collect();
    let f = lin(
        &f,
        rows,
        w,
        &n("mlp.fc2.weight"),
        Some(&n("mlp.fc2.bias")),
        c.mlp_hidden,
    );
    let s: M = x1.iter().zip(&f).map(|(x, f)| x + f).collect();
    layer_norm(&s, rows, w, &n("ln2"))
}

/// (fused regions [n, hidden], fused tokens [t, hidden], score) for one (view, phrase) pair.
fn reference(c: &FusionConfig, w: &FusionHostWeights, view: &[f32], phrase: &[f32]) -> (M, M, f64) {
    let (h, n, t) = (
        c.hidden,
        view.len() / c.region_dim,
        phrase.len() / c.text_dim,
    );
    let mut o = lin(
        &to_f64(view),
        n,
        w,
        "proj.region.weight",
        Some("proj.region.bias"),
        c.region_dim,
    );
    let mut b = lin(
        &to_f64(phrase),
        t,
        w,
        "proj.text.weight",
        Some("proj.text.bias"),
        c.text_dim,
    );
    for r in 0..c.rounds {
        let g = |s: &str, m: &str| format!("round{r}.{s}.{m}");
        let q = lin(&o, n, w, &g("region_from_text", "w_q"), None, h);
        let k = lin(&b, t, w, &g("region_from_text", "w_k"), None, h);
        let v = lin(&b, t, w, &g("region_from_text", "w_v"), None, h);
        let o_tilde = attend(&q, n, &k, &v, t, h, c.heads);
        let q = lin(&b, t, w, &g("text_from_region", "w_q"), None, h);
        let k = lin(&o, n, w, &g("text_from_region", "w_k"), None, h);
        let v = lin(&o, n, w, &g("text_from_region", "w_v"), None, h);
        let b_tilde = attend(&q, t, &k, &v, n, h, c.heads);
        let os: M = o.iter().zip(&o_tilde).map(|(a, b)| a + b).collect();
        let bs: M = b.iter().zip(&b_tilde).map(|(a, b)| a + b).collect();
        o = layer(&os, n, c, w, &format!("round{r}.region_layer"));
        b = layer(&bs, t, c, w, &format!("round{r}.text_layer"));
    }
    let p: Vec<f64> = (0..h)
        .map(|j| (0..t).map(|i| b[i * h + j]).sum::<f64>() / t as f64)
        .collect();
    let best = (0..n)
        .map(|i| (0..h).map(|j| o[i * h + j] * p[j]).sum::<f64>() / (h as f64).sqrt())
        .fold(f64::NEG_INFINITY, f64::max);
    let (scale, bias) = (
        w["score.logit_scale"][0] as f64,
        w["score.logit_bias"][0] as f64,
    );
    let score = 1.0 / (1.0 + (-(scale * best + bias)).exp());
    (o, b, score)
}

#[test]
fn fusion_matches_f64_reference() {
    for variant in VARIANTS {
        let gpu = gpu_with(variant);
        for (case, (rounds, heads)) in [(1, 1), (2, 2)].into_iter().enumerate() {
            let c = config(rounds, heads);
            let w = random_weights(&c, 100 + 50 * case as u64);
            let model = GlipFusion::from_host(&gpu, c.clone(), &w, "test".as_ref()).unwrap();
            let regions = 5;
            let views: Vec<Vec<f32>> = (0..2)
                .map(|v| random(7 + v, regions * c.region_dim))
                .collect();
            let lens = [3usize, 1, 6];
            let phrases: Vec<Vec<f32>> = lens
                .iter()
                .enumerate()
                .map(|(l, &t)| random(20 + l as u64, t * c.text_dim))
                .collect();
            let vr: Vec<&[f32]> = views.iter().map(|v| v.as_slice()).collect();
            let pr: Vec<&[f32]> = phrases.iter().map(|v| v.as_slice()).collect();
            let out = model.forward(&gpu, &vr, &pr).unwrap();
            let got_o = out.regions.read_f32(&gpu).unwrap();
            let got_t = out.tokens.read_f32(&gpu).unwrap();
            let t_max = *lens.iter().max().unwrap();
            let mut scores = Vec::new();
            for (v, view) in views.iter().enumerate() {
                for (l, phrase) in phrases.iter().enumerate() {
                    let (o, b, s) = reference(&c, &w, view, phrase);
                    let batch = v * phrases.len() + l;
                    let what = format!(
                        "{} R={rounds} heads={heads} view {v} phrase {l}",
                        variant.name()
                    );
                    let go = &got_o[batch * regions * c.hidden..][..regions * c.hidden];
                    assert_close(&format!("{what}: fused regions"), go, &o, TOL);
                    let gt = &got_t[batch * t_max * c.hidden..][..lens[l] * c.hidden];
                    assert_close(&format!("{what}: fused tokens"), gt, &b, TOL);
                    let gs = out.scores[v][l];
                    assert!((gs as f64 - s).abs() < 1e-4, "{what}: score {gs} want {s}");
                    scores.push(s);
                }
            }
            // The grid is not degenerate: pairs score differently.
            let spread = scores.iter().cloned().fold(0.0, f64::max)
                - scores.iter().cloned().fold(1.0, f64::min);
            assert!(spread > 1e-3, "scores all alike: {scores:?}");
        }
    }
}

#[test]
fn save_load_round_trip_and_missing_tensor_is_named() {
    let gpu = gpu_with(Variant::Register);
    let c = config(2, 2);
    let model = GlipFusion::init(&gpu, c.clone(), 5).unwrap();
    let dir = std::env::temp_dir().join(format!("recognizer_fusion_{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let path = dir.join("fusion.safetensors");
    model.save(&gpu, &path).unwrap();
    let loaded = GlipFusion::load(&gpu, c.clone(), &path).unwrap();
    let view = random(1, 4 * c.region_dim);
    let phrase = random(2, 3 * c.text_dim);
    let a = model.forward(&gpu, &[&view], &[&phrase]).unwrap();
    let b = loaded.forward(&gpu, &[&view], &[&phrase]).unwrap();
    assert_eq!(a.scores, b.scores);

    // Drop one tensor: the error names the file and the tensor.
    let mut host = GlipFusion::init_host(&c, 5);
    host.remove("round1.text_layer.mlp.fc2.weight");
    let bytes: Vec<(String, Vec<usize>, Vec<u8>)> = c
        .tensor_shapes()
        .into_iter()
        .filter_map(|(n, s)| {
            host.get(&n)
                .map(|v| (n, s, bytemuck::cast_slice(v).to_vec()))
        })
        .collect();
    let views: Vec<(String, safetensors::tensor::TensorView)> = bytes
        .iter()
        .map(|(n, s, b)| {
            (
                n.clone(),
                safetensors::tensor::TensorView::new(safetensors::Dtype::F32, s.clone(), b)
                    .unwrap(),
            )
        })
        .collect();
    let broken = dir.join("fusion_missing.safetensors");
    safetensors::tensor::serialize_to_file(views, None, &broken).unwrap();
    match GlipFusion::load(&gpu, c, &broken) {
        Err(e @ ModelError::MissingTensor { .. }) => {
            let msg = e.to_string();
            assert!(msg.contains("round1.text_layer.mlp.fc2.weight"), "{msg}");
            assert!(msg.contains("fusion_missing.safetensors"), "{msg}");
        }
        Err(e) => panic!("wrong error: {e}"),
        Ok(_) => panic!("a file without round1.text_layer.mlp.fc2.weight loaded"),
    }
}
