//! The `scatterscan` binary: a thin shell over the library's commands.

use clap::Parser;

fn main() -> std::process::ExitCode {
    let cli = scatterscan::cli::Cli::parse();
    match scatterscan::cli::run(cli) {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(err) => {
            eprintln!("error: {err:#}");
            std::process::ExitCode::from(scatterscan::cli::exit::Exit::of(&err) as u8)
        }
    }
}
