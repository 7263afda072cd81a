//! Command-line commands, one module each. Each owns its argument struct and
//! a `run` function; this file only dispatches.

use clap::{Parser, Subcommand};

pub mod patterns;

#[derive(Parser, Debug)]
#[command(name = "scatterscan", version, about = "Measure heterogeneous subsurface scattering with structured light")]
pub struct Cli {
    #[command(subcommand)]
    pub command: Command,
}

#[derive(Subcommand, Debug)]
pub enum Command {
    /// Write every projector pattern as a PNG plus an index JSON.
    Patterns(patterns::Args),
}

pub fn run(cli: Cli) -> anyhow::Result<()> {
    match cli.command {
        Command::Patterns(args) => patterns::run(args),
    }
}
