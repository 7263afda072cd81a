//! `scatterscan replay SESSION [--out DIR]`: the command line of
//! [`scatterscan::engine::replay`] (HDR merge, separation and estimation run
//! again, offline, from what a session recorded, and compared with it).
//! This module parses the flags, prints the comparison and maps failures
//! to exit statuses. User guide: `docs/replay.md`.
//!
//! Estimator settings, lowest first: the config's `[estimator]` section
//! (`--config`, else the defaults), the session's `extra.estimate`, the
//! `settings` of its stored results, `--estimator FILE`, `--gaussians`
//! ([`scatterscan::engine::settings`]).

use crate::cli::exit::{mark, Exit, ExitContext};
use scatterscan::engine::replay::{Replay, ReplayError, ReplayErrorKind, ReplayReport};
use scatterscan::engine::request::EstimatorSettings;
use scatterscan::engine::settings::SettingsLayer;
use serde_json::json;
use std::path::PathBuf;

#[derive(clap::Args, Debug)]
#[command(
    after_help = "Writes DIR/<id> for the session (and for a material session DIR/<reference id> \
too), replacing an earlier replay there. The last output line is JSON: session, out, compared, \
identical, skipped, estimator. Recorded results are compared only when the replay estimated with \
the settings they were made with. Exit status 0: replayed, and identical wherever compared; 2: \
input or settings refused; 5: failed (the replay is then marked failed with the reason); 6: \
differs; 1: another error. See docs/replay.md and docs/cli.md."
)]
pub struct Args {
    /// The session directory to replay.
    pub session: PathBuf,
    /// Where the replayed session(s) go, as DIR/<id> (default: `./replay`).
    /// An earlier replay there is replaced; any other directory of that
    /// name is an error.
    #[arg(long, default_value = "replay", value_name = "DIR")]
    pub out: PathBuf,
    /// Reference session directory for a material session (default: the
    /// one its manifest names, next to it).
    #[arg(long, value_name = "DIR")]
    pub reference: Option<PathBuf>,
    /// Service config (TOML) whose `[estimator]` section the settings start
    /// from (default: the built-in defaults); the only source of
    /// `min_progress`.
    #[arg(long, value_name = "FILE")]
    pub config: Option<PathBuf>,
    /// Estimator settings file, `.json` or `.toml`: the fields of a scan
    /// request's `estimator` (gaussians, heldout, ...), over what the
    /// session records.
    #[arg(long, value_name = "FILE")]
    pub estimator: Option<PathBuf>,
    /// Estimate with this many Gaussians (over every other setting).
    #[arg(long)]
    pub gaussians: Option<usize>,
}

/// A replay's error, marked with the exit status of its kind.
fn exit_of(e: ReplayError) -> anyhow::Error {
    let exit = match e.kind() {
        ReplayErrorKind::Refused => Exit::Usage,
        ReplayErrorKind::Failed => Exit::Failed,
        ReplayErrorKind::Other => Exit::Error,
    };
    mark(e, exit)
}

/// The settings layers the flags give, lowest first.
fn overrides(args: &Args) -> anyhow::Result<Vec<SettingsLayer>> {
    let mut overrides = Vec::new();
    if let Some(path) = &args.estimator {
        overrides.push(SettingsLayer::from_file(path).exit_with(Exit::Usage)?);
    }
    if let Some(g) = args.gaussians {
        let settings = EstimatorSettings {
            gaussians: Some(g),
            ..EstimatorSettings::default()
        };
        overrides.push(SettingsLayer::new("--gaussians", settings));
    }
    Ok(overrides)
}

/// One line per file compared or skipped, one per channel estimated.
fn print_report(report: &ReplayReport) {
    for (file, same) in &report.compared {
        println!("{} {file}", if *same { "identical" } else { "DIFFERS  " });
    }
    for file in &report.skipped {
        println!("skipped   {file} (recorded with other estimator settings)");
    }
    if let Some(s) = &report.summary {
        for c in s["channels"].as_array().into_iter().flatten() {
            println!(
                "channel {}: rel. residual {:.3e}, held-out rel. RMSE {}, sigmas (px) {}",
                c["channel"].as_str().unwrap_or("?"),
                c["rel_residual"].as_f64().unwrap_or(f64::NAN),
                c["heldout_rel_rmse"]
                    .as_f64()
                    .map_or("-".into(), |v| format!("{v:.3e}")),
                c["sigmas_px"]
            );
        }
    }
}

pub fn run(args: Args) -> anyhow::Result<()> {
    crate::cli::serve::init_logging(false);
    let config = crate::cli::serve::load_config(args.config.as_ref())?;
    let overrides = overrides(&args)?;
    let replay = Replay::prepare(
        &args.session,
        &args.out,
        args.reference.as_deref(),
        &config,
        &overrides,
    )
    .map_err(exit_of)?;
    for note in replay.notes() {
        eprintln!("note: {note}");
    }
    let report = replay.run().map_err(exit_of)?;
    print_report(&report);
    let identical = report.identical();
    println!(
        "{}",
        json!({
            "session": args.session,
            "out": report.out,
            "compared": report.compared.len(),
            "identical": identical,
            "skipped": report.skipped.len(),
            "estimator": report.estimator,
        })
    );
    if !identical {
        return Err(mark(
            anyhow::anyhow!(
                "the replay differs from the recorded results (see the lines marked DIFFERS)"
            ),
            Exit::Differs,
        ));
    }
    Ok(())
}
