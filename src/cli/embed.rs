//! `navagent-gpu embed --model DIR TEXT...`: one JSON array per text, the L2-normalised
//! sentence embedding (mean-pooled BERT token features), in the order given.
use std::io::Write;
use std::path::PathBuf;

use anyhow::Context;
use navagent_gpu::gpu::Gpu;
use navagent_gpu::model::bert::BertEncoder;

use super::info::AdapterArgs;

#[derive(clap::Args, Debug)]
pub struct EmbedArgs {
    /// Model directory with config.json, model.safetensors and tokenizer.json (for
    /// all-MiniLM-L6-v2, the directory weights/fetch_minilm.sh prints).
    #[arg(long)]
    pub model: PathBuf,
    /// Texts to embed (batched together; output lines follow their order).
    #[arg(required = true)]
    pub texts: Vec<String>,
    #[command(flatten)]
    pub adapter: AdapterArgs,
}

pub fn embed(args: &EmbedArgs) -> anyhow::Result<()> {
    let gpu = Gpu::new(&args.adapter.config())?;
    let encoder = BertEncoder::load(gpu, &args.model)
        .with_context(|| format!("loading the text encoder from {}", args.model.display()))?;
    let texts: Vec<&str> = args.texts.iter().map(String::as_str).collect();
    let embeddings = encoder.embed(&texts)?;
    let mut out = std::io::stdout().lock();
    for e in &embeddings {
        writeln!(out, "{}", serde_json::to_string(e)?)?;
    }
    Ok(())
}
