//! Topology-map encoder against an f64 reference of the same equations on random weights,
//! for a batch of maps of different sizes with and without image regions.
mod common;

use common::*;
use navagent_gpu::gpu::Variant;
use navagent_gpu::model::topo_encoder::{HostWeights, MapInput, TopoEncoder, TopoEncoderConfig};

/// f32 through two GCN layers, an attention and two products of width <= 64.
const TOL: f64 = 1e-4;

fn config() -> TopoEncoderConfig {
    TopoEncoderConfig {
        node_features: 9,
        hidden: 16,
        image_dim: 12,
        attn_dim: 8,
        projector_hidden: 20,
        prefix_tokens: 3,
        llm_hidden: 10,
    }
}

fn random_weights(c: &TopoEncoderConfig, seed: u64) -> HostWeights {
    c.tensor_shapes()
        .into_iter()
        .enumerate()
        .map(|(i, (name, shape))| {
            let n: usize = shape.iter().product();
            (
                name.to_string(),
                random(seed + i as u64, n).iter().map(|x| x * 0.5).collect(),
            )
        })
        .collect()
}

struct Map {
    features: Vec<f32>,
    row_ptr: Vec<u32>,
    col: Vec<u32>,
    regions: Option<Vec<f32>>,
}

/// A symmetric graph from an edge list.
fn map(
    nodes: usize,
    edges: &[(u32, u32)],
    regions: Option<usize>,
    c: &TopoEncoderConfig,
    seed: u64,
) -> Map {
    let mut adj = vec![Vec::new(); nodes];
    for &(a, b) in edges {
        adj[a as usize].push(b);
        adj[b as usize].push(a);
    }
    let mut row_ptr = vec![0];
    let mut col = Vec::new();
    for row in &mut adj {
        row.sort();
        col.extend_from_slice(row);
        row_ptr.push(col.len() as u32);
    }
    Map {
        features: random(seed, nodes * c.node_features),
        row_ptr,
        col,
        regions: regions.map(|r| random(seed + 1, r * c.image_dim)),
    }
}

fn mm(a: &[f64], b: &[f64], m: usize, k: usize, n: usize) -> Vec<f64> {
    matmul_f64(a, b, m, k, n)
}

fn reference(c: &TopoEncoderConfig, w: &HostWeights, m: &Map) -> Vec<f64> {
    let g = |name: &str| to_f64(&w[name]);
    let n = m.row_ptr.len() - 1;
    let x = to_f64(&m.features);
    let own = mm(&x, &g("gcn1.w_self"), n, c.node_features, c.hidden);
    let msg = mm(&x, &g("gcn1.w_neighbour"), n, c.node_features, c.hidden);
    let b1 = g("gcn1.bias");
    let neighbours = |i: usize| &m.col[m.row_ptr[i] as usize..m.row_ptr[i + 1] as usize];
    let mut h1 = vec![0.0; n * c.hidden];
    for i in 0..n {
        for f in 0..c.hidden {
            let mut v = own[i * c.hidden + f] + b1[f];
            for &j in neighbours(i) {
                v += msg[j as usize * c.hidden + f];
            }
            h1[i * c.hidden + f] = v.max(0.0);
        }
    }
    let deg: Vec<f64> = (0..n).map(|i| 1.0 + neighbours(i).len() as f64).collect();
    let hw = mm(&h1, &g("gcn2.weight"), n, c.hidden, c.hidden);
    let b2 = g("gcn2.bias");
    let mut h2 = vec![0.0; n * c.hidden];
    for i in 0..n {
        for f in 0..c.hidden {
            let mut v = hw[i * c.hidden + f] / deg[i];
            for &j in neighbours(i) {
                v += hw[j as usize * c.hidden + f] / (deg[i] * deg[j as usize]).sqrt();
            }
            h2[i * c.hidden + f] = (v + b2[f]).max(0.0);
        }
    }
    let pooled: Vec<f64> = (0..c.hidden)
        .map(|f| (0..n).map(|i| h2[i * c.hidden + f]).sum::<f64>() / n as f64)
        .collect();
    let q = mm(&pooled, &g("xattn.w_q"), 1, c.hidden, c.attn_dim);
    let regions = match &m.regions {
        Some(r) => to_f64(r),
        None => g("xattn.no_image_token"),
    };
    let r = regions.len() / c.image_dim;
    let k = mm(&regions, &g("xattn.w_k"), r, c.image_dim, c.attn_dim);
    let v = mm(&regions, &g("xattn.w_v"), r, c.image_dim, c.attn_dim);
    let scores: Vec<f64> = (0..r)
        .map(|j| {
            (0..c.attn_dim)
                .map(|d| q[d] * k[j * c.attn_dim + d])
                .sum::<f64>()
                / (c.attn_dim as f64).sqrt()
        })
        .collect();
    let max = scores.iter().cloned().fold(f64::NEG_INFINITY, f64::max);
    let e: Vec<f64> = scores.iter().map(|s| (s - max).exp()).collect();
    let z: f64 = e.iter().sum();
    let mvec: Vec<f64> = (0..c.attn_dim)
        .map(|d| {
            q[d] + (0..r)
                .map(|j| e[j] / z * v[j * c.attn_dim + d])
                .sum::<f64>()
        })
        .collect();
    let mut hid = mm(
        &mvec,
        &g("proj.fc1.weight"),
        1,
        c.attn_dim,
        c.projector_hidden,
    );
    let pb1 = g("proj.fc1.bias");
    for (i, h) in hid.iter_mut().enumerate() {
        let x = *h + pb1[i];
        *h = 0.5 * x * (1.0 + navagent_gpu::gpu::kernels::erf_f64(x / std::f64::consts::SQRT_2));
    }
    let out_n = c.prefix_tokens * c.llm_hidden;
    let mut out = mm(&hid, &g("proj.fc2.weight"), 1, c.projector_hidden, out_n);
    let pb2 = g("proj.fc2.bias");
    out.iter_mut().zip(&pb2).for_each(|(o, b)| *o += b);
    out
}

fn inputs(maps: &[Map]) -> Vec<MapInput<'_>> {
    maps.iter()
        .map(|m| MapInput {
            features: &m.features,
            row_ptr: &m.row_ptr,
            col: &m.col,
            regions: m.regions.as_deref(),
        })
        .collect()
}

fn test_maps(c: &TopoEncoderConfig) -> Vec<Map> {
    vec![
        map(1, &[], None, c, 10),
        map(5, &[(0, 1), (1, 2), (2, 3), (1, 4)], Some(3), c, 20),
        map(
            7,
            &[(0, 1), (1, 2), (2, 3), (3, 4), (4, 5), (5, 6), (2, 5)],
            None,
            c,
            30,
        ),
        map(4, &[(0, 1), (0, 2), (0, 3)], Some(1), c, 40),
    ]
}

#[test]
fn batched_maps_match_the_f64_reference() {
    let c = config();
    let w = random_weights(&c, 77);
    let maps = test_maps(&c);
    for variant in VARIANTS {
        let gpu = gpu_with(variant);
        let enc = TopoEncoder::from_host(&gpu, c.clone(), &w).unwrap();
        let out = gpu
            .record(|rec| enc.forward(rec, &inputs(&maps)).map_err(|e| panic!("{e}")))
            .unwrap();
        assert_eq!(out.shape(), &[maps.len(), c.prefix_tokens, c.llm_hidden]);
        let got = out.read_f32(&gpu).unwrap();
        let per = c.prefix_tokens * c.llm_hidden;
        for (b, m) in maps.iter().enumerate() {
            let want = reference(&c, &w, m);
            assert_close(
                &format!("map {b} [{}]", variant.name()),
                &got[b * per..(b + 1) * per],
                &want,
                TOL,
            );
        }
    }
}

#[test]
fn a_fresh_encoder_adds_nothing_and_survives_save_and_load() {
    let c = config();
    let gpu = gpu_with(Variant::Register);
    let maps = test_maps(&c);
    let fresh = TopoEncoder::init(&gpu, c.clone(), 5).unwrap();
    let out = gpu
        .record(|rec| {
            fresh
                .forward(rec, &inputs(&maps))
                .map_err(|e| panic!("{e}"))
        })
        .unwrap();
    assert!(
        out.read_f32(&gpu).unwrap().iter().all(|&x| x == 0.0),
        "zero-initialised projector must output zeros"
    );

    let trained = TopoEncoder::from_host(&gpu, c.clone(), &random_weights(&c, 3)).unwrap();
    let dir = std::env::temp_dir().join(format!("topo-enc-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let path = dir.join("map.safetensors");
    trained.save(&gpu, &path).unwrap();
    let loaded = TopoEncoder::load(&gpu, c.clone(), &path).unwrap();
    let a = gpu
        .record(|rec| {
            trained
                .forward(rec, &inputs(&maps))
                .map_err(|e| panic!("{e}"))
        })
        .unwrap();
    let b = gpu
        .record(|rec| {
            loaded
                .forward(rec, &inputs(&maps))
                .map_err(|e| panic!("{e}"))
        })
        .unwrap();
    assert_eq!(a.read_f32(&gpu).unwrap(), b.read_f32(&gpu).unwrap());

    // A file for another architecture is refused with the tensor named.
    let mut other = c.clone();
    other.hidden = 32;
    let err = TopoEncoder::load(&gpu, other, &path)
        .err()
        .expect("shape mismatch must fail")
        .to_string();
    assert!(err.contains("gcn1.w_self") && err.contains("32"), "{err}");
    std::fs::remove_dir_all(&dir).ok();
}
