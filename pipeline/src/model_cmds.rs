//! (in progress)
#[derive(clap::Args, Clone, Debug)]
pub struct PredictArgs {}
#[derive(clap::Args, Clone, Debug)]
pub struct BenchModelArgs {}
pub fn predict(_a: &PredictArgs) -> anyhow::Result<()> { anyhow::bail!("not built yet") }
pub fn bench(_a: &BenchModelArgs) -> anyhow::Result<()> { anyhow::bail!("not built yet") }
