//! EfficientNet-Lite0 with the real ImageNet weights on real photographs (scikit-image's data
//! photos) against tests/fixtures/efficientnet_reference.json, which the float64 numpy forward
//! pass scripts/reference/efficientnet_reference.py wrote. Needs weights/fetch_efficientnet.sh
//! to have run (CI runs it first); without its files these tests fail and say so.
mod common;

use std::path::PathBuf;
use std::sync::OnceLock;

use common::*;
use navagent_gpu::gpu::Variant;
use navagent_gpu::model::efficientnet::{load_image, top_k, EfficientNetLite0, NUM_CLASSES};
use navagent_gpu::model::loaders::torch_pth::{TorchCheckpoint, TorchTensor};

/// The bar for probabilities: f32 on the device against the float64 reference.
const PROB_TOL: f64 = 1e-3;
/// Logits and features go through 16 MBConv blocks in f32 (k up to 1152): measured 1.6e-7
/// relative on lavapipe; 1e-4 leaves room for other adapters' fma and reduction order.
const FEATURE_TOL: f64 = 1e-4;

fn cache_dir() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("weights/cache/efficientnet")
}

fn weights_path() -> PathBuf {
    // Fetched on first use (weights/fetch_efficientnet.sh), as on a fresh clone.
    fetched(
        "weights/cache/efficientnet/images/coffee.png",
        "fetch_efficientnet.sh",
    );
    fetched(
        "weights/cache/efficientnet/efficientnet-lite0-57934424.pth",
        "fetch_efficientnet.sh",
    )
}

fn checkpoint() -> &'static TorchCheckpoint {
    static CKPT: OnceLock<TorchCheckpoint> = OnceLock::new();
    CKPT.get_or_init(|| TorchCheckpoint::open(&weights_path()).unwrap_or_else(|e| panic!("{e}")))
}

fn model() -> &'static EfficientNetLite0 {
    static MODEL: OnceLock<EfficientNetLite0> = OnceLock::new();
    MODEL.get_or_init(|| {
        let gpu = gpu_with(Variant::Register);
        EfficientNetLite0::from_checkpoint(&gpu, checkpoint()).unwrap_or_else(|e| panic!("{e}"))
    })
}

fn photos() -> Vec<(serde_json::Value, Vec<f32>)> {
    weights_path(); // fails with the fetch instruction when the cache is empty
    fixture_cases("efficientnet_reference.json", "photo")
        .into_iter()
        .map(|case| {
            let name = case["name"].as_str().unwrap().to_string();
            let img = load_image(&cache_dir().join("images").join(&name))
                .unwrap_or_else(|e| panic!("{e}"));
            (case, img)
        })
        .collect()
}

#[test]
fn checkpoint_reader_applies_strides() {
    let ckpt = checkpoint();
    assert_eq!(ckpt.len(), 296, "state dict entries");
    // Stored channels-last (strides (1, 32, 288, 96)): the logical OIHW element [o, i, y, x]
    // must come back at ((o*3 + i)*3 + y)*3 + x. Values printed by the reference script's
    // reader (numpy as_strided over the same storages).
    let stem = ckpt.get("_conv_stem.weight").unwrap();
    assert_eq!(stem.shape, [32, 3, 3, 3]);
    let at = |o: usize, i: usize, y: usize, x: usize| stem.data[((o * 3 + i) * 3 + y) * 3 + x];
    assert_eq!(at(0, 0, 0, 1) as f64, -1.3087704181671143);
    assert_eq!(at(5, 1, 2, 0) as f64, 0.06300771236419678);
    let fc = ckpt.get("_fc.weight").unwrap(); // strides (1, 1000): stored transposed
    assert_eq!(fc.shape, [1000, 1280]);
    assert_eq!(fc.data[3 * 1280 + 7] as f64, -0.047977715730667114);
    assert_eq!(fc.data[999 * 1280 + 1279] as f64, 0.04085797071456909);
    assert_eq!(
        ckpt.get("_bn0.num_batches_tracked").unwrap().shape,
        Vec::<usize>::new()
    );
}

#[test]
fn top5_matches_the_float64_reference() {
    let photos = photos();
    let images: Vec<Vec<f32>> = photos.iter().map(|(_, x)| x.clone()).collect();
    let started = std::time::Instant::now();
    let probs = model().classify(&images).unwrap();
    eprintln!(
        "{} photos classified in {:.2?}",
        images.len(),
        started.elapsed()
    );
    for ((case, _), p) in photos.iter().zip(&probs) {
        let name = case["name"].as_str().unwrap();
        assert_eq!(p.len(), NUM_CLASSES);
        let want_idx = json_usize(case, "top5_index");
        let want_prob = json_f64(case, "top5_prob");
        let got = top_k(p, 5);
        eprintln!("{name}: got {got:?}\n    want {want_idx:?} {want_prob:?}");
        assert_eq!(
            got[0].0, want_idx[0],
            "{name}: top-1 class differs from the reference"
        );
        for (&i, &w) in want_idx.iter().zip(&want_prob) {
            let d = (p[i] as f64 - w).abs();
            assert!(
                d <= PROB_TOL,
                "{name}: class {i} probability {} vs reference {w} (|diff| {d:.2e})",
                p[i]
            );
        }
        let sum: f64 = p.iter().map(|&v| v as f64).sum();
        assert!(
            (sum - 1.0).abs() < 1e-4,
            "{name}: probabilities sum to {sum}"
        );
    }
}

#[test]
fn logits_and_region_features_match_the_reference() {
    let photos = photos();
    let m = model();
    let gpu = m.gpu().clone();
    // The astronaut (512x512: crop 448, exactly 2:1 down to 224) resizes to the same u8
    // pixels in f32 (image crate) and f64 (reference). Photos with a non-integer ratio differ
    // by one u8 step in a few pixels, which moves features ~2e-3 relative (probabilities
    // only ~1e-5, inside PROB_TOL above).
    let (case, img) = &photos[0];
    assert_eq!(case["name"], "astronaut.png");
    let x = m.upload(std::slice::from_ref(img)).unwrap();
    let (regions, region_logits, pooled, logits) = gpu
        .record(|rec| {
            let out = m.forward(rec, &x)?;
            let region_logits = m.region_logits(rec, &out)?;
            Ok((out.regions()?, region_logits, out.pooled, out.logits))
        })
        .unwrap();
    assert_eq!(
        regions.shape(),
        &[1, 49, 1280],
        "7x7 regions for a 224 input"
    );
    let r = regions.read_f32(&gpu).unwrap();
    let name = case["name"].as_str().unwrap();
    assert_close(
        &format!("{name} region 0"),
        &r[..8],
        &json_f64(case, "region_0_first8"),
        FEATURE_TOL,
    );
    assert_close(
        &format!("{name} region 48"),
        &r[48 * 1280..48 * 1280 + 8],
        &json_f64(case, "region_48_first8"),
        FEATURE_TOL,
    );
    assert_eq!(region_logits.shape(), &[1, 49, 1000]);
    let rl = region_logits.read_f32(&gpu).unwrap();
    let want_top = json_usize(case, "region_logits_0_top5");
    assert_eq!(
        top_k(&rl[..1000], 1)[0].0,
        want_top[0],
        "{name}: region 0's top class"
    );
    assert_close(
        &format!("{name} region 48 logits"),
        &rl[48 * 1000..48 * 1000 + 8],
        &json_f64(case, "region_logits_48_first8"),
        FEATURE_TOL,
    );
    let p = pooled.read_f32(&gpu).unwrap();
    assert_close(
        &format!("{name} pooled"),
        &p[..8],
        &json_f64(case, "pooled_first8"),
        FEATURE_TOL,
    );
    let l = logits.read_f32(&gpu).unwrap();
    assert_close(
        &format!("{name} logits"),
        &l[..8],
        &json_f64(case, "logits_first8"),
        FEATURE_TOL,
    );
    let top: Vec<f32> = json_usize(case, "top5_index")
        .iter()
        .map(|&i| l[i])
        .collect();
    assert_close(
        &format!("{name} top-5 logits"),
        &top,
        &json_f64(case, "logits_top5"),
        FEATURE_TOL,
    );
}

/// The workgroup (GPU) variants of the matmul family run the same network.
#[test]
fn workgroup_variant_agrees() {
    let photos = photos();
    let gpu = gpu_with(Variant::Workgroup);
    let m = EfficientNetLite0::from_checkpoint(&gpu, checkpoint()).unwrap();
    let (case, img) = &photos[2];
    let p = &m.classify(std::slice::from_ref(img)).unwrap()[0];
    let want_idx = json_usize(case, "top5_index");
    let want_prob = json_f64(case, "top5_prob");
    assert_eq!(top_k(p, 1)[0].0, want_idx[0]);
    for (&i, &w) in want_idx.iter().zip(&want_prob) {
        assert!(
            (p[i] as f64 - w).abs() <= PROB_TOL,
            "class {i}: {} vs {w}",
            p[i]
        );
    }
}

fn expect_error(ckpt: &TorchCheckpoint, needles: &[&str]) {
    let gpu = gpu_with(Variant::Register);
    let err = match EfficientNetLite0::from_checkpoint(&gpu, ckpt) {
        Ok(_) => panic!("a broken checkpoint loaded"),
        Err(e) => e.to_string(),
    };
    for n in needles {
        assert!(err.contains(n), "error {err:?} does not mention {n:?}");
    }
}

#[test]
fn missing_or_misshapen_tensors_are_named() {
    let path = weights_path();
    let mut ckpt = TorchCheckpoint::open(&path).unwrap();
    let removed = ckpt.remove("_blocks.7._bn1.running_var").unwrap();
    expect_error(
        &ckpt,
        &[
            "_blocks.7._bn1.running_var",
            "missing",
            "efficientnet-lite0-57934424.pth",
        ],
    );
    ckpt.insert("_blocks.7._bn1.running_var", removed);
    ckpt.insert(
        "_blocks.9._depthwise_conv.weight",
        TorchTensor {
            shape: vec![672, 1, 3, 3],
            data: vec![0.0; 672 * 9],
        },
    );
    expect_error(
        &ckpt,
        &[
            "_blocks.9._depthwise_conv.weight",
            "[672, 1, 3, 3]",
            "[672, 1, 5, 5]",
        ],
    );
}

#[test]
fn truncated_checkpoint_is_a_named_error() {
    let bytes = std::fs::read(weights_path()).unwrap();
    let cut = &bytes[..bytes.len() / 2];
    let err = TorchCheckpoint::from_bytes(cut, std::path::Path::new("cut.pth"))
        .unwrap_err()
        .to_string();
    assert!(
        err.contains("cut.pth") && err.contains("truncated"),
        "{err}"
    );
}
