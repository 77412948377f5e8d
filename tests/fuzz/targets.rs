//! One target per reader of untrusted bytes, each with its seeds and what a case runs: the
//! reader and what the CLI does right after it with the result (a GGUF's config, tokenizer
//! and dequantized tensors; a predictions file's scores; an image's panorama packing).
use std::path::Path;
use std::sync::Arc;

use navagent_gpu::model::image_file::read_image;
use navagent_gpu::model::llama::weights::LoraAdapterFile;
use navagent_gpu::model::llama::LlamaConfig;
use navagent_gpu::model::loaders::gguf::GgufFile;
use navagent_gpu::model::loaders::safetensors::SafetensorsFiles;
use navagent_gpu::model::loaders::torch_pth::TorchCheckpoint;
use navagent_gpu::model::panorama::Panorama;
use navagent_gpu::model::tokenizer::TextTokenizer;
use navagent_gpu::nav::dataset::{DatasetName, Scenario};
use navagent_gpu::nav::graph::StreetGraph;
use navagent_gpu::nav::output::read_kept;
use navagent_gpu::nav::predictions::{evaluate_predictions, read_predictions_with, ParseOptions};
use navagent_gpu::nav::Dataset;

use super::{fields, seeds, Case, Seed, SeedFile, Target};

/// A format's field locator (fields.rs).
type Locate = fn(&[u8]) -> Vec<super::mutate::Field>;

pub const NAMES: &[&str] = &[
    "gguf",
    "safetensors",
    "pth_legacy",
    "pth_zip",
    "peft",
    "dataset",
    "graph",
    "predictions",
    "trajectories",
    "images",
];

fn file(name: &str, bytes: Vec<u8>, locate: Locate) -> SeedFile {
    let fields = locate(&bytes);
    SeedFile {
        name: name.to_string(),
        bytes,
        fields,
        text: false,
        fixup: None,
    }
}

fn text_file(name: &str, bytes: Vec<u8>) -> SeedFile {
    SeedFile {
        name: name.to_string(),
        fields: fields::text_numbers(&bytes, 0),
        bytes,
        text: true,
        fixup: None,
    }
}

fn seed(label: &str, files: Vec<SeedFile>) -> Seed {
    Seed {
        label: label.to_string(),
        files,
    }
}

fn err(e: impl std::fmt::Display) -> String {
    e.to_string()
}

/// The small Map2seq dataset the prediction targets score against (4 sample instances).
fn small_map2seq() -> Arc<Dataset> {
    let dir = std::env::temp_dir().join(format!("navagent-fuzz-dataset-{}", std::process::id()));
    for (name, bytes) in seeds::dataset_files("map2seq_unseen", 4) {
        let path = dir.join(name);
        std::fs::create_dir_all(path.parent().expect("folder")).expect("seed folder");
        std::fs::write(&path, bytes).expect("seed file");
    }
    let ds = Dataset::load(&dir, DatasetName::Map2seq, Scenario::Unseen, "dev")
        .unwrap_or_else(|e| panic!("the small seed dataset loads: {e}"));
    let _ = std::fs::remove_dir_all(&dir);
    Arc::new(ds)
}

fn gguf() -> Target {
    Target {
        name: "gguf",
        seeds: vec![seed(
            "tiny SmolLM2 layout",
            vec![file("tiny.gguf", seeds::tiny_gguf(), fields::gguf)],
        )],
        on_disk: false,
        // The file is held whole, metadata values cost ~4x their bytes, dequantized Q4 tensors
        // 7x, the tokenizer's vocabulary and merge maps a few tens of bytes per token byte.
        heap_per_input_byte: 64,
        parse: Box::new(|case: &Case| {
            let f = GgufFile::parse(&case.path("tiny.gguf"), case.bytes("tiny.gguf").to_vec())
                .map_err(err)?;
            for t in &f.tensors {
                f.dequantize(&t.name).map_err(err)?;
            }
            LlamaConfig::from_gguf(&f).map_err(err)?;
            let tok = TextTokenizer::from_gguf(&f).map_err(err)?;
            let ids = tok.encode("turn left").map_err(err)?;
            tok.decode(&ids).map_err(err)?;
            Ok(())
        }),
    }
}

fn safetensors() -> Target {
    let mut s: Vec<Seed> = seeds::safetensors_files()
        .into_iter()
        .zip(["f32 f16 bf16", "unsupported dtype"])
        .map(|(b, label)| {
            seed(
                label,
                vec![file("model.safetensors", b, fields::safetensors)],
            )
        })
        .collect();
    s.push(seed(
        "PEFT adapter weights",
        vec![file(
            "model.safetensors",
            seeds::fixture("tests/fixtures/tiny_llama/lora/adapter_model.safetensors"),
            fields::safetensors,
        )],
    ));
    let sharded = seeds::sharded_safetensors()
        .into_iter()
        .map(|(name, b)| {
            if name.ends_with(".json") {
                text_file(&name, b)
            } else {
                file(&name, b, fields::safetensors)
            }
        })
        .collect();
    s.push(seed("sharded folder", sharded));
    Target {
        name: "safetensors",
        seeds: s,
        on_disk: true,
        // The file is held whole; f16/bf16 widen to f32 (2x), f32 copies (1x).
        heap_per_input_byte: 64,
        parse: Box::new(|case: &Case| {
            let path = if case.files.len() == 1 {
                case.path(&case.files[0].0)
            } else {
                case.dir.to_path_buf()
            };
            // What a model does next: ask for its tensors (an unread dtype is refused here).
            let files = SafetensorsFiles::open(path).map_err(err)?;
            for name in files.names() {
                files.get(name).map_err(err)?;
            }
            Ok(())
        }),
    }
}

fn pth(name: &'static str, key: &str, locate: Locate) -> Target {
    Target {
        name,
        seeds: vec![seed(
            key,
            vec![file("tiny.pth", seeds::tiny_pth(key), locate)],
        )],
        on_disk: false,
        // Tensors come back as f32 (up to 4x a f16 storage's bytes, strided views are refused
        // beyond their storage); the pickle's values are bounded by its memo budget.
        heap_per_input_byte: 64,
        parse: Box::new(|case: &Case| {
            TorchCheckpoint::from_bytes(case.bytes("tiny.pth"), &case.path("tiny.pth"))
                .map_err(err)?;
            Ok(())
        }),
    }
}

fn peft() -> Target {
    let config = LlamaConfig::from_hf_json(
        &Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/tiny_llama/config.json"),
    )
    .expect("tiny LLaMA config");
    let weights = seeds::fixture("tests/fixtures/tiny_llama/lora/adapter_model.safetensors");
    let real_config = seeds::fixture("tests/fixtures/tiny_llama/lora/adapter_config.json");
    let layer_config = br#"{"peft_type": "LORA", "r": 4, "lora_alpha": 16, "target_modules": ["q_proj", "v_proj"], "layers_to_transform": [0], "bias": "none"}"#.to_vec();
    let folder = |cfg: Vec<u8>| {
        vec![
            text_file("adapter_config.json", cfg),
            file(
                "adapter_model.safetensors",
                weights.clone(),
                fields::safetensors,
            ),
        ]
    };
    Target {
        name: "peft",
        seeds: vec![
            seed("tiny LLaMA adapter", folder(real_config)),
            seed("one layer, two modules", folder(layer_config)),
        ],
        on_disk: true,
        heap_per_input_byte: 64,
        parse: Box::new(move |case: &Case| {
            LoraAdapterFile::open(case.dir, &config).map_err(err)?;
            Ok(())
        }),
    }
}

fn dataset() -> Target {
    let folder = |name: &str, n: usize| {
        seeds::dataset_files(name, n)
            .into_iter()
            .map(|(name, b)| text_file(&name, b))
            .collect()
    };
    Target {
        name: "dataset",
        seeds: vec![
            seed("map2seq", folder("map2seq_unseen", 4)),
            seed("touchdown", folder("touchdown_unseen", 3)),
        ],
        on_disk: true,
        // serde_json values and the graph's maps: a few tens of bytes per input byte.
        heap_per_input_byte: 64,
        parse: Box::new(|case: &Case| {
            let name = if case.files[0].0.starts_with("map2seq") {
                DatasetName::Map2seq
            } else {
                DatasetName::Touchdown
            };
            Dataset::load(case.dir, name, Scenario::Unseen, "dev").map_err(err)?;
            Ok(())
        }),
    }
}

fn graph() -> Target {
    let folder = |name: &str, n: usize| {
        seeds::graph_files(name, n)
            .into_iter()
            .map(|(name, b)| text_file(&name, b))
            .collect()
    };
    Target {
        name: "graph",
        seeds: vec![
            seed("map2seq", folder("map2seq_unseen", 120)),
            seed("touchdown", folder("touchdown_unseen", 60)),
        ],
        on_disk: true,
        heap_per_input_byte: 64,
        parse: Box::new(|case: &Case| {
            StreetGraph::load(case.dir).map_err(err)?;
            Ok(())
        }),
    }
}

fn predictions() -> Target {
    let ds = small_map2seq();
    let seeds = seeds::prediction_files(&ds)
        .into_iter()
        .map(|b| seed("gold", vec![text_file("predictions.jsonl", b)]))
        .collect();
    Target {
        name: "predictions",
        seeds,
        on_disk: true,
        heap_per_input_byte: 64,
        parse: Box::new(move |case: &Case| {
            // Strict and --lenient, as `eval` reads them, then scored.
            let lenient = case.bytes("predictions.jsonl").len() % 2 == 1;
            let lines = read_predictions_with(
                &ds,
                &case.path("predictions.jsonl"),
                ParseOptions { lenient },
            )
            .map_err(err)?;
            evaluate_predictions(&ds, &lines).map_err(err)?;
            Ok(())
        }),
    }
}

fn trajectories() -> Target {
    let ds = small_map2seq();
    let seeds = seeds::prediction_files(&ds)
        .into_iter()
        .map(|b| seed("gold run", vec![text_file("trajectories.jsonl", b)]))
        .collect();
    Target {
        name: "trajectories",
        seeds,
        on_disk: true,
        heap_per_input_byte: 64,
        parse: Box::new(move |case: &Case| {
            read_kept(&ds, &case.path("trajectories.jsonl")).map_err(err)?;
            Ok(())
        }),
    }
}

fn images() -> Target {
    let seeds = seeds::image_files()
        .into_iter()
        .map(|b| {
            let (name, locate): (&str, Locate) = if b.starts_with(&[0xFF, 0xD8]) {
                ("pano.jpg", fields::jpeg)
            } else {
                ("pano.png", fields::png)
            };
            let mut f = file(name, b, locate);
            if name.ends_with(".png") {
                f.fixup = Some(fields::png_fix_crcs);
            }
            seed(name, vec![f])
        })
        .collect();
    Target {
        name: "images",
        seeds,
        on_disk: true,
        // See read_image: decoded pixels may be up to its ratio limit times the file; the
        // decoder holds its planes and output beside them.
        heap_per_input_byte: 4096,
        parse: Box::new(|case: &Case| {
            let name = &case.files[0].0;
            let path = case.path(name);
            let img = read_image(&path, "equirectangular panorama").map_err(err)?;
            Panorama::from_rgb("pano", &path, img.to_rgb8()).map_err(err)?;
            Ok(())
        }),
    }
}

/// The target `name` (one of [`NAMES`]).
pub fn target(name: &str) -> Option<Target> {
    Some(match name {
        "gguf" => gguf(),
        "safetensors" => safetensors(),
        "pth_legacy" => pth("pth_legacy", "legacy_hex", fields::legacy_pth),
        "pth_zip" => pth("pth_zip", "zip_hex", fields::zip),
        "peft" => peft(),
        "dataset" => dataset(),
        "graph" => graph(),
        "predictions" => predictions(),
        "trajectories" => trajectories(),
        "images" => images(),
        _ => return None,
    })
}
