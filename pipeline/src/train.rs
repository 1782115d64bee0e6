//! (in progress)
#[derive(clap::Args, Clone, Debug)]
pub struct TrainArgs {}
pub fn run(_a: &TrainArgs) -> anyhow::Result<()> { anyhow::bail!("not built yet") }
