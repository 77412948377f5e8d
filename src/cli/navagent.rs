//! The NavAgent flags of `navagent-gpu run`, and loading what they name.
use std::path::{Path, PathBuf};

use anyhow::Context;
use navagent_gpu::agent::{NavAgent, NavAgentConfig};
use navagent_gpu::gpu::Gpu;
use navagent_gpu::model::llama::{Llama, LoadOptions};
use navagent_gpu::model::topo_encoder::{TopoEncoder, TopoEncoderConfig};

/// Where weights/fetch_smollm2.sh puts the default model.
const DEFAULT_MODEL: &str = "weights/cache/SmolLM2-135M-Instruct-Q4_1.gguf";
const FETCH_SCRIPT: &str = "weights/fetch_smollm2.sh";

#[derive(clap::Args, Debug, Clone)]
pub struct NavAgentArgs {
    /// The decision LLM: a .gguf file or a Hugging Face folder. Default: SmolLM2-135M-Instruct
    /// Q4_1 from weights/fetch_smollm2.sh (fetched on first use).
    #[arg(long)]
    pub model: Option<PathBuf>,
    /// A PEFT LoRA adapter folder for the decisions.
    #[arg(long)]
    pub lora: Option<PathBuf>,
    /// Trained topology-map encoder weights (safetensors). Without them the map is off: an
    /// untrained encoder's output is zero by construction and would only cost time.
    #[arg(long)]
    pub map_weights: Option<PathBuf>,
    /// Turn the topology map off even with --map-weights (the paper's "w/o Map").
    #[arg(long)]
    pub no_map: bool,
    /// KV-cache rows per episode; an episode whose prompt outgrows it stops there.
    #[arg(long, default_value_t = 1024)]
    pub max_context: usize,
    /// Landmark phrases per instance from a VELMA-format file (`navagent-gpu landmarks`
    /// writes one; ../shared/data/landmarks/map2seq/5shot_unfiltered.json is GPT-3's).
    #[arg(long)]
    pub landmarks: Option<PathBuf>,
    #[command(flatten)]
    pub adapter: super::info::AdapterArgs,
}

pub struct Models {
    pub llm: Llama,
    pub map: Option<TopoEncoder>,
}

/// The default model, fetched with the repository's script when it is missing.
pub(crate) fn default_model() -> anyhow::Result<PathBuf> {
    let roots = [
        PathBuf::from("."),
        PathBuf::from(env!("CARGO_MANIFEST_DIR")),
    ];
    for root in &roots {
        let p = root.join(DEFAULT_MODEL);
        if p.exists() {
            return Ok(p);
        }
    }
    for root in &roots {
        let script = root.join(FETCH_SCRIPT);
        if script.exists() {
            eprintln!("fetching the default model with {} ...", script.display());
            let out = std::process::Command::new("bash").arg(&script).output()?;
            if out.status.success() {
                let path = String::from_utf8_lossy(&out.stdout)
                    .trim()
                    .lines()
                    .last()
                    .unwrap_or("")
                    .to_string();
                return Ok(PathBuf::from(path));
            }
            anyhow::bail!(
                "{} failed ({}); run it by hand to see why, or pass --model PATH",
                script.display(),
                String::from_utf8_lossy(&out.stderr).trim()
            );
        }
    }
    anyhow::bail!("the default model {DEFAULT_MODEL} is missing: run `bash {FETCH_SCRIPT}` in the repository, or pass --model PATH")
}

impl Models {
    pub fn load(args: &NavAgentArgs) -> anyhow::Result<Models> {
        let gpu = Gpu::new(&args.adapter.choice())?;
        let model = match &args.model {
            Some(p) => p.clone(),
            None => default_model()?,
        };
        let mut opts = LoadOptions::default();
        if let Some(dir) = &args.lora {
            opts.adapters.push(("decisions".into(), dir.clone()));
        }
        let llm = Llama::load(gpu.clone(), &model, &opts)
            .with_context(|| format!("loading {}", model.display()))?;
        let map = match (&args.map_weights, args.no_map) {
            (Some(path), false) => Some(load_map(&gpu, &llm, path)?),
            _ => None,
        };
        Ok(Models { llm, map })
    }

    pub fn agent(&self, args: &NavAgentArgs, batch: usize) -> anyhow::Result<NavAgent<'_>> {
        let config = NavAgentConfig {
            batch_capacity: batch,
            max_context: args.max_context,
            adapter: args.lora.as_ref().map(|_| "decisions".to_string()),
        };
        let mut agent = NavAgent::new(&self.llm, config)?;
        if let Some(map) = &self.map {
            agent = agent.with_map(map)?;
        }
        if let Some(path) = &args.landmarks {
            agent = agent.with_landmarks(navagent_gpu::agent::landmarks::read_landmarks(path)?);
        }
        Ok(agent)
    }
}

fn load_map(gpu: &std::sync::Arc<Gpu>, llm: &Llama, path: &Path) -> anyhow::Result<TopoEncoder> {
    let config = TopoEncoderConfig::for_llm(llm.config.hidden);
    Ok(TopoEncoder::load(gpu, config, path)
        .with_context(|| format!("loading map weights {}", path.display()))?)
}
