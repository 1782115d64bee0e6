//! (in progress)
#[derive(clap::Args, Clone, Debug)]
pub struct EvalArgs {}
pub fn run(_a: &EvalArgs) -> anyhow::Result<()> { anyhow::bail!("not built yet") }
