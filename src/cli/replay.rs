//! `scatterscan replay SESSION [--out DIR]`: run HDR merge, separation and
//! estimation again, offline, from what a session recorded, through the
//! same code the service runs ([`crate::engine::process`]), and compare the
//! result with what the session holds.
//!
//! What replay starts from is the session's `replay_from`: `raw` (captured
//! frames), `hdr` (HDR images, e.g. a hand-built session) or `separated`.
//! The replayed session is written to `DIR/<id>` (manifest, images,
//! `results/`), itself replayable from HDR.

use crate::engine::plan::{Plan, SeparationGroup};
use crate::engine::process::{self, hdr_from_planes, Processor};
use crate::engine::request::{EstimatorParams, EstimatorSettings};
use crate::patterns::{self, PatternId};
use crate::session::{
    Planes, ReplayFrom, Session, SessionKind, SessionStart, SessionWriter, Status,
};
use anyhow::{bail, Context};
use serde_json::{json, Value};
use std::path::{Path, PathBuf};

#[derive(clap::Args, Debug)]
pub struct Args {
    /// The session directory to replay.
    pub session: PathBuf,
    /// Where the replayed session(s) go (default: `./replay`).
    #[arg(long, default_value = "replay")]
    pub out: PathBuf,
    /// Reference session directory for a material session (default: the
    /// one its manifest names, next to it).
    #[arg(long)]
    pub reference: Option<PathBuf>,
    /// Estimate with this many Gaussians instead of the recorded setting.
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
    pub summary: Option<Value>,
}

impl ReplayReport {
    pub fn identical(&self) -> bool {
        self.compared.iter().all(|(_, same)| *same)
    }
}

fn start_for(src: &Session, replay_from: ReplayFrom, origin: &Path) -> SessionStart {
    let m = src.manifest();
    let mut extra = m.extra.clone();
    extra.insert("replayed_from".into(), json!(origin.display().to_string()));
    SessionStart {
        id: m.id.clone(),
        kind: m.kind,
        reference: m.reference.clone(),
        created: m.created,
        rig: m.rig.clone(),
        plan: m.plan.clone(),
        replay_from,
        extra,
    }
}

/// Replay one session's image processing into `out_root/<id>`. Returns the
/// replayed session and the comparisons made.
pub fn replay_images(
    src: &Session,
    out_root: &Path,
    report: &mut ReplayReport,
) -> anyhow::Result<Session> {
    let plan = plan_of(src)?;
    let from = src.manifest().replay_from;
    let out_from = match from {
        ReplayFrom::Separated => ReplayFrom::Separated,
        _ => ReplayFrom::Hdr,
    };
    let mut writer = SessionWriter::create(out_root, start_for(src, out_from, src.dir()))
        .with_context(|| {
            format!(
                "creating the replay of {} under {}",
                src.id(),
                out_root.display()
            )
        })?;
    // A replay that stops on bad input is recorded as failed, with the
    // reason, so its partial output is never taken for a complete one.
    if let Err(e) = replay_into(src, &plan, &writer) {
        let reason = format!("{e:#}");
        if let Err(f) = writer.finish(Status::Failed { reason }, chrono::Utc::now()) {
            tracing::warn!(error = %f, "could not mark the replay failed");
        }
        return Err(e);
    }
    writer.finish(Status::Completed, chrono::Utc::now())?;
    let out = Session::open(writer.session().dir())?;
    if from == ReplayFrom::Raw {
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
    }
    Ok(out)
}

/// Merge, separate or copy `src`'s images into `writer`'s session.
fn replay_into(src: &Session, plan: &Plan, writer: &SessionWriter) -> anyhow::Result<()> {
    let from = src.manifest().replay_from;
    let mut processor = Processor::new(plan.clone(), writer.images(), writer.session())?;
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
            for p in patterns::reference_sequence() {
                let p = p.to_string();
                let name = if src.manifest().kind == SessionKind::Material {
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
                if src.manifest().kind == SessionKind::Material {
                    images.write_separated(&p, &refs)?;
                } else {
                    images.write_hdr(&p, &refs)?;
                }
            }
        }
    }
    Ok(())
}

/// The estimator settings a session's results were made with.
pub fn recorded_params(material: &Session) -> Option<EstimatorParams> {
    let v: Value = material.read_json(process::SUMMARY_FILE).ok()?;
    serde_json::from_value(v["settings"].clone()).ok()
}

/// Replay `session_dir` into `out_root`: its reference too when it is a
/// material session, then the estimation.
pub fn replay(
    session_dir: &Path,
    out_root: &Path,
    reference_dir: Option<&Path>,
    params_override: Option<EstimatorParams>,
) -> anyhow::Result<ReplayReport> {
    let src = Session::open(session_dir)
        .with_context(|| format!("opening session {}", session_dir.display()))?;
    let mut report = ReplayReport {
        out: out_root.join(src.id()),
        ..ReplayReport::default()
    };
    if src.manifest().kind == SessionKind::Reference {
        replay_images(&src, out_root, &mut report)?;
        return Ok(report);
    }
    let ref_dir = match reference_dir {
        Some(d) => d.to_path_buf(),
        None => {
            let id = src
                .manifest()
                .reference
                .clone()
                .context("the material session names no reference")?;
            session_dir.parent().unwrap_or(Path::new(".")).join(id)
        }
    };
    let reference = Session::open(&ref_dir).with_context(|| {
        format!(
            "opening the reference session {} (give --reference DIR)",
            ref_dir.display()
        )
    })?;
    let replayed_ref = replay_images(&reference, out_root, &mut report)?;
    let material = replay_images(&src, out_root, &mut report)?;
    let params = match params_override {
        Some(p) => p,
        None => match recorded_params(&src) {
            Some(p) => p,
            None => EstimatorSettings::default().resolve(&crate::config::Config::default())?,
        },
    };
    let out = process::estimate(&replayed_ref, &material, &params)?;
    let writer = SessionWriter::reopen(material.dir())?;
    process::store_estimate(&writer.images(), &out)?;
    drop(writer);
    if let Ok(orig) = src.read_json::<Value>(process::SUMMARY_FILE) {
        report.compared.push((
            format!("{}/{}", src.id(), process::SUMMARY_FILE),
            orig == out.summary,
        ));
    }
    if let Ok(orig) = src.read_planes(process::WEIGHTS_FILE) {
        let again = material.read_planes(process::WEIGHTS_FILE)?;
        report.compared.push((
            format!("{}/{}", src.id(), process::WEIGHTS_FILE),
            planes_identical(&orig, &again),
        ));
    }
    report.summary = Some(out.summary);
    Ok(report)
}

pub fn run(args: Args) -> anyhow::Result<()> {
    crate::cli::serve::init_logging(false);
    let params = match args.gaussians {
        Some(g) => {
            let settings = EstimatorSettings {
                gaussians: Some(g),
                ..EstimatorSettings::default()
            };
            Some(settings.resolve(&crate::config::Config::default())?)
        }
        None => None,
    };
    let report = replay(&args.session, &args.out, args.reference.as_deref(), params)?;
    for (file, same) in &report.compared {
        println!("{} {file}", if *same { "identical" } else { "DIFFERS  " });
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
        json!({"session": args.session, "out": report.out, "compared": compared, "identical": identical})
    );
    if !identical {
        bail!("the replay differs from the recorded results (see the lines marked DIFFERS)");
    }
    Ok(())
}
