//! `navagent-gpu bench`
#[derive(clap::Args, Debug)]
pub struct BenchArgs {}

pub fn bench(_args: &BenchArgs) -> anyhow::Result<()> {
    anyhow::bail!("bench is being written")
}
