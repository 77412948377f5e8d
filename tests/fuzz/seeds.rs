//! Seed files: slices of the real data (data/sample, itself cut from ../shared/data by
//! scripts/make_sample.py), the committed fixtures (tiny LLaMA, its PEFT adapter, the tiny
//! .pth files written by Python's pickle and zipfile), and small files built here in the real
//! files' layouts (a GGUF with SmolLM2's metadata keys, safetensors, PNG and JPEG).
use std::path::Path;

use super::gguf_writer::GgufWriter;

use navagent_gpu::nav::sample::{map2seq_sample, touchdown_sample};
use navagent_gpu::nav::{gold_action, Dataset, Episode};

pub fn fixture(relative: &str) -> Vec<u8> {
    let path = Path::new(env!("CARGO_MANIFEST_DIR")).join(relative);
    std::fs::read(&path).unwrap_or_else(|e| panic!("seed {}: {e}", path.display()))
}

fn text(relative: &str) -> String {
    String::from_utf8(fixture(relative)).expect("seed is UTF-8")
}

// ------------------------------------------------------------------ GGUF

/// A GGUF with SmolLM2-135M-Instruct's metadata keys, types and order (general.*, llama.*,
/// a gpt2/smollm byte-level BPE tokenizer with control tokens, merges and the ChatML
/// template), a 40-token vocabulary and a 2-layer, 32-wide model whose tensors use every
/// ggml type the reader knows.
pub fn tiny_gguf() -> Vec<u8> {
    let mut w = GgufWriter::new();
    let mut tokens: Vec<String> = ["<|endoftext|>", "<|im_start|>", "<|im_end|>"]
        .map(String::from)
        .to_vec();
    tokens.extend("abcdefghijklmnopqrstuvwxyz".chars().map(String::from));
    tokens.extend(["Ġ", "Ċ", "Ġt", "ur", "Ġtur", "Ġturn", "le", "ft"].map(String::from));
    let merges: Vec<String> = ["Ġ t", "u r", "Ġt ur", "Ġtur n", "l e", "f t"]
        .map(String::from)
        .to_vec();
    let types: Vec<i32> = (0..tokens.len())
        .map(|i| if i < 3 { 3 } else { 1 })
        .collect();
    w.string("general.architecture", "llama");
    w.string("general.type", "model");
    w.string("general.name", "Tiny Smollm2 Layout");
    w.string("general.basename", "smollm2");
    w.string("general.size_label", "tiny");
    w.string("general.license", "apache-2.0");
    w.strings("general.languages", &["en".to_string()]);
    w.u32("llama.block_count", 2);
    w.u32("llama.context_length", 64);
    w.u32("llama.embedding_length", 32);
    w.u32("llama.feed_forward_length", 64);
    w.u32("llama.attention.head_count", 4);
    w.u32("llama.attention.head_count_kv", 2);
    w.f32("llama.rope.freq_base", 100000.0);
    w.f32("llama.attention.layer_norm_rms_epsilon", 1e-5);
    w.u32("general.file_type", 3);
    w.u32("llama.vocab_size", tokens.len() as u32);
    w.u32("llama.rope.dimension_count", 8);
    w.bool("tokenizer.ggml.add_space_prefix", false);
    w.bool("tokenizer.ggml.add_bos_token", false);
    w.string("tokenizer.ggml.model", "gpt2");
    w.string("tokenizer.ggml.pre", "smollm");
    w.strings("tokenizer.ggml.tokens", &tokens);
    w.i32s("tokenizer.ggml.token_type", &types);
    w.strings("tokenizer.ggml.merges", &merges);
    w.u32("tokenizer.ggml.bos_token_id", 1);
    w.u32("tokenizer.ggml.eos_token_id", 2);
    w.u32("tokenizer.ggml.unknown_token_id", 0);
    w.u32("tokenizer.ggml.padding_token_id", 2);
    w.string(
        "tokenizer.chat_template",
        "{% for message in messages %}{% if loop.first and messages[0]['role'] != 'system' %}\
         {{ '<|im_start|>system\nYou are a helpful AI assistant named SmolLM<|im_end|>\n' }}\
         {% endif %}{{'<|im_start|>' + message['role'] + '\n' + message['content'] + \
         '<|im_end|>' + '\n'}}{% endfor %}",
    );
    w.u32("general.quantization_version", 2);
    let vocab = tokens.len() as u64;
    // (name, dims innermost first, ggml type, bytes): F16, F32, Q8_0, Q4_0, Q4_1, BF16.
    w.tensor(
        "token_embd.weight",
        &[32, vocab],
        1,
        32 * vocab as usize * 2,
    );
    w.tensor("output_norm.weight", &[32], 0, 32 * 4);
    for l in 0..2 {
        w.tensor(&format!("blk.{l}.attn_q.weight"), &[32, 32], 8, 32 * 34);
        w.tensor(&format!("blk.{l}.attn_k.weight"), &[32, 16], 2, 16 * 18);
        w.tensor(&format!("blk.{l}.ffn_up.weight"), &[32, 64], 3, 64 * 20);
        w.tensor(&format!("blk.{l}.attn_norm.weight"), &[32], 30, 32 * 2);
    }
    w.bytes()
}

// ------------------------------------------------------------------ safetensors

fn st_file(tensors: &[(&str, safetensors::Dtype, Vec<usize>)]) -> Vec<u8> {
    let data: Vec<Vec<u8>> = tensors
        .iter()
        .map(|(_, dtype, shape)| {
            let n: usize = shape.iter().product::<usize>() * dtype.bitsize() / 8;
            (0..n)
                .map(|i| if i % 2 == 1 { 0x3f } else { i as u8 })
                .collect()
        })
        .collect();
    let views: Vec<(String, safetensors::tensor::TensorView)> = tensors
        .iter()
        .zip(&data)
        .map(|((name, dtype, shape), bytes)| {
            let view = safetensors::tensor::TensorView::new(*dtype, shape.clone(), bytes)
                .expect("seed tensor view");
            (name.to_string(), view)
        })
        .collect();
    safetensors::serialize(views, None).expect("seed safetensors")
}

/// Small single files of every dtype the reader takes (and one it refuses).
pub fn safetensors_files() -> Vec<Vec<u8>> {
    use safetensors::Dtype::{BF16, F16, F32, I32};
    vec![
        st_file(&[
            ("model.embed_tokens.weight", F32, vec![4, 3]),
            ("model.norm.weight", F16, vec![5]),
            ("lm_head.weight", BF16, vec![2, 2]),
        ]),
        st_file(&[
            ("a", F32, vec![]),
            ("b", F16, vec![0, 3]),
            ("c", I32, vec![2]),
        ]),
    ]
}

/// A sharded checkpoint folder: the index and its two shards.
pub fn sharded_safetensors() -> Vec<(String, Vec<u8>)> {
    use safetensors::Dtype::{F16, F32};
    let index = br#"{"metadata": {"total_size": 40}, "weight_map": {"x.weight": "model-00001-of-00002.safetensors", "y.weight": "model-00002-of-00002.safetensors"}}"#;
    vec![
        ("model.safetensors.index.json".into(), index.to_vec()),
        (
            "model-00001-of-00002.safetensors".into(),
            st_file(&[("x.weight", F32, vec![2, 4])]),
        ),
        (
            "model-00002-of-00002.safetensors".into(),
            st_file(&[("y.weight", F16, vec![4])]),
        ),
    ]
}

// ------------------------------------------------------------------ .pth

fn hex(s: &str) -> Vec<u8> {
    (0..s.len())
        .step_by(2)
        .map(|i| u8::from_str_radix(&s[i..i + 2], 16).expect("hex"))
        .collect()
}

/// The tiny checkpoints of tests/fixtures/efficientnet_pth_tiny.json (written by Python's
/// pickle and zipfile in torch.save's layouts): `key` is "legacy_hex" or "zip_hex".
pub fn tiny_pth(key: &str) -> Vec<u8> {
    let doc: serde_json::Value =
        serde_json::from_str(&text("tests/fixtures/efficientnet_pth_tiny.json")).expect("json");
    hex(doc[key].as_str().expect("hex field"))
}

// ------------------------------------------------------------------ navigation data

/// `nodes` lines whose panoid is in `keep`, and `links` lines with both ends in it.
fn graph_slice(nodes: &str, links: &str, keep: &dyn Fn(&str) -> bool) -> (String, String) {
    let nodes: Vec<&str> = nodes
        .lines()
        .filter(|l| keep(l.split(',').next().unwrap_or("")))
        .collect();
    let links: Vec<&str> = links
        .lines()
        .filter(|l| {
            let f: Vec<&str> = l.split(',').collect();
            f.len() == 3 && keep(f[0]) && keep(f[2])
        })
        .collect();
    (nodes.join("\n") + "\n", links.join("\n") + "\n")
}

/// A graph seed: the first `n` panoramas of a sample graph and the links among them.
pub fn graph_files(folder: &str, n: usize) -> Vec<(String, Vec<u8>)> {
    let nodes = text(&format!("data/sample/{folder}/graph/nodes.txt"));
    let links = text(&format!("data/sample/{folder}/graph/links.txt"));
    let first: std::collections::HashSet<&str> = nodes
        .lines()
        .take(n)
        .map(|l| l.split(',').next().unwrap_or(""))
        .collect();
    let (n, l) = graph_slice(&nodes, &links, &|p| first.contains(p));
    vec![
        ("nodes.txt".into(), n.into_bytes()),
        ("links.txt".into(), l.into_bytes()),
    ]
}

/// A dataset folder (`<folder>/graph/{nodes,links}.txt`, `<folder>/data/dev.json`): the
/// first `n` instances of the sample split, the panoramas on their routes and one link away,
/// and the links among those.
pub fn dataset_files(folder: &str, n: usize) -> Vec<(String, Vec<u8>)> {
    let ds = if folder.starts_with("map2seq") {
        map2seq_sample()
    } else {
        touchdown_sample()
    };
    let mut keep = std::collections::HashSet::new();
    for inst in ds.instances.iter().take(n) {
        for &p in &inst.route {
            keep.insert(ds.graph.panoid(p).to_string());
            for e in ds.graph.out_edges(p) {
                keep.insert(ds.graph.panoid(e.target).to_string());
            }
        }
    }
    let nodes = text(&format!("data/sample/{folder}/graph/nodes.txt"));
    let links = text(&format!("data/sample/{folder}/graph/links.txt"));
    let (nodes, links) = graph_slice(&nodes, &links, &|p| keep.contains(p));
    let dev: String = text(&format!("data/sample/{folder}/data/dev.json"))
        .lines()
        .take(n)
        .map(|l| format!("{l}\n"))
        .collect();
    vec![
        (format!("{folder}/graph/nodes.txt"), nodes.into_bytes()),
        (format!("{folder}/graph/links.txt"), links.into_bytes()),
        (format!("{folder}/data/dev.json"), dev.into_bytes()),
    ]
}

/// Trajectories as `run` writes them for the gold agent on `ds` (actions, path, scores), and
/// the same episodes as path-only and actions-only prediction lines.
pub fn prediction_files(ds: &Dataset) -> Vec<Vec<u8>> {
    let mut full = String::new();
    let mut paths = String::new();
    let mut actions = String::new();
    for inst in &ds.instances {
        let mut ep = Episode::start(&ds.graph, inst, ds.name);
        while ep.wants_action() {
            let a = gold_action(&ep.nav, &inst.route);
            ep.apply(a);
        }
        let words: Vec<&str> = ep.agent_actions().iter().map(|a| a.as_str()).collect();
        let path: Vec<&str> = ep.nav.path().iter().map(|&p| ds.graph.panoid(p)).collect();
        full += &format!(
            "{}\n",
            serde_json::json!({"id": inst.id, "actions": words, "path": path, "stopped": true,
                "tc": 1.0, "spd": 0.0, "kpa": 1.0, "ndtw": 1.0, "sed": 1.0})
        );
        paths += &format!("{}\n", serde_json::json!({"id": inst.id, "path": path}));
        actions += &format!("{}\n", serde_json::json!({"id": inst.id, "actions": words}));
    }
    vec![full.into_bytes(), paths.into_bytes(), actions.into_bytes()]
}

// ------------------------------------------------------------------ images

/// A 2:1 panorama-shaped picture (gradients and a pattern, so every codec path has detail).
fn picture(w: u32, h: u32) -> image::RgbImage {
    image::RgbImage::from_fn(w, h, |x, y| {
        image::Rgb([
            (x * 255 / w) as u8,
            (y * 255 / h) as u8,
            (((x / 4) ^ (y / 4)) * 37) as u8,
        ])
    })
}

/// JPEG (baseline, 4:2:0) and PNG (RGB8, grey, RGBA, 16-bit) files of a 64x32 picture.
pub fn image_files() -> Vec<Vec<u8>> {
    use image::ImageFormat;
    let rgb = image::DynamicImage::ImageRgb8(picture(64, 32));
    let encode = |img: &image::DynamicImage, format: ImageFormat| {
        let mut out = std::io::Cursor::new(Vec::new());
        img.write_to(&mut out, format).expect("seed image encodes");
        out.into_inner()
    };
    vec![
        encode(&rgb, ImageFormat::Jpeg),
        encode(
            &image::DynamicImage::ImageLuma8(rgb.to_luma8()),
            ImageFormat::Jpeg,
        ),
        encode(&rgb, ImageFormat::Png),
        encode(
            &image::DynamicImage::ImageLuma8(rgb.to_luma8()),
            ImageFormat::Png,
        ),
        encode(
            &image::DynamicImage::ImageRgba8(rgb.to_rgba8()),
            ImageFormat::Png,
        ),
        encode(
            &image::DynamicImage::ImageRgb16(rgb.to_rgb16()),
            ImageFormat::Png,
        ),
    ]
}
