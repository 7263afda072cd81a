//! The measurement chain end to end against the simulator's truth: the real
//! `scatterscan demo` (a reference capture and a material scan on hw-sim,
//! 8 Gaussians, the default 2 mm margin, both estimator paths on the same
//! scan) and its relit errors, which it computes against hw-sim's own
//! transport of its material (`hw_sim::Rig::truth_under`), never against
//! the estimator's prediction.
//!
//! It runs at a 128 px ROI (208 px captured), a quarter of the paper's
//! 256 px (336 px captured, ten minutes in a test build): the separation
//! stripes fall at 3.25 camera pixels a period instead of 5.25, so the
//! separated path is less biased here than at the paper's settings, whose
//! figures are the benchmark in docs/performance.md.
//!
//! hw-sim's material scatters part of its light closer than the separation
//! stripes' period, so the paper's separated path is biased
//! (`tests/truth/separation_truth.rs`); the joint fit of the total images must
//! not be.

use serde_json::Value;
use std::process::Command;

/// The demo's last line. Its raw frames are stored uncompressed (all the
/// compressions are lossless, so its figures are the default's; the
/// encoding is a fifth of the demo's CPU time), which is checked on the
/// material's first frame.
fn demo() -> Value {
    let dir = tempfile::tempdir().expect("tempdir");
    let out = Command::new(env!("CARGO_BIN_EXE_scatterscan"))
        .args(["demo", "--roi", "128"])
        .args(["--raw-compression", "none", "--plane-compression", "none"])
        .arg("--out")
        .arg(dir.path().join("sessions"))
        .env("RUST_LOG", "warn")
        .output()
        .expect("run scatterscan demo");
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success(),
        "demo failed: {stdout}\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let last = stdout.lines().last().expect("demo printed nothing");
    println!("{stdout}");
    let v: Value = serde_json::from_str(last).expect("the demo's last line is JSON");
    let session = std::path::Path::new(v["session"].as_str().expect("the session's directory"));
    let material = scatterscan::session::Session::open(session).expect("the material session");
    crate::assert_stored_uncompressed(&material, "demo --raw-compression/--plane-compression");
    v
}

fn get(v: &Value, key: &str) -> f64 {
    v[key]
        .as_f64()
        .unwrap_or_else(|| panic!("demo JSON lacks number {key}: {v}"))
}

#[test]
fn joint_fit_of_total_images_relights_close_to_the_truth_and_beats_the_separated_path() {
    let v = demo();
    assert_eq!(v["input"], "total", "the joint fit is the default: {v}");
    for light in ["", "line_", "disc_"] {
        let joint = get(&v, &format!("relit_{light}rel_rmse"));
        let separated = get(&v, &format!("separated_relit_{light}rel_rmse"));
        assert!(
            joint < 0.75 * separated,
            "relit {light}: joint {joint:.4} is not clearly better than separated {separated:.4}"
        );
    }
    // Bounds from the measured figures at this ROI (1.91 %, 5.76 %, 1.96 %;
    // separated 2.89 %, 12.5 %, 4.26 %) with room for the platform's
    // floating-point differences, not the targets.
    let uniform = get(&v, "relit_rel_rmse");
    let line = get(&v, "relit_line_rel_rmse");
    let disc = get(&v, "relit_disc_rel_rmse");
    assert!(uniform < 0.025, "relit uniform {uniform:.4}");
    assert!(line < 0.075, "relit line {line:.4}");
    assert!(disc < 0.025, "relit disc {disc:.4}");
    // The separated path shows the separation's bias: it loses the
    // short-range light, a few per cent of the flood.
    let sep_uniform = get(&v, "separated_relit_rel_rmse");
    assert!(sep_uniform > 0.02, "separated uniform {sep_uniform:.4}");
    // The fit of the total images reaches the data's noise, which the HDR
    // merge estimates from the sensor model independently of the fit
    // (measured 0.99e-2 against 1.01e-2), and the held-out products are
    // predicted about as well as the fitted ones.
    let fit = get(&v, "rel_residual");
    let noise = get(&v, "noise_rel_rmse");
    assert!(
        fit < 1.1 * noise,
        "fit {fit:.4} vs the data's noise {noise:.4}"
    );
    let held = get(&v, "heldout_rel_rmse");
    assert!(held < 1.2 * fit, "held-out {held:.4} vs fit {fit:.4}");
}
