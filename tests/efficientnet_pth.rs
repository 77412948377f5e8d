//! The PyTorch checkpoint reader on small files written by Python's own pickle and zipfile in
//! torch.save's two layouts (tests/fixtures/efficientnet_pth_tiny.json, made by
//! scripts/reference/efficientnet_reference.py --tiny-pth): strided, offset, shared, f16 and
//! int64 tensors come back in logical row-major order; broken files are named errors. Needs
//! no weights.
mod common;

use std::path::Path;

use common::*;
use navagent_gpu::model::loaders::torch_pth::TorchCheckpoint;

fn fixture() -> serde_json::Value {
    let path =
        Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/efficientnet_pth_tiny.json");
    let doc: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(path).unwrap()).unwrap();
    assert!(doc.get("made_by").is_some());
    doc
}

fn hex(doc: &serde_json::Value, key: &str) -> Vec<u8> {
    let s = doc[key].as_str().unwrap();
    (0..s.len())
        .step_by(2)
        .map(|i| u8::from_str_radix(&s[i..i + 2], 16).unwrap())
        .collect()
}

fn check_all(ckpt: &TorchCheckpoint) {
    let cases = fixture_cases("efficientnet_pth_tiny.json", "tensor");
    assert_eq!(ckpt.len(), cases.len(), "tensor count");
    for case in &cases {
        let name = case["name"].as_str().unwrap();
        let t = ckpt.get(name).unwrap_or_else(|e| panic!("{e}"));
        assert_eq!(t.shape, json_usize(case, "shape"), "{name} shape");
        // Every value is exact in f32 (f32/f16 storages, a small int64); serde_json's float
        // parsing may miss the last f64 bit, which rounding to f32 removes.
        let want: Vec<f32> = json_f32(case, "values");
        assert_eq!(t.data, want, "{name} values");
    }
}

#[test]
fn legacy_format_reads_every_tensor() {
    let doc = fixture();
    check_all(
        &TorchCheckpoint::from_bytes(&hex(&doc, "legacy_hex"), Path::new("tiny.pth")).unwrap(),
    );
}

#[test]
fn zip_format_reads_every_tensor() {
    let doc = fixture();
    check_all(&TorchCheckpoint::from_bytes(&hex(&doc, "zip_hex"), Path::new("tiny.pt")).unwrap());
}

#[test]
fn broken_files_are_named_errors() {
    let doc = fixture();
    for key in ["legacy_hex", "zip_hex"] {
        let bytes = hex(&doc, key);
        for cut in [bytes.len() - 7, bytes.len() / 2, 40, 3] {
            let err = TorchCheckpoint::from_bytes(&bytes[..cut], Path::new("cut.pth"))
                .err()
                .unwrap_or_else(|| panic!("{key} cut at {cut} parsed"))
                .to_string();
            assert!(
                err.contains("cut.pth") && err.contains("PyTorch checkpoint"),
                "{err}"
            );
        }
    }
    let err = TorchCheckpoint::from_bytes(b"{\"not\": \"a checkpoint\"}", Path::new("x.json"))
        .unwrap_err()
        .to_string();
    assert!(
        err.contains("x.json") && err.contains("torch magic"),
        "{err}"
    );
    let err = TorchCheckpoint::open(Path::new("/nonexistent/model.pth"))
        .unwrap_err()
        .to_string();
    assert!(err.contains("/nonexistent/model.pth"), "{err}");
    let ckpt =
        TorchCheckpoint::from_bytes(&hex(&doc, "legacy_hex"), Path::new("tiny.pth")).unwrap();
    let err = ckpt.get("conv.weight_missing").unwrap_err().to_string();
    assert!(
        err.contains("tiny.pth") && err.contains("conv.weight_missing"),
        "{err}"
    );
    let err = ckpt
        .get_shaped("fc.weight", &[4, 3])
        .unwrap_err()
        .to_string();
    assert!(
        err.contains("fc.weight") && err.contains("[3, 4]") && err.contains("[4, 3]"),
        "{err}"
    );
}
