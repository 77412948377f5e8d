//! A PEFT adapter folder whose config cannot adapt anything is refused naming the file and the
//! key, with and without --merge-lora (issue 18, item 5: `r: 0` divided by zero in alpha / r,
//! and merged it printed nothing and exited 0).
mod common;

use std::path::{Path, PathBuf};

use navagent_gpu::gpu::{AdapterChoice, Gpu};
use navagent_gpu::model::llama::{Llama, LoadOptions};

fn tiny() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/tiny_llama")
}

/// The fixture's adapter with `r` and `target_modules` replaced and every tensor resized to
/// that rank (zero-sized for r = 0; a safetensors file may hold empty tensors).
fn adapter_folder(tag: &str, r: usize, modules: serde_json::Value) -> PathBuf {
    let src = tiny().join("lora");
    let dir = std::env::temp_dir().join(format!("navagent-lora-{tag}-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let mut cfg: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(src.join("adapter_config.json")).unwrap())
            .unwrap();
    cfg["r"] = r.into();
    cfg["target_modules"] = modules;
    std::fs::write(dir.join("adapter_config.json"), cfg.to_string()).unwrap();
    let bytes = std::fs::read(src.join("adapter_model.safetensors")).unwrap();
    let n = u64::from_le_bytes(bytes[..8].try_into().unwrap()) as usize;
    let header: serde_json::Map<String, serde_json::Value> =
        serde_json::from_slice(&bytes[8..8 + n]).unwrap();
    let mut out = serde_json::Map::new();
    let mut data = Vec::new();
    for (name, t) in header.iter().filter(|(k, _)| *k != "__metadata__") {
        let shape: Vec<usize> = t["shape"]
            .as_array()
            .unwrap()
            .iter()
            .map(|d| d.as_u64().unwrap() as usize)
            .collect();
        let shape = if name.contains("lora_A") {
            [r, shape[1]]
        } else {
            [shape[0], r]
        };
        let start = data.len();
        data.resize(start + shape[0] * shape[1] * 4, 0u8);
        out.insert(
            name.clone(),
            serde_json::json!({"dtype": "F32", "shape": shape, "data_offsets": [start, data.len()]}),
        );
    }
    let mut head = serde_json::Value::Object(out).to_string().into_bytes();
    head.resize(head.len().div_ceil(8) * 8, b' ');
    let mut file = (head.len() as u64).to_le_bytes().to_vec();
    file.extend_from_slice(&head);
    file.extend_from_slice(&data);
    std::fs::write(dir.join("adapter_model.safetensors"), file).unwrap();
    dir
}

fn load_error(dir: &Path, merge_lora: bool) -> String {
    let gpu = Gpu::new(&AdapterChoice::default()).unwrap();
    let opts = LoadOptions {
        adapters: vec![("nav".into(), dir.to_path_buf())],
        merge_lora,
    };
    match Llama::load(gpu, &tiny(), &opts) {
        Ok(_) => panic!("{} loads (merge_lora {merge_lora})", dir.display()),
        Err(e) => e.to_string(),
    }
}

#[test]
fn rank_zero_is_refused_merged_or_not() {
    let dir = adapter_folder("r0", 0, serde_json::json!(["q_proj", "v_proj"]));
    for merge in [false, true] {
        let msg = load_error(&dir, merge);
        assert!(
            msg.contains("adapter_config.json") && msg.contains("\"r\""),
            "{msg}"
        );
        assert!(msg.contains("at least 1"), "says what fits: {msg}");
    }
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn an_adapter_of_no_module_is_refused() {
    let dir = adapter_folder("none", 4, serde_json::json!([]));
    let msg = load_error(&dir, false);
    assert!(
        msg.contains("adapter_config.json") && msg.contains("target_modules"),
        "{msg}"
    );
    let _ = std::fs::remove_dir_all(&dir);
}
