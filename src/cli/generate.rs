//! `navagent-gpu generate`: continue a prompt with a LLaMA-family model (GGUF file or HF folder).
use std::path::PathBuf;

use anyhow::Context;
use navagent_gpu::gpu::{format_kernel_times, Gpu};
use navagent_gpu::model::llama::{GenerateOptions, Llama, LoadOptions, Sampling};

#[derive(clap::Args, Debug)]
pub struct GenerateArgs {
    /// A .gguf file (llama architecture) or a Hugging Face folder (config.json, model.safetensors).
    #[arg(long)]
    pub model: PathBuf,
    #[arg(long)]
    pub prompt: String,
    /// Wrap the prompt in the model's chat template (ChatML) as one user message.
    #[arg(long)]
    pub chat: bool,
    #[arg(long, default_value_t = 64)]
    pub max_tokens: usize,
    /// 0 = greedy and deterministic; above 0 samples (1 = the model's own distribution).
    #[arg(long, default_value_t = 0.0, value_parser = parse_temperature, allow_hyphen_values = true)]
    pub temperature: f32,
    /// Keep the k most likely tokens when sampling (0 = all).
    #[arg(long, default_value_t = 0)]
    pub top_k: usize,
    /// Nucleus sampling threshold, in (0, 1] (1 = off).
    #[arg(long, default_value_t = 1.0, value_parser = parse_top_p, allow_hyphen_values = true)]
    pub top_p: f32,
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// A PEFT LoRA adapter folder, as NAME=DIR (repeatable).
    #[arg(long = "lora", value_name = "NAME=DIR")]
    pub lora: Vec<String>,
    /// Which loaded LoRA adapter this request uses (default: the first one given).
    #[arg(long)]
    pub use_lora: Option<String>,
    /// Fold the (single) LoRA adapter into the weights on load.
    #[arg(long)]
    pub merge_lora: bool,
    /// Time every dispatch and print device time per kernel (and grid) to stderr; each
    /// dispatch then runs in its own timed pass, so tokens/s drop, and on lavapipe a
    /// kernel's first call includes compiling it.
    #[arg(long)]
    pub profile: bool,
    #[command(flatten)]
    pub adapter: super::info::AdapterArgs,
}

/// `--temperature`: a finite number ≥ 0 (a negative one divides the logits by a negative,
/// NaN makes every probability NaN).
fn parse_temperature(s: &str) -> Result<f32, String> {
    match s.trim().parse::<f32>() {
        Ok(t) if t.is_finite() && t >= 0.0 => Ok(t),
        _ => Err(format!(
            "{s:?} is no temperature: use 0 = greedy, or a finite number above 0 to sample (e.g. 0.7)"
        )),
    }
}

/// `--top-p`: a probability mass in (0, 1].
fn parse_top_p(s: &str) -> Result<f32, String> {
    match s.trim().parse::<f32>() {
        Ok(p) if p > 0.0 && p <= 1.0 => Ok(p),
        _ => Err(format!(
            "{s:?} is no nucleus threshold: use a number above 0 and at most 1 (1 = off)"
        )),
    }
}

pub fn generate(args: &GenerateArgs) -> anyhow::Result<()> {
    let gpu = Gpu::new(&args.adapter.config())?;
    if args.profile {
        gpu.set_profiling(true)?;
    }
    let adapters = args
        .lora
        .iter()
        .map(|s| {
            let (name, dir) = s.split_once('=').unwrap_or(("lora", s));
            (name.to_string(), PathBuf::from(dir))
        })
        .collect::<Vec<_>>();
    let first = adapters.first().map(|(n, _)| n.clone());
    let opts = LoadOptions {
        adapters,
        merge_lora: args.merge_lora,
    };
    let model = Llama::load(gpu, &args.model, &opts)
        .with_context(|| format!("loading {}", args.model.display()))?;
    let tok = model
        .tokenizer
        .as_ref()
        .context("the model has no tokenizer (an HF folder needs tokenizer.json)")?;
    let text = if args.chat {
        tok.chat_prompt(&[("user", &args.prompt)])
    } else {
        args.prompt.clone()
    };
    let ids = tok.encode(&text)?;
    // Before any work: the KV cache is sized for the prompt plus --max-tokens.
    let ctx = model.context_length();
    if ids.len() + args.max_tokens.min(ctx + 1) > ctx {
        anyhow::bail!(
            "the prompt ({} tokens) + --max-tokens {} exceed the model's context of {ctx} tokens \
             (context_length of {}); {}",
            ids.len(),
            args.max_tokens,
            args.model.display(),
            if ids.len() >= ctx {
                "shorten the prompt".to_string()
            } else {
                format!("use --max-tokens {} or less", ctx - ids.len())
            }
        );
    }
    let gen_opts = GenerateOptions {
        max_tokens: args.max_tokens,
        sampling: Sampling {
            temperature: args.temperature,
            top_k: args.top_k,
            top_p: args.top_p,
            seed: args.seed,
        },
        stop: Vec::new(),
        adapter: if args.merge_lora {
            None
        } else {
            args.use_lora.clone().or(first)
        },
    };
    let out = model.generate(&ids, &gen_opts)?;
    println!("{}", tok.decode(&out.tokens)?);
    eprintln!(
        "prefill {} tokens at {:.1} tokens/s, decode {} tokens at {:.1} tokens/s",
        out.prompt_tokens,
        out.prompt_tokens as f64 / out.prefill_secs.max(1e-9),
        out.decode_steps,
        out.decode_steps as f64 / out.decode_secs.max(1e-9)
    );
    if args.profile {
        eprint!("{}", format_kernel_times(&model.gpu.kernel_times(true)));
    }
    Ok(())
}
