//! The `scatterscan` binary: the command line over the library
//! (`scatterscan-core`, named `scatterscan`). One module per command in
//! `cli`; no measurement logic lives here.

use clap::Parser;

mod cli;

fn main() -> std::process::ExitCode {
    let cli = cli::Cli::parse();
    match cli::run(cli) {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(err) => {
            eprintln!("error: {err:#}");
            std::process::ExitCode::from(cli::exit::Exit::of(&err) as u8)
        }
    }
}
