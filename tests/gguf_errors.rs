//! Loader errors, not panics: truncated files, unknown dtypes and architectures, missing
//! tensors (named) and shapes that disagree with the config, for GGUF and the HF layout.
mod common;

use std::path::{Path, PathBuf};

use common::gpu_with;
use navagent_gpu::gpu::Variant;
use navagent_gpu::model::error::ModelError;
use navagent_gpu::model::llama::{Llama, LlamaConfig, LoadOptions};
use navagent_gpu::model::loaders::gguf::GgufFile;

/// A minimal GGUF v3 writer: string/u32/f32/string-array metadata and tensors.
struct Gguf {
    kv: Vec<u8>,
    n_kv: u64,
    infos: Vec<u8>,
    data: Vec<u8>,
    n_tensors: u64,
}

fn gstr(out: &mut Vec<u8>, s: &str) {
    out.extend((s.len() as u64).to_le_bytes());
    out.extend(s.as_bytes());
}

impl Gguf {
    fn new() -> Self {
        Gguf {
            kv: Vec::new(),
            n_kv: 0,
            infos: Vec::new(),
            data: Vec::new(),
            n_tensors: 0,
        }
    }
    fn string(mut self, k: &str, v: &str) -> Self {
        gstr(&mut self.kv, k);
        self.kv.extend(8u32.to_le_bytes());
        gstr(&mut self.kv, v);
        self.n_kv += 1;
        self
    }
    fn u32(mut self, k: &str, v: u32) -> Self {
        gstr(&mut self.kv, k);
        self.kv.extend(4u32.to_le_bytes());
        self.kv.extend(v.to_le_bytes());
        self.n_kv += 1;
        self
    }
    fn f32(mut self, k: &str, v: f32) -> Self {
        gstr(&mut self.kv, k);
        self.kv.extend(6u32.to_le_bytes());
        self.kv.extend(v.to_le_bytes());
        self.n_kv += 1;
        self
    }
    fn strings(mut self, k: &str, v: &[&str]) -> Self {
        gstr(&mut self.kv, k);
        self.kv.extend(9u32.to_le_bytes());
        self.kv.extend(8u32.to_le_bytes());
        self.kv.extend((v.len() as u64).to_le_bytes());
        for s in v {
            gstr(&mut self.kv, s);
        }
        self.n_kv += 1;
        self
    }
    /// An F32 (type 0) or other-typed tensor with `bytes` of data; dims innermost first.
    fn tensor(mut self, name: &str, dims: &[u64], ty: u32, bytes: usize) -> Self {
        gstr(&mut self.infos, name);
        self.infos.extend((dims.len() as u32).to_le_bytes());
        for d in dims {
            self.infos.extend(d.to_le_bytes());
        }
        self.infos.extend(ty.to_le_bytes());
        self.infos.extend((self.data.len() as u64).to_le_bytes());
        self.data
            .extend(std::iter::repeat_n(0u8, bytes.div_ceil(32) * 32));
        self.n_tensors += 1;
        self
    }
    fn bytes(&self) -> Vec<u8> {
        let mut out = b"GGUF".to_vec();
        out.extend(3u32.to_le_bytes());
        out.extend(self.n_tensors.to_le_bytes());
        out.extend(self.n_kv.to_le_bytes());
        out.extend(&self.kv);
        out.extend(&self.infos);
        out.resize(out.len().div_ceil(32) * 32, 0);
        out.extend(&self.data);
        out
    }
}

fn llama_meta(arch: &str) -> Gguf {
    Gguf::new()
        .string("general.architecture", arch)
        .u32("llama.block_count", 1)
        .u32("llama.embedding_length", 64)
        .u32("llama.feed_forward_length", 128)
        .u32("llama.attention.head_count", 4)
        .u32("llama.attention.head_count_kv", 2)
        .f32("llama.attention.layer_norm_rms_epsilon", 1e-5)
        .string("tokenizer.ggml.model", "gpt2")
        .strings("tokenizer.ggml.tokens", &["a", "b", "c", "d"])
        .strings("tokenizer.ggml.merges", &[])
}

fn write(name: &str, bytes: &[u8]) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("navagent_gguf_errors_{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let p = dir.join(name);
    std::fs::write(&p, bytes).unwrap();
    p
}

fn parse(name: &str, g: &Gguf) -> Result<GgufFile, ModelError> {
    GgufFile::open(write(name, &g.bytes()))
}

#[test]
fn truncated_files_are_errors() {
    let g = llama_meta("llama").tensor("output_norm.weight", &[64], 0, 256);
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
    let g = llama_meta("llama").tensor("token_embd.weight", &[32, 4], 0, 4 * 32 * 4);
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
