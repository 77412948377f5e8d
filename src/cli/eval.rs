//! `navagent-gpu eval` (placeholder until the nav layer lands; replaced by its author)
#[derive(clap::Args, Debug)]
pub struct EvalArgs {}

pub fn eval(_args: &EvalArgs) -> anyhow::Result<()> {
    anyhow::bail!("eval is not wired yet")
}
