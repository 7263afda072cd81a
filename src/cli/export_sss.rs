//! `scatterscan export-sss SESSION --out FILE.sss`: the estimate stored in a
//! session as a LinSSS `.sss` file: the same bytes the engine stores as
//! `results/estimate.sss` after every estimation
//! ([`scatterscan::engine::process::SSS_FILE`]), for sessions estimated before
//! that file existed or to put it elsewhere. Written atomically. The last
//! output line is one JSON object: `session`, `out`, `channels`,
//! `gaussians`, `width`, `height`.

use anyhow::Context;
use scatterscan::engine::process;
use scatterscan::session::atomic::write_atomic;
use serde_json::json;
use std::path::PathBuf;

#[derive(clap::Args, Debug)]
pub struct Args {
    /// Session directory holding an estimate (material, replayed or re-estimated).
    pub session: PathBuf,
    /// The `.sss` file to write.
    #[arg(long)]
    pub out: PathBuf,
}

pub fn run(args: Args) -> anyhow::Result<()> {
    let estimate = super::render::stored_estimate(&args.session)?;
    let bytes = process::sss_bytes(&estimate.models).with_context(|| {
        format!(
            "exporting the estimate stored in {}",
            args.session.display()
        )
    })?;
    write_atomic(&args.out, &bytes)?;
    let model = &estimate.models[0];
    println!(
        "{}",
        json!({
            "session": args.session,
            "out": args.out,
            "channels": estimate.channels,
            "gaussians": model.sigmas_px.len(),
            "width": model.width(),
            "height": model.height(),
        })
    );
    Ok(())
}
