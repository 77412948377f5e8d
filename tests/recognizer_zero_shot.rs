//! The zero-shot landmark scorer on real weights (EfficientNet-Lite0, all-MiniLM-L6-v2) and a
//! real street photo: ultralytics' assets/bus.jpg (a bus and people on a city street).
//! Needs weights/fetch_efficientnet.sh, weights/fetch_minilm.sh and
//! weights/fetch_test_images.sh; fails, naming the script, when their outputs are absent.
mod common;

use std::sync::Arc;

use common::fetched;
use navagent_gpu::gpu::{DeviceConfig, Gpu};
use navagent_gpu::model::bert::BertEncoder;
use navagent_gpu::model::efficientnet::{class_names, EfficientNetLite0};
use navagent_gpu::model::error::ModelError;
use navagent_gpu::model::panorama::View;
use navagent_gpu::model::recognizer::zero_shot::{contributions, view_score};
use navagent_gpu::model::recognizer::{
    image_regions, load_photo, verbalize_scores, Calibration, ZeroShotScorer, TAU_DEFAULT,
};

struct Models {
    gpu: Arc<Gpu>,
    image: EfficientNetLite0,
    text: BertEncoder,
    scorer: ZeroShotScorer,
}

fn models() -> Models {
    let pth = fetched(
        "weights/cache/efficientnet/efficientnet-lite0-57934424.pth",
        "fetch_efficientnet.sh",
    );
    let minilm = fetched("weights/cache/minilm", "fetch_minilm.sh");
    let gpu = common::open_gpu(&DeviceConfig::default()).unwrap_or_else(|e| panic!("{e}"));
    let image = EfficientNetLite0::load(&gpu, &pth).unwrap_or_else(|e| panic!("{e}"));
    let text = BertEncoder::load(gpu.clone(), &minilm).unwrap_or_else(|e| panic!("{e}"));
    let scorer = ZeroShotScorer::new(&text, Calibration::DEFAULT).unwrap_or_else(|e| panic!("{e}"));
    Models {
        gpu,
        image,
        text,
        scorer,
    }
}

fn bus_photo() -> image::DynamicImage {
    let path = fetched("weights/cache/test_images/bus.jpg", "fetch_test_images.sh");
    load_photo(&path).unwrap_or_else(|e| panic!("{e}"))
}

#[test]
fn bus_photo_scores_bus_above_tau_and_absent_objects_below() {
    let m = models();
    let _ = &m.gpu;
    let regions = image_regions(&bus_photo()).unwrap();
    let probs: Vec<Vec<f32>> = regions
        .chunks(8)
        .flat_map(|c| m.image.classify(c).unwrap())
        .collect();
    let names = class_names();
    let phrases = [
        "a bus",
        "the bus",
        "a city bus",
        "a mailbox",
        "a traffic light",
        "a fire hydrant",
        "a taxi",
        "a bakery",
    ];
    let weights = m.scorer.phrase_weights(&m.text, &phrases).unwrap();
    let mut scores = Vec::new();
    for w in &weights {
        let (s, best) = view_score(&probs, w);
        let whole = view_score(&probs[..1], w).0;
        let top: Vec<String> = contributions(&probs[best], w, 3)
            .iter()
            .map(|&(c, p, wt, _)| format!("{} p={p:.3} cos={:.3} w={wt:.2}", names[c], w.cosine[c]))
            .collect();
        eprintln!(
            "{:16} score {s:.4} (whole image {whole:.4}, best region {best}): {}",
            w.phrase,
            top.join("; ")
        );
        scores.push(s);
    }
    for (p, s) in phrases.iter().zip(&scores) {
        match *p {
            "a bus" | "the bus" | "a city bus" => {
                assert!(*s > TAU_DEFAULT, "{p:?} scored {s} on bus.jpg, want > τ")
            }
            _ => assert!(*s < TAU_DEFAULT, "{p:?} scored {s} on bus.jpg, want < τ"),
        }
    }
    // The verbalizer on a one-view "panorama": only the bus passes τ.
    let table: Vec<Vec<f32>> = scores.iter().map(|&s| vec![s]).collect();
    let lines = verbalize_scores(&phrases, &[View::Front], &table, TAU_DEFAULT);
    assert_eq!(
        lines,
        [
            "There is a bus on your front.",
            "There is the bus on your front.",
            "There is a city bus on your front."
        ]
    );
}

#[test]
fn phrase_longer_than_the_text_context_is_named() {
    let m = models();
    let long = "a very long landmark ".repeat(200);
    match m.scorer.phrase_weights(&m.text, &["a bus", &long]) {
        Err(e @ ModelError::PhraseTooLong { .. }) => {
            let msg = e.to_string();
            assert!(msg.contains("a very long landmark"), "{msg}");
            assert!(msg.contains("512"), "{msg}");
        }
        Err(e) => panic!("wrong error: {e}"),
        Ok(_) => panic!("a 1000-token phrase was accepted"),
    }
}

#[test]
fn truncated_image_is_named() {
    let path = fetched("weights/cache/test_images/bus.jpg", "fetch_test_images.sh");
    let bytes = std::fs::read(&path).unwrap();
    let dir = std::env::temp_dir().join(format!("recognizer_zero_shot_{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let cut = dir.join("bus_truncated.jpg");
    std::fs::write(&cut, &bytes[..bytes.len() / 3]).unwrap();
    let missing = dir.join("no_such_photo.jpg");
    for p in [&cut, &missing] {
        match load_photo(p) {
            Err(e @ ModelError::Format { .. }) => {
                let msg = e.to_string();
                assert!(msg.contains(&p.display().to_string()), "{msg}");
            }
            Err(e) => panic!("wrong error: {e}"),
            Ok(_) => panic!("{} was decoded", p.display()),
        }
    }
}
