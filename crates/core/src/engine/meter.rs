//! The metering pass of an adaptive capture: each lit pattern shown and
//! taken once at the bracket's shortest exposure, its light rates handed to
//! the planner (`exposure_plan`), the chosen exposures put in the plan.
//! It runs before the session exists, so the session records the plan
//! before its first frame and a resume or a replay reads it back as it was
//! chosen. The metering frames are not kept; their total exposure is. The
//! job says it is metering, and how far, while it does.

use super::capture::{show_pattern, take_frame, CaptureContext, EngineError};
use super::job::{JobEvent, JobHandle, JobState, MeteringProgress};
use super::plan::{Plan, Step};
use crate::exposure_plan::{self, SnrTarget};
use crate::hdr::SensorModel;
use crate::rig::Rig;
use std::path::Path;
use std::sync::Arc;
use tracing::Instrument;

/// What every pattern's plan is chosen with: the ladder, its subsets
/// sorted once for the whole capture, the sensor's noise model, the target.
struct Planning<'a> {
    candidates: exposure_plan::Candidates,
    sensor: SensorModel,
    target: &'a SnrTarget,
}

/// An adaptive plan and what metering it cost.
pub struct Metered {
    pub plan: Plan,
    /// Exposure of the metering frames, seconds in all.
    pub exposure_s: f64,
}

/// `plan` (a fixed plan over the candidate ladder) with each lit pattern's
/// exposures chosen from a metering frame, and the dark pattern's the union
/// of theirs; `None` where the job was asked to stop first (between two
/// metering frames: there is no plan, so no session, to keep).
pub async fn adaptive_plan(
    ctx: &CaptureContext,
    rig: &mut Rig,
    job: &Arc<JobHandle>,
    plan: Plan,
    target: &SnrTarget,
) -> Result<Option<Metered>, EngineError> {
    let template = rig.template().clone();
    let sensor: SensorModel = template
        .sensor_model_as(Path::new("rig.sensor_model"))
        .map_err(EngineError::Session)?;
    let planning = Planning {
        candidates: exposure_plan::Candidates::new(&plan.exposures_s)
            .map_err(|e| EngineError::Internal(format!("the exposure ladder: {e}")))?,
        sensor,
        target,
    };
    let meter_s = plan.exposures_s[0];
    let total = plan.patterns.len();
    metered(job, 0, total, None);
    job.set_state(JobState::Metering);
    let mut lit = Vec::with_capacity(total);
    for (i, pattern) in plan.patterns.iter().enumerate() {
        if job.stop_requested().is_some() {
            return Ok(None);
        }
        let choice = meter_pattern(ctx, rig, job, &plan, i, &planning).await?;
        let event = JobEvent::Metering {
            pattern: pattern.to_string(),
            pattern_index: i + 1,
            patterns_total: total,
            exposure_s: meter_s,
            chosen_s: choice
                .exposures
                .iter()
                .map(|&k| plan.exposures_s[k])
                .collect(),
        };
        metered(job, i + 1, total, Some(event));
        lit.push(choice.exposures);
    }
    let mut dark: Vec<usize> = lit.iter().flatten().copied().collect();
    dark.sort_unstable();
    dark.dedup();
    let mut brackets = vec![dark];
    brackets.extend(lit);
    let exposure_s = meter_s * plan.patterns.len() as f64;
    let plan = plan.with_brackets(brackets)?;
    tracing::info!(
        frames = plan.frame_count(),
        exposure_s = plan.steps().iter().map(|s| s.exposure_s).sum::<f64>(),
        metering_s = exposure_s,
        "adaptive exposures chosen"
    );
    Ok(Some(Metered { plan, exposure_s }))
}

/// The exposures chosen for the `i`-th lit pattern of `plan`: the pattern
/// shown, one frame taken at the ladder's shortest exposure, its light
/// rates handed to the planner.
async fn meter_pattern(
    ctx: &CaptureContext,
    rig: &mut Rig,
    job: &Arc<JobHandle>,
    plan: &Plan,
    i: usize,
    planning: &Planning<'_>,
) -> Result<exposure_plan::Choice, EngineError> {
    let pattern = plan.patterns[i];
    let meter_s = plan.exposures_s[0];
    show_pattern(rig, pattern, plan.settle_s).await?;
    let step = Step {
        pattern_index: i + 1,
        pattern,
        exposure_index: 0,
        exposure_s: meter_s,
    };
    // The capture's own spans, so a metering frame's log lines (a retry,
    // a camera error) name its pattern like any frame's.
    let span = tracing::info_span!(
        "pattern",
        pattern = %pattern,
        index = step.pattern_index + 1,
        of = plan.pattern_count(),
        metering = true
    );
    let frame_span =
        tracing::info_span!(parent: &span, "frame", exposure = 0, exposure_s = meter_s);
    let frame = take_frame(ctx, rig, job, &step)
        .instrument(frame_span)
        .await?;
    let (t, g) = (frame.meta.exposure_s, frame.meta.gain);
    let rates: Vec<f32> = frame
        .pixels
        .iter()
        .map(|&raw| exposure_plan::metered_rate(&planning.sensor, raw, t, g))
        .collect();
    let gain = rig.template().gain;
    let choice = planning
        .candidates
        .choose(&planning.sensor, gain, &rates, planning.target)
        .map_err(|e| EngineError::Internal(format!("planning {pattern}'s exposures: {e}")))?;
    if !choice.reached {
        tracing::warn!(%pattern, snr = planning.target.snr, "no exposures reach the SNR target; taking every candidate");
    }
    Ok(choice)
}

/// Record that `done` of `total` lit patterns are metered, telling
/// subscribers with `event`.
fn metered(job: &JobHandle, done: usize, total: usize, event: Option<JobEvent>) {
    job.update(
        |s| {
            s.progress.metering = Some(MeteringProgress {
                patterns_done: done,
                patterns_total: total,
            })
        },
        event,
    );
}
