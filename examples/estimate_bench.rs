//! What re-estimating a recorded material session costs: the held-out fit
//! and then the rest of the estimate, as a scan's overlapped estimate runs
//! them (`process::fit_held_out`, `process::estimate_from`), with the
//! settings the session's stored estimate was made with. The demo's
//! material session (`cargo run --release -- demo`, its `session` and
//! `reference`) is the case issue 15 times: the joint fit of 128 total
//! images on a 336² region.
//!
//! cargo run --release --example estimate_bench -- REFERENCE MATERIAL
//!
//! One JSON line: the held-out fit's seconds (its images' loading not
//! counted, as in a scan), `estimator_seconds` (what the scan reports),
//! the wall time of both stages with every image read, the fit's figures,
//! and a hash of every weight's bits, so two builds can be compared for
//! the same estimate as well as for time.

use anyhow::{Context, Result};
use scatterscan::engine::process;
use scatterscan::engine::request::EstimatorParams;
use scatterscan::session::Session;
use serde_json::json;
use std::hash::{Hash, Hasher};
use std::path::PathBuf;
use std::time::Instant;

fn main() -> Result<()> {
    let args: Vec<PathBuf> = std::env::args_os().skip(1).map(PathBuf::from).collect();
    let [reference, material] = &args[..] else {
        anyhow::bail!("usage: estimate_bench REFERENCE MATERIAL (two session directories)");
    };
    let open = |dir: &PathBuf| {
        Session::open(dir).with_context(|| format!("opening session {}", dir.display()))
    };
    let (reference, material) = (open(reference)?, open(material)?);
    let summary: serde_json::Value = material
        .read_json(process::SUMMARY_FILE)
        .context("the material session's stored estimate")?;
    let params: EstimatorParams = serde_json::from_value(summary["settings"].clone())
        .with_context(|| format!("the settings in {}", process::SUMMARY_FILE))?;
    let started = Instant::now();
    let first = process::fit_held_out(&reference, &material, &params, None, &mut |_| ())?;
    let held_out_seconds = first.as_ref().map(|f| f.seconds());
    let out = process::estimate_from(first, &reference, &material, &params, None, &mut |_| ())?;
    let wall = started.elapsed().as_secs_f64();
    let mut hash = std::collections::hash_map::DefaultHasher::new();
    for e in &out.estimates {
        for plane in e.weights.iter().chain(&e.surface) {
            plane.data.iter().for_each(|v| v.to_bits().hash(&mut hash));
        }
    }
    let fits: Vec<_> = out
        .estimates
        .iter()
        .map(|e| {
            json!({
                "rel_residual": e.rel_residual,
                "heldout_rel_rmse": e.heldout.as_ref().map(|c| c.rel_rmse),
                "iterations": e.iterations,
                "weight_steps": e.weight_steps,
                "pattern_rank": e.pattern_rank,
                "sigmas_px": e.sigmas_px,
            })
        })
        .collect();
    println!(
        "{}",
        json!({
            "held_out_fit_seconds": held_out_seconds,
            "estimator_seconds": out.seconds,
            "wall_seconds": wall,
            "channels": fits,
            "weights_hash": format!("{:016x}", hash.finish()),
        })
    );
    Ok(())
}
