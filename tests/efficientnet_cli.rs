//! `navagent-gpu classify` end to end on two of the reference photos (needs
//! weights/fetch_efficientnet.sh): the printed lines parse as `<index> <probability> <name>`,
//! best first, and agree with the float64 reference fixture.
mod common;

use std::path::PathBuf;
use std::process::Command;

use common::*;

fn cache_dir() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("weights/cache/efficientnet")
}

#[test]
fn classify_prints_the_reference_top5() {
    // Fetched on first use (weights/fetch_efficientnet.sh), as on a fresh clone.
    let weights = fetched(
        "weights/cache/efficientnet/efficientnet-lite0-57934424.pth",
        "fetch_efficientnet.sh",
    );
    fetched(
        "weights/cache/efficientnet/images/coffee.png",
        "fetch_efficientnet.sh",
    );
    let cases: Vec<_> = fixture_cases("efficientnet_reference.json", "photo")
        .into_iter()
        .filter(|c| c["name"] == "coffee.png" || c["name"] == "chelsea.png")
        .collect();
    let photos: Vec<PathBuf> = cases
        .iter()
        .map(|c| cache_dir().join("images").join(c["name"].as_str().unwrap()))
        .collect();
    let out = Command::new(env!("CARGO_BIN_EXE_navagent-gpu"))
        .arg("classify")
        .arg("--model")
        .arg(&weights)
        .args(&photos)
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success(),
        "classify failed: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    let lines: Vec<&str> = stdout.lines().collect();
    assert_eq!(
        lines.len(),
        2 * 6,
        "a header and 5 classes per image:\n{stdout}"
    );
    let names = navagent_gpu::model::efficientnet::class_names();
    for (i, case) in cases.iter().enumerate() {
        let block = &lines[i * 6..(i + 1) * 6];
        assert_eq!(block[0], format!("# {}", photos[i].display()));
        let want_idx = json_usize(case, "top5_index");
        let want_prob = json_f64(case, "top5_prob");
        let mut last = f64::INFINITY;
        for (j, line) in block[1..].iter().enumerate() {
            let mut parts = line.splitn(3, ' ');
            let idx: usize = parts.next().unwrap().parse().unwrap();
            let p: f64 = parts.next().unwrap().parse().unwrap();
            let name = parts.next().unwrap();
            assert_eq!(name, names[idx], "{line}");
            assert!(p <= last, "not best first: {line}");
            last = p;
            if j == 0 {
                assert_eq!(idx, want_idx[0], "{}: top-1 {line}", case["name"]);
            }
            if let Some(k) = want_idx.iter().position(|&w| w == idx) {
                assert!(
                    (p - want_prob[k]).abs() <= 1e-3,
                    "{line} vs reference {}",
                    want_prob[k]
                );
            }
        }
    }
}

#[test]
fn classify_names_a_bad_image_before_loading_the_model() {
    let out = Command::new(env!("CARGO_BIN_EXE_navagent-gpu"))
        .args([
            "classify",
            "--model",
            "/nonexistent.pth",
            "/nonexistent/photo.jpg",
        ])
        .output()
        .unwrap();
    assert!(!out.status.success());
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(stderr.contains("/nonexistent/photo.jpg"), "{stderr}");
}
