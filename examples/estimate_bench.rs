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
//! the same estimate as well as for time. Before and after the estimate
//! it times a fixed workload of the estimator's two kinds of work (see
//! [`machine_reference`]): the machine's speed drifts by a third within an
//! hour (`docs/performance.md`), so a time means something only beside
//! the machine's speed at that moment.

use anyhow::{Context, Result};
use rayon::prelude::*;
use rustfft::num_complex::Complex;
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
    let reference_before = machine_reference();
    let started = Instant::now();
    let first = process::fit_held_out(&reference, &material, &params, None, &mut |_| ())?;
    let held_out_seconds = first.as_ref().map(|f| f.seconds());
    let out = process::estimate_from(first, &reference, &material, &params, None, &mut |_| ())?;
    let wall = started.elapsed().as_secs_f64();
    let reference_after = machine_reference();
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
            "machine_reference_seconds": {
                "fft": [reference_before.fft, reference_after.fft],
                "stream": [reference_before.stream, reference_after.stream],
            },
        })
    );
    Ok(())
}

/// Seconds of a fixed workload on every thread of the pool, in the
/// estimator's two kinds of work: `fft`, 512-point `f32` transforms
/// (rustfft, the estimator's transform; compute-bound); `stream`, sums
/// over 256 MiB (memory-bound, as the fit's elementwise passes over the
/// gathered irradiance are).
struct MachineReference {
    fft: f64,
    stream: f64,
}

fn machine_reference() -> MachineReference {
    const LEN: usize = 512;
    const ROWS: usize = 64;
    let fft = rustfft::FftPlanner::<f32>::new().plan_fft_forward(LEN);
    let started = Instant::now();
    let checksum: f32 = (0..rayon::current_num_threads())
        .into_par_iter()
        .map(|task| {
            let mut rows: Vec<Complex<f32>> = (0..LEN * ROWS)
                .map(|i| Complex::new(((i * 7 + task) % 13) as f32, 0.5))
                .collect();
            let mut scratch = vec![Complex::default(); fft.get_inplace_scratch_len()];
            for _ in 0..12_000 {
                fft.process_with_scratch(&mut rows, &mut scratch);
                // Keeps the values in range, as the estimator's scaling does.
                rows.iter_mut().for_each(|v| *v *= 1.0 / LEN as f32);
            }
            rows[3].re
        })
        .sum();
    let fft_seconds = started.elapsed().as_secs_f64();
    let data: Vec<f32> = (0..64usize << 20).map(|i| (i % 7) as f32).collect();
    let started = Instant::now();
    let total: f64 = (0..20)
        .map(|_| {
            data.par_chunks(1 << 16)
                .map(|c| c.iter().map(|&v| f64::from(v)).sum::<f64>())
                .sum::<f64>()
        })
        .sum();
    let stream_seconds = started.elapsed().as_secs_f64();
    // The results are used, so neither loop is optimised away.
    std::hint::black_box((checksum, total));
    MachineReference {
        fft: fft_seconds,
        stream: stream_seconds,
    }
}
