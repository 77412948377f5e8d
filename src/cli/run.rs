//! `navagent-gpu run` (placeholder until the nav layer lands; replaced by its author)
#[derive(clap::Args, Debug)]
pub struct RunArgs {}

pub fn run(_args: &RunArgs) -> anyhow::Result<()> {
    anyhow::bail!("run is not wired yet")
}
