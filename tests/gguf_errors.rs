//! Loader errors, not panics: truncated files, unknown dtypes and architectures, missing
//! tensors (named) and shapes that disagree with the config, for GGUF and the HF layout.
mod common;
#[path = "fuzz/gguf_writer.rs"]
mod gguf_writer;

use std::path::{Path, PathBuf};

use common::gpu_with;
use gguf_writer::GgufWriter;
use navagent_gpu::gpu::Variant;
use navagent_gpu::model::error::ModelError;
use navagent_gpu::model::llama::{Llama, LlamaConfig, LoadOptions};
use navagent_gpu::model::loaders::gguf::GgufFile;

fn llama_meta(arch: &str) -> GgufWriter {
    let mut g = GgufWriter::new();
    g.string("general.architecture", arch)
        .u32("llama.block_count", 1)
        .u32("llama.embedding_length", 64)
        .u32("llama.feed_forward_length", 128)
        .u32("llama.attention.head_count", 4)
        .u32("llama.attention.head_count_kv", 2)
        .f32("llama.attention.layer_norm_rms_epsilon", 1e-5)
        .string("tokenizer.ggml.model", "gpt2")
        .strings("tokenizer.ggml.tokens", &["a", "b", "c", "d"])
        .strings("tokenizer.ggml.merges", &[] as &[&str]);
    g
}

fn write(name: &str, bytes: &[u8]) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("navagent_gguf_errors_{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let p = dir.join(name);
    std::fs::write(&p, bytes).unwrap();
    p
}

fn parse(name: &str, g: &GgufWriter) -> Result<GgufFile, ModelError> {
    GgufFile::open(write(name, &g.bytes()))
}

#[test]
fn truncated_files_are_errors() {
    let mut g = llama_meta("llama");
    g.tensor("output_norm.weight", &[64], 0, 256);
    let full = g.bytes();
    assert!(GgufFile::open(write("full.gguf", &full)).is_ok());
    for cut in [3, 10, 40, full.len() - 300, full.len() - 1] {
        let err = GgufFile::open(write("cut.gguf", &full[..cut]))
            .err()
            .expect("truncated file must fail");
        assert!(
            matches!(err, ModelError::Truncated { .. }),
            "cut at {cut}: {err}"
        );
        assert!(err.to_string().contains("truncated"), "{err}");
    }
    let err = GgufFile::open(write("magic.gguf", b"GGML...."))
        .err()
        .unwrap();
    assert!(matches!(err, ModelError::Format { .. }), "{err}");
}

#[test]
fn unknown_dtype_names_the_tensor() {
    let err = parse(
        "q4k.gguf",
        &llama_meta("llama").tensor("blk.0.ffn_down.weight", &[256, 64], 12, 144 * 64),
    )
    .err()
    .unwrap();
    assert!(matches!(err, ModelError::UnknownDType { .. }), "{err}");
    let msg = err.to_string();
    assert!(
        msg.contains("blk.0.ffn_down.weight") && msg.contains("Q4_K"),
        "{msg}"
    );
}

#[test]
fn unknown_architecture() {
    let f = parse("arch.gguf", &llama_meta("gpt2")).unwrap();
    let err = LlamaConfig::from_gguf(&f).unwrap_err();
    assert!(
        matches!(err, ModelError::UnknownArchitecture { .. }),
        "{err}"
    );
    assert!(err.to_string().contains("\"gpt2\""), "{err}");
}

#[test]
fn missing_tensor_and_wrong_shape_in_gguf() {
    let gpu = gpu_with(Variant::Register);
    let p = write("missing.gguf", &llama_meta("llama").bytes());
    let err = Llama::load(gpu.clone(), &p, &LoadOptions::default())
        .err()
        .unwrap();
    assert!(matches!(err, ModelError::MissingTensor { .. }), "{err}");
    assert!(err.to_string().contains("token_embd.weight"), "{err}");
    // vocab 4 × hidden 64 expected; a [4, 32] table disagrees with the config.
    let mut g = llama_meta("llama");
    g.tensor("token_embd.weight", &[32, 4], 0, 4 * 32 * 4);
    let err = Llama::load(
        gpu,
        &write("shape.gguf", &g.bytes()),
        &LoadOptions::default(),
    )
    .err()
    .unwrap();
    assert!(matches!(err, ModelError::ShapeMismatch { .. }), "{err}");
    assert!(
        err.to_string().contains("[4, 32]") && err.to_string().contains("[4, 64]"),
        "{err}"
    );
}

fn tiny_copy(name: &str, edit: impl Fn(&mut serde_json::Value)) -> PathBuf {
    let src = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/tiny_llama");
    let dir = std::env::temp_dir().join(format!("navagent_tiny_{name}_{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    for f in ["model.safetensors", "tokenizer.json"] {
        std::fs::copy(src.join(f), dir.join(f)).unwrap();
    }
    let mut cfg: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(src.join("config.json")).unwrap()).unwrap();
    edit(&mut cfg);
    std::fs::write(dir.join("config.json"), cfg.to_string()).unwrap();
    dir
}

#[test]
fn hf_layout_errors() {
    let gpu = gpu_with(Variant::Register);
    let dir = tiny_copy("layers", |c| c["num_hidden_layers"] = 3.into());
    let err = Llama::load(gpu.clone(), &dir, &LoadOptions::default())
        .err()
        .unwrap();
    assert!(
        matches!(err, ModelError::MissingTensor { .. })
            && err.to_string().contains("model.layers.2."),
        "{err}"
    );
    let dir = tiny_copy("inter", |c| c["intermediate_size"] = 96.into());
    let err = Llama::load(gpu.clone(), &dir, &LoadOptions::default())
        .err()
        .unwrap();
    assert!(matches!(err, ModelError::ShapeMismatch { .. }), "{err}");
    let dir = tiny_copy("arch", |c| c["model_type"] = "bert".into());
    let err = Llama::load(gpu.clone(), &dir, &LoadOptions::default())
        .err()
        .unwrap();
    assert!(
        matches!(err, ModelError::UnknownArchitecture { .. }),
        "{err}"
    );
    // A truncated safetensors file.
    let dir = tiny_copy("trunc", |_| {});
    let bytes = std::fs::read(dir.join("model.safetensors")).unwrap();
    std::fs::write(dir.join("model.safetensors"), &bytes[..bytes.len() / 2]).unwrap();
    let err = Llama::load(gpu, &dir, &LoadOptions::default())
        .err()
        .unwrap();
    assert!(err.to_string().contains("model.safetensors"), "{err}");
}
