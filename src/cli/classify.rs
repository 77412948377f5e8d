//! `navagent-gpu classify --model FILE IMAGE...`: for each image, in the order given, a
//! `# <path>` line and then its top-5 ImageNet classes best first, one per line as
//! `<class index> <probability> <class name>`.
use std::io::Write;
use std::path::PathBuf;

use anyhow::Context;
use navagent_gpu::gpu::Gpu;
use navagent_gpu::model::efficientnet::{class_names, load_image, top_k, EfficientNetLite0};

use super::info::AdapterArgs;

/// Images per submission: bounds device memory (~25 MB of activations per image).
const BATCH: usize = 8;

#[derive(clap::Args, Debug)]
pub struct ClassifyArgs {
    /// EfficientNet-Lite0 PyTorch checkpoint (.pth), e.g. the path weights/fetch_efficientnet.sh prints.
    #[arg(long)]
    pub model: PathBuf,
    /// Images to classify (PNG or JPEG).
    #[arg(required = true)]
    pub images: Vec<PathBuf>,
    /// How many classes to print per image.
    #[arg(long, default_value_t = 5)]
    pub top: usize,
    #[command(flatten)]
    pub adapter: AdapterArgs,
}

pub fn classify(args: &ClassifyArgs) -> anyhow::Result<()> {
    // Decode everything first so a bad file fails before the model loads.
    let images = args
        .images
        .iter()
        .map(|p| load_image(p))
        .collect::<Result<Vec<_>, _>>()?;
    let gpu = Gpu::new(&args.adapter.config())?;
    let model = EfficientNetLite0::load(&gpu, &args.model)
        .with_context(|| format!("loading EfficientNet-Lite0 from {}", args.model.display()))?;
    let names = class_names();
    let mut out = std::io::stdout().lock();
    for (paths, batch) in args.images.chunks(BATCH).zip(images.chunks(BATCH)) {
        for (path, probs) in paths.iter().zip(model.classify(batch)?) {
            writeln!(out, "# {}", path.display())?;
            for (class, p) in top_k(&probs, args.top) {
                writeln!(out, "{class} {p:.6} {}", names[class])?;
            }
        }
    }
    Ok(())
}
