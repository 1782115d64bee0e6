//! `neft bench`: throughput and latency, printed (benchmarks, not tests).

mod data;
mod model;
mod parse;
mod render;
mod serve;

#[derive(clap::Subcommand)]
pub enum BenchCommand {
    /// Reading and retiming speed of a data folder.
    Data(data::BenchDataArgs),
    /// Training throughput and prediction latency of the models.
    Model(model::BenchModelArgs),
    /// Rendering speed (built-in and Blender).
    Render(render::BenchRenderArgs),
    /// That every reader parses in linear time (inputs of size S and 2S).
    Parse(parse::BenchParseArgs),
    /// Live prediction over a delayed link: the viewer's error and the server's cost.
    Serve(serve::BenchServeArgs),
}

pub fn run(c: &BenchCommand) -> anyhow::Result<()> {
    match c {
        BenchCommand::Data(a) => data::run(a),
        BenchCommand::Model(a) => model::run(a),
        BenchCommand::Render(a) => render::run(a),
        BenchCommand::Parse(a) => parse::run(a),
        BenchCommand::Serve(a) => serve::run(a),
    }
}
