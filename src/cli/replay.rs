//! `scatterscan replay SESSION [--out DIR]`: run HDR merge, separation and
//! estimation again, offline, from what a session recorded, through the
//! same code the service runs ([`crate::engine::process`]), and compare the
//! result with what the session holds (its estimate only when the replay
//! estimated with the same settings). User guide: `docs/replay.md`.
//!
//! What replay starts from is the session's `replay_from`: `raw` (captured
//! frames), `hdr` (HDR images, e.g. a hand-built session) or `separated`.
//! The replayed session is written to `DIR/<id>` (manifest, images,
//! `results/`), itself replayable from HDR. An earlier replay of the same
//! session in `DIR` is replaced; a replay's run ends (completed, or failed
//! with the reason) only after its estimate is stored.
//!
//! Estimator settings, lowest first: the config's `[estimator]` section
//! (`--config`, else the defaults), the session's `extra.estimate`, the
//! `settings` of its stored results, `--estimator FILE`, `--gaussians`
//! ([`crate::engine::settings`]).

use crate::cli::exit::{mark, Exit, ExitContext};
use crate::config::Config;
use crate::config::EstimatorInput;
use crate::engine::capture::EXTRA_ESTIMATE;
use crate::engine::plan::{Plan, SeparationGroup};
use crate::engine::process::{self, hdr_from_planes, Processor};
use crate::engine::request::{EstimatorParams, EstimatorSettings};
use crate::engine::settings::{layered, resolve_layers, SettingsLayer};
use crate::hdr::SensorModel;
use crate::patterns::{self, PatternId};
use crate::session::{
    Planes, ReplayFrom, Session, SessionKind, SessionStart, SessionWriter, Status,
};
use anyhow::{bail, Context};
use serde_json::{json, Value};
use std::path::{Path, PathBuf};

/// The `extra` key that marks a session as a replay (the directory it was
/// replayed from); replay replaces only sessions that carry it.
pub const REPLAYED_FROM: &str = "replayed_from";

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

/// Rebuild a plan from a manifest's pattern list: `black` is the dark
/// bracket, every estimation pattern whose four products are all planned
/// forms a separation group.
pub fn plan_of(session: &Session) -> anyhow::Result<Plan> {
    let m = session.manifest();
    let dark = PatternId::Black.to_string();
    let patterns: Vec<String> = m.plan.iter().filter(|p| **p != dark).cloned().collect();
    let groups: Vec<SeparationGroup> = patterns::estimation_patterns()
        .into_iter()
        .filter_map(|e| {
            let shifts = patterns::separation_group(e).map(|p| p.to_string());
            shifts
                .iter()
                .all(|s| patterns.contains(s))
                .then(|| SeparationGroup {
                    estimation: PatternId::Estimation(e).to_string(),
                    shifts,
                })
        })
        .collect();
    Ok(Plan::new(
        m.rig.exposure_bracket_s.clone(),
        0.0,
        dark,
        patterns,
        groups,
    )?)
}

/// Bitwise equality of two sets of planes (NaN equal to the same NaN).
pub fn planes_identical(a: &Planes, b: &Planes) -> bool {
    let mut an: Vec<&str> = a.names().collect();
    let mut bn: Vec<&str> = b.names().collect();
    an.sort_unstable();
    bn.sort_unstable();
    an == bn
        && an.iter().all(|n| match (a.get(n), b.get(n)) {
            (Some(x), Some(y)) => {
                x.width == y.width
                    && x.height == y.height
                    && x.data.len() == y.data.len()
                    && x.data
                        .iter()
                        .zip(&y.data)
                        .all(|(p, q)| p.to_bits() == q.to_bits())
            }
            _ => false,
        })
}

/// What a replay produced and how it compares with the recording.
#[derive(Debug, Default)]
pub struct ReplayReport {
    pub out: PathBuf,
    /// Files compared with the original, and whether they were identical.
    pub compared: Vec<(String, bool)>,
    /// Recorded results not compared: the replay estimated with other
    /// settings than they were made with.
    pub skipped: Vec<String>,
    pub summary: Option<Value>,
    /// The settings a material session was estimated with.
    pub estimator: Option<EstimatorParams>,
}

impl ReplayReport {
    pub fn identical(&self) -> bool {
        self.compared.iter().all(|(_, same)| *same)
    }
}

fn start_for(
    src: &Session,
    replay_from: ReplayFrom,
    origin: &Path,
    estimate: Option<&EstimatorParams>,
) -> anyhow::Result<SessionStart> {
    let m = src.manifest();
    let mut extra = m.extra.clone();
    extra.insert(REPLAYED_FROM.into(), json!(origin.display().to_string()));
    if let Some(params) = estimate {
        // What the replay estimated with, recorded where a scan records it.
        extra.insert(EXTRA_ESTIMATE.into(), serde_json::to_value(params)?);
    }
    Ok(SessionStart {
        id: m.id.clone(),
        kind: m.kind,
        reference: m.reference.clone(),
        created: m.created,
        rig: m.rig.clone(),
        plan: m.plan.clone(),
        replay_from,
        extra,
    })
}

/// Replay one session's image processing into `out_root/<id>`, then run
/// `work` on it (the estimation of a material session). The replay's run
/// ends only after `work`: completed, or failed with the reason of whatever
/// stopped it, so partial output is never taken for a complete one.
/// `estimate` is recorded in the replay's `extra.estimate`.
fn replay_session<T>(
    src: &Session,
    out_root: &Path,
    estimate: Option<&EstimatorParams>,
    work: impl FnOnce(&SessionWriter) -> anyhow::Result<T>,
) -> anyhow::Result<(Session, T)> {
    let plan = plan_of(src)?;
    let from = src.manifest().replay_from;
    // Only raw frames need the sensor model; it is read from the session
    // given, so an error names that session's manifest.
    let sensor = match from {
        ReplayFrom::Raw => Some(process::sensor_model(src)?),
        _ => None,
    };
    let out_from = match from {
        ReplayFrom::Separated => ReplayFrom::Separated,
        _ => ReplayFrom::Hdr,
    };
    let mut writer =
        SessionWriter::create(out_root, start_for(src, out_from, src.dir(), estimate)?)
            .with_context(|| {
                format!(
                    "creating the replay of {} under {}",
                    src.id(),
                    out_root.display()
                )
            })?;
    let done = replay_into(src, &plan, &writer, sensor).and_then(|()| work(&writer));
    let value = match done {
        Ok(v) => v,
        Err(e) => {
            let reason = format!("{e:#}");
            if let Err(f) = writer.finish(Status::Failed { reason }, chrono::Utc::now()) {
                tracing::warn!(error = %f, "could not mark the replay failed");
            }
            return Err(e);
        }
    };
    writer.finish(Status::Completed, chrono::Utc::now())?;
    let dir = writer.session().dir().to_path_buf();
    drop(writer);
    Ok((Session::open(&dir)?, value))
}

/// Compare the HDR and separated images a raw session recorded with those
/// its replay `out` made.
fn compare_images(src: &Session, out: &Session, report: &mut ReplayReport) -> anyhow::Result<()> {
    if src.manifest().replay_from != ReplayFrom::Raw {
        return Ok(());
    }
    let plan = plan_of(src)?;
    for p in &plan.patterns {
        if src.has_hdr(p) {
            let same = planes_identical(&src.read_hdr(p)?, &out.read_hdr(p)?);
            report
                .compared
                .push((format!("{}/hdr/{p}.exr", src.id()), same));
        }
    }
    for g in &plan.separation {
        if src.has_separated(&g.estimation) {
            let same = planes_identical(
                &src.read_separated(&g.estimation)?,
                &out.read_separated(&g.estimation)?,
            );
            report
                .compared
                .push((format!("{}/separated/{}.exr", src.id(), g.estimation), same));
        }
    }
    Ok(())
}

/// Merge, separate or copy `src`'s images into `writer`'s session.
fn replay_into(
    src: &Session,
    plan: &Plan,
    writer: &SessionWriter,
    sensor: Option<SensorModel>,
) -> anyhow::Result<()> {
    let from = src.manifest().replay_from;
    let mut processor =
        Processor::with_sensor(plan.clone(), writer.images(), writer.session(), sensor);
    let bracket_len = plan.exposures_s.len();
    match from {
        ReplayFrom::Raw => {
            for pattern in plan.all_patterns() {
                let frames = (0..bracket_len)
                    .map(|k| src.read_raw(pattern, k))
                    .collect::<Result<Vec<_>, _>>()
                    .with_context(|| format!("reading the raw bracket of {pattern}"))?;
                processor.add(pattern, frames)?;
            }
        }
        ReplayFrom::Hdr => {
            for pattern in &plan.patterns {
                let planes = src
                    .read_hdr(pattern)
                    .with_context(|| format!("reading the HDR image of {pattern}"))?;
                processor.add_hdr(pattern, hdr_from_planes(&planes, bracket_len), true)?;
            }
        }
        ReplayFrom::Separated => {
            let images = writer.images();
            // A material holds the 32 separated images; a reference the
            // plate under the 32 estimation patterns and, when it was
            // captured for the joint fit, the 128 products.
            let material = src.manifest().kind == SessionKind::Material;
            let wanted = if material {
                patterns::estimation_sequence()
            } else {
                patterns::reference_sequence()
            };
            for (k, p) in wanted.iter().enumerate() {
                let p = p.to_string();
                let optional = !material && k >= patterns::estimation_patterns().len();
                if optional && !src.has_hdr(&p) {
                    continue;
                }
                let name = if material {
                    format!("separated/{p}.exr")
                } else {
                    format!("hdr/{p}.exr")
                };
                let planes = src.read_planes(&name)?;
                let owned: Vec<(String, crate::image::Plane<f32>)> = planes
                    .names()
                    .filter_map(|n| planes.get(n).map(|x| (n.to_string(), x.clone())))
                    .collect();
                let refs: Vec<(&str, &crate::image::Plane<f32>)> =
                    owned.iter().map(|(n, x)| (n.as_str(), x)).collect();
                if material {
                    images.write_separated(&p, &refs)?;
                } else {
                    images.write_hdr(&p, &refs)?;
                }
            }
        }
    }
    Ok(())
}

/// The estimator settings a material session records, lowest first: its
/// manifest's `extra.estimate` (what the scan was started with, or what a
/// hand-built manifest asks for), then the `settings` its stored results
/// were made with (so a re-estimated session replays to its results).
pub fn recorded_layers(material: &Session) -> anyhow::Result<Vec<SettingsLayer>> {
    let mut layers = Vec::new();
    if let Some(v) = material.manifest().extra.get(EXTRA_ESTIMATE) {
        let path = material.dir().join(crate::session::MANIFEST_FILE);
        layers.extend(SettingsLayer::from_record(&path, "extra.estimate", v)?);
    }
    if material.dir().join(process::SUMMARY_FILE).is_file() {
        let summary: Value = material.read_json(process::SUMMARY_FILE)?;
        if let Some(v) = summary.get("settings") {
            let path = material.dir().join(process::SUMMARY_FILE);
            layers.extend(SettingsLayer::from_record(&path, "settings", v)?);
        }
    }
    if let [manifest, results] = layers.as_slice() {
        if layered(&manifest.settings, &results.settings)
            != layered(&results.settings, &manifest.settings)
        {
            tracing::warn!(
                "{} and {} record different estimator settings; the results' win (give --estimator FILE to choose)",
                manifest.origin,
                results.origin
            );
        }
    }
    Ok(layers)
}

/// Whether `out_root/<id>` holds an earlier replay that this one replaces
/// (`true`), or nothing (`false`); anything else there is an error saying
/// what to do.
fn check_destination(out_root: &Path, id: &str, inputs: &[&Path]) -> anyhow::Result<bool> {
    let dest = out_root.join(id);
    if std::fs::symlink_metadata(&dest).is_err() {
        return Ok(false);
    }
    let canonical = |p: &Path| std::fs::canonicalize(p).ok();
    if inputs
        .iter()
        .any(|i| canonical(i).is_some() && canonical(i) == canonical(&dest))
    {
        bail!(
            "--out {}: {} is a session being replayed; give another --out",
            out_root.display(),
            dest.display()
        );
    }
    let earlier = Session::open(&dest).map_err(|e| {
        anyhow::anyhow!(
            "{} exists and is not a readable session ({e}); remove it or give another --out",
            dest.display()
        )
    })?;
    if !earlier.manifest().extra.contains_key(REPLAYED_FROM) {
        bail!(
            "{} exists and is not a replay (its manifest has no extra.{REPLAYED_FROM}), so replay \
             leaves it alone; move it away or give another --out",
            dest.display()
        );
    }
    if earlier.writer_alive() {
        bail!(
            "{} is being written by another replay (its lock is held); wait for it or give another --out",
            dest.display()
        );
    }
    Ok(true)
}

/// Remove the earlier replay `out_root/<id>`: first renamed to a hidden
/// name (so `out_root/<id>` is free at once and an interrupted removal
/// leaves only a hidden directory), then deleted.
fn remove_earlier_replay(out_root: &Path, id: &str) -> anyhow::Result<()> {
    static N: std::sync::atomic::AtomicU64 = std::sync::atomic::AtomicU64::new(0);
    let dest = out_root.join(id);
    let aside = out_root.join(format!(
        ".{id}.replaced-{}-{}",
        std::process::id(),
        N.fetch_add(1, std::sync::atomic::Ordering::Relaxed)
    ));
    std::fs::rename(&dest, &aside)
        .with_context(|| format!("moving the earlier replay {} aside", dest.display()))?;
    if let Err(e) = std::fs::remove_dir_all(&aside) {
        tracing::warn!(dir = %aside.display(), error = %e, "could not delete the earlier replay");
    }
    Ok(())
}

/// Replay `session_dir` into `out_root`: its reference too when it is a
/// material session, then the estimation, with the settings `overrides`
/// (lowest first) layered over what the session records, over `config`'s
/// `[estimator]` section. Earlier replays of the same sessions in
/// `out_root` are replaced; nothing is written when the input or the
/// settings are refused before any image is read.
pub fn replay(
    session_dir: &Path,
    out_root: &Path,
    reference_dir: Option<&Path>,
    config: &Config,
    overrides: &[SettingsLayer],
) -> anyhow::Result<ReplayReport> {
    let src = Session::open(session_dir)
        .with_context(|| format!("opening session {}", session_dir.display()))
        .exit_with(Exit::Usage)?;
    let mut report = ReplayReport {
        out: out_root.join(src.id()),
        ..ReplayReport::default()
    };
    let reference = if src.manifest().kind == SessionKind::Reference {
        None
    } else {
        let ref_dir = match reference_dir {
            Some(d) => d.to_path_buf(),
            None => {
                let id = src
                    .manifest()
                    .reference
                    .clone()
                    .context("the material session names no reference")
                    .exit_with(Exit::Usage)?;
                session_dir.parent().unwrap_or(Path::new(".")).join(id)
            }
        };
        let reference = Session::open(&ref_dir)
            .with_context(|| {
                format!(
                    "opening the reference session {} (give --reference DIR)",
                    ref_dir.display()
                )
            })
            .exit_with(Exit::Usage)?;
        let mut layers = recorded_layers(&src).exit_with(Exit::Usage)?;
        layers.extend(overrides.iter().cloned());
        let mut params = resolve_layers(&layers, config).exit_with(Exit::Usage)?;
        if src.manifest().replay_from == ReplayFrom::Separated
            && params.input == EstimatorInput::Total
        {
            // Only the separated images are there: the joint fit of the
            // total images has nothing to fit.
            eprintln!(
                "note: {} holds separated images only: estimating with input = \"separated\"",
                src.id()
            );
            params.input = EstimatorInput::Separated;
        }
        Some((reference, params))
    };
    let mut inputs: Vec<&Session> = vec![&src];
    if let Some((r, _)) = &reference {
        inputs.insert(0, r);
    }
    let dirs: Vec<&Path> = inputs.iter().map(|s| s.dir()).collect();
    let earlier = inputs
        .iter()
        .map(|s| check_destination(out_root, s.id(), &dirs))
        .collect::<anyhow::Result<Vec<bool>>>()
        .exit_with(Exit::Usage)?;
    for (s, earlier) in inputs.iter().zip(earlier) {
        if earlier {
            remove_earlier_replay(out_root, s.id())?;
        }
    }
    let Some((reference, params)) = reference else {
        let (out, ()) = replay_session(&src, out_root, None, |_| Ok(())).exit_with(Exit::Failed)?;
        compare_images(&src, &out, &mut report)?;
        return Ok(report);
    };
    let (replayed_ref, ()) =
        replay_session(&reference, out_root, None, |_| Ok(())).exit_with(Exit::Failed)?;
    compare_images(&reference, &replayed_ref, &mut report)?;
    let (material, out) = replay_session(&src, out_root, Some(&params), |writer| {
        let out = process::estimate(&replayed_ref, writer.session(), &params)?;
        process::store_estimate(&writer.images(), &out)?;
        Ok(out)
    })
    .exit_with(Exit::Failed)?;
    compare_images(&src, &material, &mut report)?;
    let recorded = src.read_json::<Value>(process::SUMMARY_FILE).ok();
    // An estimate made with other settings than the recorded one is meant
    // to differ: comparing the two would only report the change asked for.
    let same_settings = recorded
        .as_ref()
        .and_then(|s| serde_json::from_value::<EstimatorParams>(s.get("settings")?.clone()).ok())
        .is_some_and(|p| p == params);
    let mut compare = |file: &str, same: &dyn Fn() -> anyhow::Result<bool>| -> anyhow::Result<()> {
        let name = format!("{}/{file}", src.id());
        if same_settings {
            report.compared.push((name, same()?));
        } else {
            report.skipped.push(name);
        }
        Ok(())
    };
    if let Some(orig) = &recorded {
        compare(process::SUMMARY_FILE, &|| Ok(*orig == out.summary))?;
    }
    if let Ok(orig) = src.read_planes(process::WEIGHTS_FILE) {
        compare(process::WEIGHTS_FILE, &|| {
            Ok(planes_identical(
                &orig,
                &material.read_planes(process::WEIGHTS_FILE)?,
            ))
        })?;
    }
    report.summary = Some(out.summary);
    report.estimator = Some(params);
    Ok(report)
}

pub fn run(args: Args) -> anyhow::Result<()> {
    crate::cli::serve::init_logging(false);
    let config = crate::cli::serve::load_config(args.config.as_ref())?;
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
    let report = replay(
        &args.session,
        &args.out,
        args.reference.as_deref(),
        &config,
        &overrides,
    )?;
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
    let compared = report.compared.len();
    let identical = report.identical();
    println!(
        "{}",
        json!({
            "session": args.session,
            "out": report.out,
            "compared": compared,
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
