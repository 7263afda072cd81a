//! A new user's path through `docs/session-format.md`, "Building a session
//! by hand": the two example manifests are taken from the document as
//! written, the images are synthetic (written with the `exr` crate, as
//! another tool would), and the real binary replays and renders them as
//! the document says. Also: estimator settings from the manifest, a file
//! and flags; a failed estimate marks the replay failed and a rerun into
//! the same `--out` works.
//!
//! The synthetic material is inside the model family: its global light is
//! eq. 8 of `docs/estimator.md` computed here (separable, zero-padded
//! convolutions with the unit-sum sampled Gaussian), from weights and
//! widths chosen here.

use crate::doc_manifest;
use crate::service_support::{self, last_json, write_exr};

use serde_json::Value;
use std::path::{Path, PathBuf};

/// The value of estimation pattern `id` (`est-{a}-c{CC}-p{PPP}`) at ROI
/// pixel (x, y), the ROI seeing a quarter of the pattern in each direction
/// (docs/patterns.md: `S = 0.5 + 0.5 sin(2π c w + φ)`).
fn pattern(id: &str, x: usize, y: usize, w: usize, h: usize) -> f32 {
    let parts: Vec<&str> = id.split('-').collect();
    let cycles: f64 = parts[2][1..].parse().unwrap();
    let phase: f64 = parts[3][1..].parse().unwrap();
    let t = if parts[1] == "x" {
        (x as f64 + 0.5) / (4 * w) as f64
    } else {
        (y as f64 + 0.5) / (4 * h) as f64
    };
    (0.5 + 0.5 * (2.0 * std::f64::consts::PI * cycles * t + phase.to_radians()).sin()) as f32
}

/// Unit-sum sampled Gaussian taps for offsets 0..n.
fn taps(sigma: f64, n: usize) -> Vec<f64> {
    let e = |j: i64| (-((j * j) as f64) / (2.0 * sigma * sigma)).exp();
    let m = (12.0 * sigma).ceil() as i64 + 1;
    let z: f64 = (-m..=m).map(e).sum();
    (0..n as i64).map(|k| e(k) / z).collect()
}

/// `G_σ ∗ img`, linear (zero outside the image), separable.
fn blur(img: &[f64], w: usize, h: usize, t: &[f64]) -> Vec<f64> {
    let mut rows = vec![0.0; w * h];
    for y in 0..h {
        for x in 0..w {
            rows[y * w + x] = (0..w).map(|q| t[x.abs_diff(q)] * img[y * w + q]).sum();
        }
    }
    let mut out = vec![0.0; w * h];
    for y in 0..h {
        for x in 0..w {
            out[y * w + x] = (0..h).map(|q| t[y.abs_diff(q)] * rows[q * w + x]).sum();
        }
    }
    out
}

/// One colour channel of the synthetic material: widths and weight maps.
struct Truth {
    sigmas: Vec<f64>,
    weights: Vec<Vec<f64>>,
}

impl Truth {
    fn new(w: usize, h: usize, scale: f64) -> Truth {
        Truth {
            sigmas: vec![2.5, 0.8],
            weights: vec![
                (0..w * h)
                    .map(|i| scale * (0.3 + 0.1 * (i % w) as f64 / w as f64))
                    .collect(),
                vec![scale * 0.2; w * h],
            ],
        }
    }

    /// Eq. 8: `½ Σ_h G_h ∗ (W_h ⊙ E) + ½ Σ_h W_h ⊙ (G_h ∗ E)`.
    fn global(&self, e: &[f64], w: usize, h: usize) -> Vec<f64> {
        let mut out = vec![0.0; w * h];
        for (s, wh) in self.sigmas.iter().zip(&self.weights) {
            let t = taps(*s, w.max(h));
            let we: Vec<f64> = wh.iter().zip(e).map(|(a, b)| a * b).collect();
            let a = blur(&we, w, h, &t);
            let b = blur(e, w, h, &t);
            for i in 0..w * h {
                out[i] += 0.5 * a[i] + 0.5 * wh[i] * b[i];
            }
        }
        out
    }

    fn albedo(&self, i: usize) -> f64 {
        self.weights.iter().map(|w| w[i]).sum()
    }
}

/// The two documented sessions, built under `root` as the document says:
/// the manifests verbatim, `hdr/<p>.exr` (`Y` or `R,G,B`) in the reference,
/// `separated/<p>.exr` (`global.Y` or `global.R,G,B`) in the material.
/// `colours` is `["Y"]` or `["R", "G", "B"]`, with one truth each.
struct Built {
    reference: PathBuf,
    material: PathBuf,
    size: (usize, usize),
    truths: Vec<Truth>,
    material_manifest: Value,
}

const COLOURS_RGB: [&str; 3] = ["R", "G", "B"];

fn build(root: &Path, colours: &[&str]) -> Built {
    let (ref_text, ref_manifest) = doc_manifest("<!-- example-manifest -->");
    let (mat_text, mat_manifest) = doc_manifest("<!-- example-material-manifest -->");
    assert_eq!(
        mat_manifest["reference"], ref_manifest["id"],
        "the documented material names the documented reference"
    );
    let reference = root.join(ref_manifest["id"].as_str().unwrap());
    let material = root.join(mat_manifest["id"].as_str().unwrap());
    std::fs::create_dir_all(&reference).unwrap();
    std::fs::create_dir_all(&material).unwrap();
    std::fs::write(reference.join("manifest.json"), &ref_text).unwrap();
    std::fs::write(material.join("manifest.json"), &mat_text).unwrap();
    let roi = &ref_manifest["rig"]["roi"];
    let (w, h) = (
        roi["width"].as_u64().unwrap() as usize,
        roi["height"].as_u64().unwrap() as usize,
    );
    let albedo = ref_manifest["rig"]["plate_albedo"].as_f64().unwrap();
    let truths: Vec<Truth> = (0..colours.len())
        .map(|c| Truth::new(w, h, 1.0 - 0.25 * c as f64))
        .collect();
    let plan: Vec<String> = ref_manifest["plan"]
        .as_array()
        .unwrap()
        .iter()
        .map(|p| p.as_str().unwrap().to_string())
        .collect();
    assert_eq!(plan.len(), 32, "the documented reference plans all 32");
    assert_eq!(mat_manifest["plan"], ref_manifest["plan"]);
    for p in &plan {
        // Irradiance: 800 units at the pattern's crests (a different level
        // per colour); the plate reflects `albedo` of it.
        let mut hdr = Vec::new();
        let mut sep = Vec::new();
        for (c, name) in colours.iter().enumerate() {
            let level = 800.0 * (1.0 + 0.1 * c as f64);
            let e: Vec<f64> = (0..w * h)
                .map(|i| level * f64::from(pattern(p, i % w, i / w, w, h)))
                .collect();
            hdr.push((
                name.to_string(),
                e.iter().map(|v| (v * albedo) as f32).collect(),
            ));
            let g = truths[c].global(&e, w, h);
            sep.push((
                format!("global.{name}"),
                g.iter().map(|&v| v as f32).collect(),
            ));
        }
        write_exr(&reference.join("hdr").join(format!("{p}.exr")), (w, h), hdr);
        write_exr(
            &material.join("separated").join(format!("{p}.exr")),
            (w, h),
            sep,
        );
    }
    Built {
        reference,
        material,
        size: (w, h),
        truths,
        material_manifest: mat_manifest,
    }
}

fn cli(args: &[&str], cwd: &Path) -> (bool, String, String) {
    service_support::run_cli(args, cwd)
}

fn manifest(dir: &Path) -> Value {
    serde_json::from_str(&std::fs::read_to_string(dir.join("manifest.json")).unwrap()).unwrap()
}

/// The channels of an EXR, read with the `exr` crate.
fn read_exr(path: &Path) -> Vec<(String, Vec<f32>)> {
    service_support::read_exr(path).1
}

/// The replay of a documented session succeeds, records what the document
/// says, and its estimate relights like the synthetic truth.
fn check_walkthrough(colours: &[&str]) {
    let work = tempfile::tempdir().unwrap();
    let built = build(work.path(), colours);
    let mat_id = built.material.file_name().unwrap().to_str().unwrap();
    let ref_id = built.reference.file_name().unwrap().to_str().unwrap();
    // As the document says: from the parent directory.
    let (ok, stdout, stderr) = cli(&["replay", mat_id, "--out", "replayed"], work.path());
    assert!(
        ok,
        "replay of the documented sessions failed:\n{stdout}\n{stderr}"
    );
    let line = last_json(&stdout);
    assert_eq!(line["identical"], true);
    assert_eq!(line["compared"], 0);
    let out = work.path().join("replayed");
    assert_eq!(
        Path::new(line["out"].as_str().unwrap()),
        Path::new("replayed").join(mat_id)
    );
    // The settings the manifest's extra.estimate asks for were used.
    let asked = &built.material_manifest["extra"]["estimate"];
    assert!(
        asked.is_object(),
        "the documented material sets extra.estimate"
    );
    for (k, v) in asked.as_object().unwrap() {
        assert_eq!(&line["estimator"][k], v, "estimator.{k}");
    }
    let summary: Value = serde_json::from_str(
        &std::fs::read_to_string(out.join(mat_id).join("results/estimate.json")).unwrap(),
    )
    .unwrap();
    let channels = summary["channels"].as_array().unwrap();
    assert_eq!(
        channels
            .iter()
            .map(|c| c["channel"].as_str().unwrap())
            .collect::<Vec<_>>(),
        colours
    );
    for c in channels {
        assert_eq!(
            Some(c["sigmas_px"].as_array().unwrap().len() as u64),
            asked["gaussians"].as_u64()
        );
    }
    // Both replays are complete; the material's run ended after its
    // estimate was stored, and it records the settings it used.
    let rm = manifest(&out.join(ref_id));
    assert_eq!(rm["status"]["state"], "completed");
    let mm = manifest(&out.join(mat_id));
    assert_eq!(mm["status"]["state"], "completed");
    assert_eq!(mm["estimator"], line["estimator"]);
    // What the hand-built manifest asked for stays its request.
    assert_eq!(mm["extra"]["estimate"], *asked);
    let finished: chrono::DateTime<chrono::Utc> = mm["finished"].as_str().unwrap().parse().unwrap();
    assert_eq!(mm["runs"][0]["ended"], mm["finished"]);
    for f in [
        "results/estimate.json",
        "results/weights.exr",
        "results/estimate.sss",
        "results/timing.json",
    ] {
        let written: chrono::DateTime<chrono::Utc> = std::fs::metadata(out.join(mat_id).join(f))
            .unwrap()
            .modified()
            .unwrap()
            .into();
        assert!(
            finished >= written,
            "the replay finished at {finished} but {f} was written at {written}"
        );
    }
    // Render, as the document says; under uniform light the estimate gives
    // back the truth's total albedo away from the border.
    let relit = work.path().join("relit.exr");
    let (ok, stdout, stderr) = cli(
        &[
            "render",
            out.join(mat_id).to_str().unwrap(),
            "--light",
            "uniform",
            "--out",
            relit.to_str().unwrap(),
        ],
        work.path(),
    );
    assert!(ok, "render failed:\n{stdout}\n{stderr}");
    let (w, h) = built.size;
    let exr = read_exr(&relit);
    for (c, name) in colours.iter().enumerate() {
        let data = &exr.iter().find(|(n, _)| n == name).unwrap().1;
        let mut worst = 0.0f64;
        for y in 12..h - 12 {
            for x in 12..w - 12 {
                let i = y * w + x;
                let want = built.truths[c].albedo(i);
                worst = worst.max((f64::from(data[i]) - want).abs() / want);
            }
        }
        assert!(
            worst < 0.05,
            "channel {name}: relit albedo off by {worst:.3} (relative) in the interior"
        );
    }
}

#[test]
fn the_documented_hand_built_sessions_replay_and_render_grey() {
    check_walkthrough(&["Y"]);
}

#[test]
fn the_documented_hand_built_sessions_replay_and_render_rgb() {
    check_walkthrough(&COLOURS_RGB);
}

/// Settings precedence through the binary: `--estimator FILE` over the
/// manifest's `extra.estimate`, `--gaussians` over the file; bad settings
/// name the file and field and write nothing.
#[test]
fn estimator_settings_from_the_manifest_a_file_and_flags() {
    let work = tempfile::tempdir().unwrap();
    let built = build(work.path(), &["Y"]);
    let mat = built.material.to_str().unwrap().to_string();
    let settings = work.path().join("fast.toml");
    std::fs::write(&settings, "gaussians = 3\nmax_outer_iterations = 4\n").unwrap();
    let out = work.path().join("out");
    let (ok, stdout, stderr) = cli(
        &[
            "replay",
            &mat,
            "--out",
            out.to_str().unwrap(),
            "--estimator",
            settings.to_str().unwrap(),
        ],
        work.path(),
    );
    assert!(ok, "{stdout}\n{stderr}");
    let e = &last_json(&stdout)["estimator"];
    assert_eq!(e["gaussians"], 3, "the file's gaussians");
    assert_eq!(
        e["max_outer_iterations"], 4,
        "the file's max_outer_iterations"
    );
    assert_eq!(
        e["heldout"], built.material_manifest["extra"]["estimate"]["heldout"],
        "extra.estimate's heldout, which the file leaves"
    );
    // A rerun into the same --out replaces the earlier replay.
    let (ok, stdout, stderr) = cli(
        &[
            "replay",
            &mat,
            "--out",
            out.to_str().unwrap(),
            "--estimator",
            settings.to_str().unwrap(),
            "--gaussians",
            "2",
        ],
        work.path(),
    );
    assert!(ok, "{stdout}\n{stderr}");
    assert_eq!(last_json(&stdout)["estimator"]["gaussians"], 2);
    let id = built.material.file_name().unwrap();
    let summary: Value = serde_json::from_str(
        &std::fs::read_to_string(out.join(id).join("results/estimate.json")).unwrap(),
    )
    .unwrap();
    assert_eq!(summary["settings"]["gaussians"], 2);

    // Bad settings: an unknown key in the file, a misspelt or out-of-range
    // field in the manifest. Each names where it is, and nothing is written.
    std::fs::write(&settings, "gaussians = 3\nspeed = 9\n").unwrap();
    let fresh = work.path().join("fresh");
    let (ok, _, stderr) = cli(
        &[
            "replay",
            &mat,
            "--out",
            fresh.to_str().unwrap(),
            "--estimator",
            settings.to_str().unwrap(),
        ],
        work.path(),
    );
    assert!(!ok);
    assert!(
        stderr.contains("fast.toml") && stderr.contains("speed"),
        "{stderr}"
    );
    let manifest_path = built.material.join("manifest.json");
    let original = std::fs::read_to_string(&manifest_path).unwrap();
    for (estimate, field) in [
        (serde_json::json!({"gausians": 4}), "gausians"),
        (
            serde_json::json!({"gaussians": 0}),
            "`extra.estimate.gaussians`",
        ),
        (
            serde_json::json!({"heldout": "two"}),
            "`extra.estimate.heldout`",
        ),
    ] {
        let mut m: Value = serde_json::from_str(&original).unwrap();
        m["extra"]["estimate"] = estimate.clone();
        std::fs::write(&manifest_path, serde_json::to_string_pretty(&m).unwrap()).unwrap();
        let (ok, _, stderr) = cli(
            &["replay", &mat, "--out", fresh.to_str().unwrap()],
            work.path(),
        );
        assert!(!ok, "{estimate} must be refused");
        assert!(!stderr.contains("panicked"), "{stderr}");
        assert!(
            stderr.contains(manifest_path.to_str().unwrap()) && stderr.contains(field),
            "{estimate}: the error should name the manifest and {field}: {stderr}"
        );
        assert!(
            !fresh.exists(),
            "{estimate}: replay wrote {}",
            fresh.display()
        );
    }
}

/// An estimate that fails marks the material's replay failed with the
/// reason (the reference's replay is complete); once the input is fixed, a
/// rerun into the same `--out` succeeds.
#[test]
fn a_failed_estimate_marks_the_replay_failed_and_a_rerun_works() {
    let work = tempfile::tempdir().unwrap();
    let built = build(work.path(), &["Y"]);
    let (w, h) = built.size;
    let first = built.reference.join("hdr/est-x-c04-p000.exr");
    let kept = std::fs::read(&first).unwrap();
    write_exr(&first, (w, h), vec![("Y".into(), vec![0.0; w * h])]);
    let out = work.path().join("out");
    let args = [
        "replay",
        built.material.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
        "--gaussians",
        "2",
    ];
    let (code, stdout, stderr) = service_support::run_cli_code(&args, work.path());
    assert_eq!(
        code,
        Some(5),
        "a plate image without light must fail: {stdout}"
    );
    assert!(stderr.contains("zero everywhere"), "{stderr}");
    let ref_id = built.reference.file_name().unwrap();
    let mat_id = built.material.file_name().unwrap();
    assert_eq!(manifest(&out.join(ref_id))["status"]["state"], "completed");
    let m = manifest(&out.join(mat_id));
    assert_eq!(m["status"]["state"], "failed", "{m}");
    let reason = m["status"]["reason"].as_str().unwrap();
    assert!(reason.contains("zero everywhere"), "{reason}");
    assert!(m["finished"].is_string());
    assert!(!out.join(mat_id).join("results/estimate.json").exists());

    std::fs::write(&first, kept).unwrap();
    let (ok, stdout, stderr) = cli(&args, work.path());
    assert!(
        ok,
        "the rerun into the same --out failed:\n{stdout}\n{stderr}"
    );
    assert_eq!(manifest(&out.join(mat_id))["status"]["state"], "completed");
    assert!(out.join(mat_id).join("results/estimate.json").is_file());
    // Only the two replays are left: nothing hidden from the earlier run.
    let mut left: Vec<String> = std::fs::read_dir(&out)
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .collect();
    left.sort();
    let mut want = vec![
        ref_id.to_string_lossy().into_owned(),
        mat_id.to_string_lossy().into_owned(),
    ];
    want.sort();
    assert_eq!(left, want);
}

/// The estimate reads its images several at a time (`process::load_input`,
/// as a scan's estimate and a re-estimate do; a replay's copy of the
/// session reads them before it, one by one); of two damaged images the
/// error names the first the estimator takes, whichever fails first.
#[test]
fn of_two_damaged_images_the_first_in_the_estimators_order_is_named() {
    use scatterscan::config::EstimatorInput;
    use scatterscan::engine::process::load_input;
    use scatterscan::session::Session;
    let work = tempfile::tempdir().unwrap();
    let built = build(work.path(), &["Y"]);
    let order: Vec<String> = scatterscan::patterns::estimation_sequence()
        .iter()
        .map(|p| p.to_string())
        .collect();
    let sep = |p: &str| built.material.join("separated").join(format!("{p}.exr"));
    let open = |d: &Path| Session::open(d).unwrap();
    let (reference, material) = (open(&built.reference), open(&built.material));
    load_input(&reference, &material, EstimatorInput::Separated).expect("undamaged");
    // The later one is damaged worse (nothing to decode), so it fails
    // first; the pairs are in one batch of reads and across two.
    for (first, later) in [(5, 6), (5, 7), (0, 31), (2, 9)] {
        let (first, later) = (&order[first], &order[later]);
        let kept = [
            std::fs::read(sep(first)).unwrap(),
            std::fs::read(sep(later)).unwrap(),
        ];
        std::fs::write(sep(first), &kept[0][..kept[0].len() - 64]).unwrap();
        std::fs::write(sep(later), b"").unwrap();
        let Err(err) = load_input(&reference, &material, EstimatorInput::Separated) else {
            panic!("damaged images were read");
        };
        let err = err.to_string();
        assert!(err.contains(&format!("separated/{first}.exr")), "{err}");
        assert!(!err.contains(&format!("separated/{later}.exr")), "{err}");
        std::fs::write(sep(first), &kept[0]).unwrap();
        std::fs::write(sep(later), &kept[1]).unwrap();
    }
}

/// A replay compares a recorded estimate only when it estimates with the
/// settings that estimate was made with: another `--gaussians` is a new
/// estimate, not a difference (exit 0, the results skipped); the same
/// settings reproduce it bit for bit; a recording that does not match then
/// fails the replay.
#[test]
fn a_replay_with_other_settings_is_not_compared_with_the_recorded_estimate() {
    let work = tempfile::tempdir().unwrap();
    let built = build(work.path(), &["Y"]);
    let first = work.path().join("first");
    let (ok, stdout, stderr) = cli(
        &[
            "replay",
            built.material.to_str().unwrap(),
            "--out",
            first.to_str().unwrap(),
            "--gaussians",
            "2",
        ],
        work.path(),
    );
    assert!(ok, "{stdout}\n{stderr}");
    // The replay holds results and its replayed reference beside it.
    let recorded = first.join(built.material.file_name().unwrap());
    let out = work.path().join("again");
    let replay = |extra: &[&str]| {
        let mut args = vec![
            "replay",
            recorded.to_str().unwrap(),
            "--out",
            out.to_str().unwrap(),
        ];
        args.extend_from_slice(extra);
        cli(&args, work.path())
    };

    let (ok, stdout, stderr) = replay(&["--gaussians", "3"]);
    assert!(ok, "another N is not a failure:\n{stdout}\n{stderr}");
    let j = last_json(&stdout);
    assert_eq!(
        (&j["compared"], &j["skipped"], &j["identical"]),
        (&Value::from(0), &Value::from(2), &Value::from(true)),
        "{stdout}"
    );
    assert!(
        stdout.contains("skipped   ") && stdout.contains("results/estimate.json"),
        "{stdout}"
    );
    assert!(!stdout.contains("DIFFERS"), "{stdout}");

    let (ok, stdout, stderr) = replay(&[]);
    assert!(ok, "{stdout}\n{stderr}");
    let j = last_json(&stdout);
    assert_eq!(
        (&j["compared"], &j["skipped"], &j["identical"]),
        (&Value::from(2), &Value::from(0), &Value::from(true)),
        "the recorded settings reproduce the estimate: {stdout}"
    );

    let summary_path = recorded.join("results/estimate.json");
    let mut summary: Value =
        serde_json::from_str(&std::fs::read_to_string(&summary_path).unwrap()).unwrap();
    summary["channels"][0]["iterations"] = Value::from(12345);
    std::fs::write(&summary_path, summary.to_string()).unwrap();
    let mut args = vec!["replay", recorded.to_str().unwrap(), "--out"];
    args.push(out.to_str().unwrap());
    let (code, stdout, _) = service_support::run_cli_code(&args, work.path());
    assert_eq!(
        code,
        Some(6),
        "a recording the replay does not reproduce: {stdout}"
    );
    assert!(stdout.contains("DIFFERS"), "{stdout}");
    assert_eq!(last_json(&stdout)["identical"], false);
}

/// Input that is not there is bad input (exit 2), as a bad command line is.
#[test]
fn a_missing_session_or_settings_file_exits_2() {
    let work = tempfile::tempdir().unwrap();
    let built = build(work.path(), &["Y"]);
    let missing = work.path().join("no-such-session");
    for args in [
        vec!["replay", missing.to_str().unwrap()],
        vec![
            "replay",
            built.material.to_str().unwrap(),
            "--estimator",
            "no-such.toml",
        ],
        vec![
            "replay",
            built.material.to_str().unwrap(),
            "--gaussians",
            "many",
        ],
    ] {
        let (code, stdout, stderr) = service_support::run_cli_code(&args, work.path());
        assert_eq!(code, Some(2), "{args:?}: {stdout}\n{stderr}");
    }
}
