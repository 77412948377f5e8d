//! `navagent-gpu recognize --image FILE --landmark TEXT... [--panorama --heading DEG]
//! [--pano-yaw DEG] [--tau T]`: each landmark's zero-shot score (per view for a panorama) as
//! `<landmark>\t<score>` or `<landmark>\tleft <s>\tfront <s>\tright <s>`, then the verbalized
//! lines. A photo counts as the front view; a panorama is cut into left/front/right 60° views.
use std::io::Write;
use std::path::PathBuf;

use anyhow::{bail, Context};
use navagent_gpu::agent::vision::VisionObserver;
use navagent_gpu::gpu::Gpu;
use navagent_gpu::model::bert::BertEncoder;
use navagent_gpu::model::efficientnet::EfficientNetLite0;
use navagent_gpu::model::image_file::read_image;
use navagent_gpu::model::panorama::{Panorama, View};
use navagent_gpu::model::recognizer::zero_shot::view_score;
use navagent_gpu::model::recognizer::{
    image_regions, load_photo, verbalize_scores, Calibration, ZeroShotScorer, TAU_DEFAULT,
};

use super::info::AdapterArgs;

/// Images per forward: bounds device memory (~25 MB of activations per image).
const BATCH: usize = 8;

#[derive(clap::Args, Debug)]
pub struct RecognizeArgs {
    /// Photo (or, with --panorama, an equirectangular 2:1 panorama), PNG or JPEG.
    #[arg(long)]
    pub image: PathBuf,
    /// Landmark phrases to look for, e.g. --landmark "a bus" "a traffic light".
    #[arg(long, required = true, num_args = 1..)]
    pub landmark: Vec<String>,
    /// The image is a panorama: score its left/front/right views at --heading.
    #[arg(long)]
    pub panorama: bool,
    /// Agent heading in degrees clockwise from north (with --panorama).
    #[arg(long, default_value_t = 0.0)]
    pub heading: f64,
    /// The panorama's yaw (Touchdown nodes.txt's pano_yaw_angle), degrees.
    #[arg(long, default_value_t = 0.0)]
    pub pano_yaw: f64,
    /// Score a landmark must pass to be verbalized (paper: 0.8).
    #[arg(long, default_value_t = TAU_DEFAULT)]
    pub tau: f32,
    /// EfficientNet-Lite0 checkpoint (weights/fetch_efficientnet.sh).
    #[arg(
        long,
        default_value = "weights/cache/efficientnet/efficientnet-lite0-57934424.pth"
    )]
    pub efficientnet: PathBuf,
    /// all-MiniLM-L6-v2 folder (weights/fetch_minilm.sh).
    #[arg(long, default_value = "weights/cache/minilm")]
    pub minilm: PathBuf,
    #[command(flatten)]
    pub adapter: AdapterArgs,
}

/// The decoded input: a panorama, or a photo's classifier regions.
enum Input {
    Panorama(Panorama),
    Photo(Vec<Vec<f32>>),
}

pub fn recognize(args: &RecognizeArgs) -> anyhow::Result<()> {
    for (path, script) in [
        (&args.efficientnet, "weights/fetch_efficientnet.sh"),
        (&args.minilm, "weights/fetch_minilm.sh"),
    ] {
        if !path.exists() {
            bail!("{} is missing: run {script} to fetch it", path.display());
        }
    }
    // The image first: a bad file fails before the two models load (~20 s on a CPU).
    let input = if args.panorama {
        let img = read_image(&args.image, "equirectangular panorama")?;
        Input::Panorama(Panorama::from_rgb("cli", &args.image, img.to_rgb8())?)
    } else {
        let img = load_photo(&args.image)?;
        let regions =
            image_regions(&img).map_err(|m| anyhow::anyhow!("{}: {m}", args.image.display()))?;
        Input::Photo(regions)
    };
    let gpu = Gpu::new(&args.adapter.config())?;
    let image = EfficientNetLite0::load(&gpu, &args.efficientnet)
        .with_context(|| format!("loading {}", args.efficientnet.display()))?;
    let text = BertEncoder::load(gpu.clone(), &args.minilm)
        .with_context(|| format!("loading {}", args.minilm.display()))?;
    let scorer = ZeroShotScorer::new(&text, Calibration::DEFAULT)?;
    let phrases: Vec<&str> = args.landmark.iter().map(|s| s.as_str()).collect();
    let mut out = std::io::stdout().lock();

    let (views, scores): (Vec<View>, Vec<Vec<f32>>) = match input {
        Input::Panorama(pano) => {
            let mut obs = VisionObserver::new(&image, &text, &scorer, PathBuf::new());
            obs.tau = args.tau;
            let v = obs.views(&pano, args.heading, args.pano_yaw)?;
            let landmarks: Vec<String> = args.landmark.clone();
            (View::ALL.to_vec(), obs.score(&landmarks, &v.probs)?)
        }
        Input::Photo(regions) => {
            let mut probs = Vec::new();
            for chunk in regions.chunks(BATCH) {
                probs.extend(image.classify(chunk)?);
            }
            let weights = scorer.phrase_weights(&text, &phrases)?;
            let scores = weights
                .iter()
                .map(|w| vec![view_score(&probs, w).0])
                .collect();
            (vec![View::Front], scores)
        }
    };
    for (l, s) in phrases.iter().zip(&scores) {
        if views.len() == 1 {
            writeln!(out, "{l}\t{:.4}", s[0])?;
        } else {
            let cols: Vec<String> = views
                .iter()
                .zip(s)
                .map(|(v, x)| format!("{} {x:.4}", v.name()))
                .collect();
            writeln!(out, "{l}\t{}", cols.join("\t"))?;
        }
    }
    for line in verbalize_scores(&phrases, &views, &scores, args.tau) {
        writeln!(out, "{line}")?;
    }
    Ok(())
}
