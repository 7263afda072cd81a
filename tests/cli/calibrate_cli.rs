//! `scatterscan calibrate` on the simulated rig, and its output used the
//! way docs/lab-setup.md (step 8) says: named in the config, it sets the
//! shortest settle time and is recorded with the rig.

use scatterscan::config::Config;
use scatterscan::engine::request::resolve_timing;
use scatterscan::rig::Rig;
use serde_json::Value;
use std::path::Path;
use std::process::Command;

/// Runs `scatterscan calibrate` with a simulated projector latency and
/// returns the calibration it wrote.
fn calibrate(out: &Path, latency_ms: u64) -> Value {
    let run = Command::new(env!("CARGO_BIN_EXE_scatterscan"))
        .args(["calibrate", "--trials", "3", "--sim-latency-ms"])
        .arg(latency_ms.to_string())
        .arg("--out")
        .arg(out)
        .output()
        .expect("run scatterscan calibrate");
    assert!(run.status.success(), "{run:?}");
    serde_json::from_slice(&std::fs::read(out).unwrap()).expect("calibration JSON")
}

#[test]
fn a_configured_calibration_sets_the_shortest_settle_and_is_recorded() {
    let dir = tempfile::tempdir().unwrap();
    let written = calibrate(&dir.path().join("projector-calibration.json"), 120);
    let recommended = written["recommended_settle_s"].as_f64().unwrap();
    let latency = written["latency"]["latency_s"].as_f64().unwrap();
    // The simulated projector shows a pattern 120 ms after it is asked to.
    assert!(
        (0.12..0.2).contains(&latency),
        "measured latency {latency} s for a 120 ms projector"
    );
    assert!(recommended >= latency, "{written}");

    let config_path = dir.path().join("scatterscan.toml");
    std::fs::write(
        &config_path,
        "[capture]\nsettle_s = 0.01\n[projector]\ncalibration = \"projector-calibration.json\"\n",
    )
    .unwrap();
    let config = Config::load(&config_path).expect("config naming the calibration");
    assert_eq!(config.default_settle_s(), recommended);

    let (_, settle) = resolve_timing(&None, None, &config).unwrap();
    assert_eq!(
        settle, recommended,
        "the default settle is the calibrated one"
    );
    let (_, longer) = resolve_timing(&None, Some(recommended + 0.5), &config).unwrap();
    assert_eq!(longer, recommended + 0.5, "a longer settle is allowed");
    let err = resolve_timing(&None, Some(0.01), &config)
        .expect_err("a settle shorter than the projector's latency")
        .to_string();
    assert!(
        err.contains("settle_s") && err.contains("calibrated"),
        "{err}"
    );

    let rig = Rig::open(&config).expect("the simulated rig");
    assert_eq!(
        rig.template().projector_calibration.as_ref(),
        Some(&written),
        "sessions record the calibration in use"
    );
}

#[test]
fn a_bad_calibration_file_is_an_error_naming_file_and_field() {
    let dir = tempfile::tempdir().unwrap();
    let cal = dir.path().join("cal.json");
    let mut written = calibrate(&cal, 0);
    written["latency"]
        .as_object_mut()
        .unwrap()
        .remove("latency_s");
    std::fs::write(&cal, written.to_string()).unwrap();
    let config_path = dir.path().join("scatterscan.toml");
    std::fs::write(&config_path, "[projector]\ncalibration = \"cal.json\"\n").unwrap();
    let err = Config::load(&config_path)
        .expect_err("a calibration without latency_s")
        .to_string();
    assert!(
        err.contains("cal.json") && err.contains("latency") && err.contains("latency_s"),
        "{err}"
    );

    std::fs::write(
        &config_path,
        "[projector]\ncalibration = \"missing.json\"\n",
    )
    .unwrap();
    let err = Config::load(&config_path)
        .expect_err("a calibration file that does not exist")
        .to_string();
    assert!(err.contains("missing.json"), "{err}");
}
