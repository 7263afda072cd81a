//! Command-line commands, one module each. Each owns its argument struct and
//! a `run` function; this file only dispatches.

use clap::{Parser, Subcommand};

pub mod bench;
pub mod calibrate;
pub mod cameras;
pub mod demo;
pub mod exit;
pub mod export_sss;
pub mod patterns;
pub mod render;
pub mod replay;
pub mod scan;
pub mod serve;
pub mod show;

#[derive(Parser, Debug)]
#[command(
    name = "scatterscan",
    version,
    about = "Measure heterogeneous subsurface scattering with structured light"
)]
pub struct Cli {
    #[command(subcommand)]
    pub command: Command,
}

#[derive(Subcommand, Debug)]
pub enum Command {
    /// Write every projector pattern as a PNG plus an index JSON.
    Patterns(patterns::Args),
    /// Reference capture and material scan on the simulated rig, with a summary.
    Demo(demo::Args),
    /// Run the capture service (HTTP API); no config: the simulated rig.
    Serve(serve::Args),
    /// Start a scan on a running service and follow it with a progress bar.
    Scan(scan::Args),
    /// Re-run HDR, separation and estimation offline from a recorded session.
    Replay(replay::Args),
    /// Predict the subsurface (or total) image under a light from a stored estimate (EXR + PNG).
    Render(render::Args),
    /// Write a session's stored estimate as a LinSSS `.sss` file.
    ExportSss(export_sss::Args),
    /// Put one pattern on the projector and hold it (rig alignment).
    Show(show::Args),
    /// Measure the projector's latency and response; recommend the settle time.
    Calibrate(calibrate::Args),
    /// Benchmarks on synthetic data (`bench estimator`).
    Bench(bench::Args),
    /// List the cameras every compiled-in backend finds.
    Cameras(cameras::Args),
}

pub fn run(cli: Cli) -> anyhow::Result<()> {
    match cli.command {
        Command::Patterns(args) => patterns::run(args),
        Command::Demo(args) => demo::run(args),
        Command::Serve(args) => serve::run(args),
        Command::Scan(args) => scan::run(args),
        Command::Replay(args) => replay::run(args),
        Command::Render(args) => render::run(args),
        Command::ExportSss(args) => export_sss::run(args),
        Command::Show(args) => show::run(args),
        Command::Calibrate(args) => calibrate::run(args),
        Command::Bench(args) => bench::run(args),
        Command::Cameras(args) => cameras::run(args),
    }
}
