//! The NavAgent flags of `navagent-gpu run`, and loading what they name.
use std::path::{Path, PathBuf};

use anyhow::Context;
use navagent_gpu::agent::choice::DecisionRule;
use navagent_gpu::agent::landmarks::{fnv1a64, TrainedAdapter};
use navagent_gpu::agent::vision::{MissingPanorama, VisionObserver};
use navagent_gpu::agent::{NavAgent, NavAgentConfig};
use navagent_gpu::gpu::Gpu;
use navagent_gpu::model::bert::BertEncoder;
use navagent_gpu::model::efficientnet::EfficientNetLite0;
use navagent_gpu::model::llama::{Llama, LoadOptions};
use navagent_gpu::model::recognizer::{Calibration, ZeroShotScorer};
use navagent_gpu::model::topo_encoder::{TopoEncoder, TopoEncoderConfig};

/// The LoRA adapter `navagent-gpu train` made for the default model (weights/README.md).
const SHIPPED_LORA: &str = "weights/navagent-lora";

/// Where weights/fetch_smollm2.sh puts the default model.
const DEFAULT_MODEL: &str = "weights/cache/SmolLM2-135M-Instruct-Q4_1.gguf";
const FETCH_SCRIPT: &str = "weights/fetch_smollm2.sh";

#[derive(clap::Args, Debug, Clone)]
pub struct NavAgentArgs {
    /// The decision LLM: a .gguf file or a Hugging Face folder. Default: SmolLM2-135M-Instruct
    /// Q4_1 from weights/fetch_smollm2.sh (fetched on first use).
    #[arg(long)]
    pub model: Option<PathBuf>,
    /// A PEFT LoRA adapter folder for the decisions. Default: the adapter trained for the
    /// default model and shipped in weights/navagent-lora (see weights/README.md), when present.
    #[arg(long)]
    pub lora: Option<PathBuf>,
    /// The paper's zero-shot setting: the base model without the shipped adapters (decisions,
    /// and the landmark extractor of a run with --panoramas and no --landmarks file).
    #[arg(long, conflicts_with = "lora")]
    pub zero_shot: bool,
    /// Trained topology-map encoder weights (safetensors). Without them the map is off: an
    /// untrained encoder's output is zero by construction and would only cost time.
    #[arg(long)]
    pub map_weights: Option<PathBuf>,
    /// Turn the topology map off even with --map-weights (the paper's "w/o Map").
    #[arg(long)]
    pub no_map: bool,
    /// How the next action is read from the LLM: `velma` (the reference's rule: the most
    /// likely next token over the whole vocabulary, " turn" as turn_around, any other word as
    /// forward) or `constrained` (the most likely of the five action words).
    #[arg(long, value_enum, default_value = "velma")]
    pub decision: DecisionArg,
    /// KV-cache rows per episode; an episode whose prompt outgrows it stops there.
    #[arg(long, default_value_t = 1024)]
    pub max_context: usize,
    /// Landmark phrases per instance from a VELMA-format file (`navagent-gpu landmarks`
    /// writes one; ../shared/data/landmarks/map2seq/5shot_unfiltered.json is GPT-3's).
    #[arg(long)]
    pub landmarks: Option<PathBuf>,
    /// Folder of equirectangular panoramas (`<panoid>.jpg`): turns on the landmark recognizer.
    /// Without it the agent runs on map and text alone.
    #[arg(long)]
    pub panoramas: Option<PathBuf>,
    /// Keep panoramas off even when --panoramas is given (the paper's "w/o GLIP").
    #[arg(long)]
    pub no_recognizer: bool,
    /// Recognizer score above which a landmark is verbalized (paper: 0.8).
    #[arg(long, default_value_t = navagent_gpu::model::recognizer::TAU_DEFAULT)]
    pub tau: f32,
    /// What a missing or unreadable panorama does: `fail` stops the run naming the file;
    /// `blind` runs that step without vision and counts it in the report.
    #[arg(long, value_enum, default_value = "fail")]
    pub missing_panorama: MissingPanoramaArg,
    /// EfficientNet-Lite0 weights for the recognizer (default: weights/fetch_efficientnet.sh's).
    #[arg(long)]
    pub efficientnet: Option<PathBuf>,
    /// MiniLM folder for the recognizer (default: weights/fetch_minilm.sh's).
    #[arg(long)]
    pub minilm: Option<PathBuf>,
    #[command(flatten)]
    pub adapter: super::info::AdapterArgs,
}

#[derive(Clone, Copy, Debug, clap::ValueEnum)]
pub enum MissingPanoramaArg {
    Fail,
    Blind,
}

impl From<MissingPanoramaArg> for MissingPanorama {
    fn from(a: MissingPanoramaArg) -> Self {
        match a {
            MissingPanoramaArg::Fail => MissingPanorama::Fail,
            MissingPanoramaArg::Blind => MissingPanorama::Blind,
        }
    }
}

#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum DecisionArg {
    Velma,
    Constrained,
}

impl From<DecisionArg> for DecisionRule {
    fn from(a: DecisionArg) -> Self {
        match a {
            DecisionArg::Velma => DecisionRule::Velma,
            DecisionArg::Constrained => DecisionRule::Constrained,
        }
    }
}

/// The recognizer's models, loaded only when panoramas are given.
pub struct VisionModels {
    pub image: EfficientNetLite0,
    pub text: BertEncoder,
    pub scorer: ZeroShotScorer,
    pub dir: PathBuf,
}

pub struct Models {
    pub llm: Llama,
    pub model_path: PathBuf,
    pub map: Option<TopoEncoder>,
    pub vision: Option<VisionModels>,
    /// The extractor adapter loaded into `llm`, for runs that extract their landmarks.
    pub landmark_adapter: Option<TrainedAdapter>,
}

/// A fetched weight file: the flag's value, else the fetch script's output path.
fn fetched(flag: &Option<PathBuf>, default: &str, script: &str) -> anyhow::Result<PathBuf> {
    if let Some(p) = flag {
        return Ok(p.clone());
    }
    for root in [
        PathBuf::from("."),
        PathBuf::from(env!("CARGO_MANIFEST_DIR")),
    ] {
        if root.join(default).exists() {
            return Ok(root.join(default));
        }
    }
    anyhow::bail!("{default} is missing: run `bash {script}` in the repository, or pass its flag")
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

/// The decisions' adapter: --lora, else the shipped one when the model is the default (an
/// adapter only fits the model it was trained on), unless --zero-shot.
pub fn decision_lora(args: &NavAgentArgs) -> Option<PathBuf> {
    if args.lora.is_some() || args.zero_shot {
        return args.lora.clone();
    }
    if args.model.is_some() {
        return None;
    }
    shipped_adapter(SHIPPED_LORA)
}

/// The landmark extractor's adapter `train --task landmarks` made for the default model
/// (weights/README.md).
pub const SHIPPED_LANDMARK_LORA: &str = "weights/landmark-lora";
/// Its name among the LLM's adapters.
const LANDMARK_ADAPTER: &str = "landmarks";

/// A shipped adapter folder (`weights/…`), from the working directory or else the checkout.
pub fn shipped_adapter(relative: &str) -> Option<PathBuf> {
    [
        PathBuf::from("."),
        PathBuf::from(env!("CARGO_MANIFEST_DIR")),
    ]
    .iter()
    .map(|root| root.join(relative))
    .find(|p| p.join("adapter_config.json").exists())
}

/// The landmark adapter in `dir` by the name it is loaded under and a digest of its files (the
/// extraction cache's key).
pub fn landmark_adapter(dir: &Path) -> anyhow::Result<TrainedAdapter> {
    let mut bytes = Vec::new();
    for name in ["adapter_config.json", "adapter_model.safetensors"] {
        let path = dir.join(name);
        bytes.extend(std::fs::read(&path).with_context(|| {
            format!(
                "reading the landmark adapter's {} (a PEFT folder from `train --task landmarks`)",
                path.display()
            )
        })?);
    }
    Ok(TrainedAdapter {
        name: LANDMARK_ADAPTER.to_string(),
        digest: fnv1a64(&bytes),
    })
}

impl Models {
    pub fn load(args: &NavAgentArgs) -> anyhow::Result<Models> {
        let gpu = Gpu::new(&args.adapter.config())?;
        let model = match &args.model {
            Some(p) => p.clone(),
            None => default_model()?,
        };
        let mut opts = LoadOptions::default();
        match decision_lora(args) {
            Some(dir) => {
                eprintln!("decisions: LoRA adapter {}", dir.display());
                opts.adapters.push(("decisions".into(), dir));
            }
            None => eprintln!("decisions: the base model (zero-shot)"),
        }
        // With panoramas and no --landmarks file, the run extracts the phrases itself: with the
        // shipped extractor adapter for the default model, unless --zero-shot.
        let extracts = args.panoramas.is_some() && !args.no_recognizer && args.landmarks.is_none();
        let landmark_lora = match extracts && args.model.is_none() && !args.zero_shot {
            true => shipped_adapter(SHIPPED_LANDMARK_LORA),
            false => None,
        };
        let landmark = landmark_lora.as_deref().map(landmark_adapter).transpose()?;
        if let (Some(a), Some(dir)) = (&landmark, &landmark_lora) {
            eprintln!("landmark extraction: LoRA adapter {}", dir.display());
            opts.adapters.push((a.name.clone(), dir.clone()));
        }
        let llm = Llama::load(gpu.clone(), &model, &opts)
            .with_context(|| format!("loading {}", model.display()))?;
        let map = match (&args.map_weights, args.no_map) {
            (Some(path), false) => Some(load_map(&gpu, &llm, path)?),
            _ => None,
        };
        let vision = match (&args.panoramas, args.no_recognizer) {
            (Some(dir), false) => {
                let image_path = fetched(
                    &args.efficientnet,
                    "weights/cache/efficientnet/efficientnet-lite0-57934424.pth",
                    "weights/fetch_efficientnet.sh",
                )?;
                let text_dir = fetched(
                    &args.minilm,
                    "weights/cache/minilm",
                    "weights/fetch_minilm.sh",
                )?;
                let image = EfficientNetLite0::load(&gpu, &image_path)?;
                let text = BertEncoder::load(gpu.clone(), &text_dir)?;
                let scorer = ZeroShotScorer::new(&text, Calibration::DEFAULT)?;
                Some(VisionModels {
                    image,
                    text,
                    scorer,
                    dir: dir.clone(),
                })
            }
            _ => None,
        };
        Ok(Models {
            llm,
            model_path: model,
            map,
            vision,
            landmark_adapter: landmark,
        })
    }

    pub fn agent(&self, args: &NavAgentArgs, batch: usize) -> anyhow::Result<NavAgent<'_>> {
        let config = NavAgentConfig {
            batch_capacity: batch,
            max_context: args.max_context,
            adapter: decision_lora(args).map(|_| "decisions".to_string()),
        };
        let mut agent = NavAgent::new(&self.llm, config)?.with_decision(args.decision.into());
        eprintln!("decision rule: {:?}", agent.decision());
        if let Some(map) = &self.map {
            agent = agent.with_map(map)?;
        }
        if let Some(path) = &args.landmarks {
            let phrases = navagent_gpu::agent::landmarks::read_landmarks(path)
                .context("--landmarks (a VELMA landmark file)")?;
            agent = agent.with_landmarks(phrases);
        }
        if let Some(v) = &self.vision {
            let mut observer = VisionObserver::new(&v.image, &v.text, &v.scorer, v.dir.clone());
            observer.tau = args.tau;
            observer.missing = args.missing_panorama.into();
            agent = agent.with_observer(Box::new(observer));
        }
        Ok(agent)
    }

    /// Landmark phrases for `dataset`'s instructions with the LLM extractor (cached on disk),
    /// for a run with panoramas but no --landmarks file.
    pub fn extract_landmarks(
        &self,
        dataset: &navagent_gpu::nav::Dataset,
    ) -> anyhow::Result<std::collections::HashMap<String, Vec<String>>> {
        use navagent_gpu::agent::landmarks::{ExtractorConfig, LandmarkExtractor};
        let config = ExtractorConfig {
            cache_dir: Some(PathBuf::from("weights/cache/landmarks")),
            adapter: self.landmark_adapter.clone(),
            ..Default::default()
        };
        let extractor = LandmarkExtractor::new(&self.llm, &self.model_path, config)?;
        let items: Vec<(String, String)> = dataset
            .instances
            .iter()
            .map(|i| (i.id.clone(), i.navigation_text.clone()))
            .collect();
        let (out, stats) = extractor.extract(&items, |_, _| {})?;
        eprintln!(
            "landmarks: {} instructions ({} cached) in {:.1} s",
            stats.instructions, stats.cached, stats.secs
        );
        Ok(out.into_iter().map(|e| (e.id, e.landmarks)).collect())
    }
}

fn load_map(gpu: &std::sync::Arc<Gpu>, llm: &Llama, path: &Path) -> anyhow::Result<TopoEncoder> {
    let config = TopoEncoderConfig::for_llm(llm.config.hidden);
    TopoEncoder::load(gpu, config, path)
        .with_context(|| format!("loading map weights {}", path.display()))
}
