use clap::{Parser, Subcommand};

mod cli;

#[derive(Parser)]
#[command(
    name = "navagent-gpu",
    version,
    about = "NavAgent urban vision-and-language navigation on any GPU (wgpu + WGSL)"
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// List every adapter, the chosen one, its limits and features.
    Info(cli::info::InfoArgs),
    /// Time each kernel against a CPU baseline measured in the same run.
    Bench(cli::bench::BenchArgs),
    /// Score predicted trajectories on a dataset split (TC, SPD, KPA, nDTW, SED).
    Eval(cli::eval::EvalArgs),
    /// Run agents over episodes of a split (with no arguments: the embedded sample).
    Run(cli::run::RunArgs),
    /// Print the L2-normalised BERT sentence embedding of each text as a JSON array.
    Embed(cli::embed::EmbedArgs),
    /// Print the top-5 ImageNet classes of each image (EfficientNet-Lite0).
    Classify(cli::classify::ClassifyArgs),
    /// Score landmark phrases in a photo or panorama views (zero-shot recognizer) and verbalize.
    Recognize(cli::recognize::RecognizeArgs),
    /// Continue a prompt with a LLaMA-family model (GGUF or Hugging Face folder).
    Generate(cli::generate::GenerateArgs),
    /// Extract the landmark phrases of a split's instructions with the LLM (VELMA format).
    Landmarks(cli::landmarks::LandmarksArgs),
    /// Join the trajectories files of a sharded run (`run --shard K/N`) and score the whole.
    Merge(cli::merge::MergeArgs),
    /// Write the HTML report of a trajectories file: metrics, failure breakdown, maps, steps.
    Report(cli::report::ReportArgs),
    /// LoRA-train the decision LLM on teacher-forced gold episodes (leak-free instances only).
    Train(cli::train::TrainArgs),
    /// Write synthetic episodes (seen-area routes, instructions made from them) to inspect.
    Synth(cli::synth::SynthArgs),
}

fn main() {
    // Before any thread exists: it sets an environment variable the Vulkan loader reads.
    navagent_gpu::gpu::quiet_headless_vulkan_layers();
    // A benchmark may re-invoke this binary to time its CPU baseline in a separate process.
    navagent_gpu::bench::serve_baseline_request();
    let cli = Cli::parse();
    let result = match cli.command {
        Command::Info(args) => cli::info::info(&args),
        Command::Bench(args) => cli::bench::bench(&args),
        Command::Eval(args) => cli::eval::eval(&args),
        Command::Run(args) => cli::run::run(&args),
        Command::Embed(args) => cli::embed::embed(&args),
        Command::Classify(args) => cli::classify::classify(&args),
        Command::Recognize(args) => cli::recognize::recognize(&args),
        Command::Generate(args) => cli::generate::generate(&args),
        Command::Landmarks(args) => cli::landmarks::landmarks(&args),
        Command::Merge(args) => cli::merge::merge(&args),
        Command::Report(args) => cli::report::report(&args),
        Command::Train(args) => cli::train::train(&args),
        Command::Synth(args) => cli::synth::synth(&args),
    };
    if let Err(err) = result {
        eprintln!("error: {}", cli::error_text(&err));
        std::process::exit(1);
    }
}
