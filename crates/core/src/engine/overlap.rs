//! A material scan's estimate, begun while the scan still captures.
//!
//! An estimate with a held-out check is a fit without the held-out
//! patterns, then the check on them (and, where configured, a refit on all
//! of them, warm-started from the first; `docs/estimator.md`). A scan that
//! estimates captures the held-out check's separation groups last ([`captured_last`],
//! `Plan::taking_last`), the processing stage tells a [`Readiness`] each
//! image it stores, and once every image the first fit needs is stored
//! that fit runs on the blocking pool while the held-out patterns are
//! still being captured. After the last frame only the held-out images'
//! reading, the evaluation of every pattern and any refit remain.
//!
//! The estimate is the one a re-estimate of the same session computes, bit
//! for bit: `process::estimate` goes through the same two halves.
//!
//! A capture that does not complete drops its [`Readiness`] unsignalled,
//! and the waiting fit ends without running; one already running cannot
//! be stopped halfway (the estimator has no cancellation point) and is
//! discarded when it ends.

use super::capture::{spawn_blocking_in_span, CaptureContext, CaptureSpec};
use super::job::JobHandle;
use super::process::{self, HeldOutStage, ProcessError, STORED_HDR, STORED_SEPARATED};
use crate::patterns::PatternId;
use crate::session::{Session, SessionKind};
use std::collections::HashSet;
use std::sync::Arc;
use tokio::sync::oneshot;

/// The lit patterns `spec` captures last: the held-out check's groups of
/// a material scan that estimates, nothing otherwise.
pub fn captured_last(spec: &CaptureSpec) -> Vec<PatternId> {
    match (spec.kind, &spec.estimate) {
        (SessionKind::Material, Some(params)) => process::held_out_captures(params),
        _ => Vec::new(),
    }
}

/// What the first fit still waits for; it is told to start when nothing is
/// missing.
pub struct Readiness {
    missing: HashSet<(String, &'static str)>,
    go: Option<oneshot::Sender<()>>,
}

impl Readiness {
    /// The processing stage stored `done` (`(name, stage)` as
    /// `Processor::add` reports them).
    pub fn stored(&mut self, done: &[(String, &'static str)]) {
        for d in done {
            self.missing.remove(d);
        }
        self.start_if_ready();
    }

    fn start_if_ready(&mut self) {
        if self.missing.is_empty() {
            if let Some(go) = self.go.take() {
                // The fit's task ends only after it heard this or the
                // sender went away, so the receiver is there.
                let _ = go.send(());
            }
        }
    }
}

/// The first fit, begun during a capture.
pub struct BegunFit {
    /// Frames the capture had recorded when the fit began.
    pub at_frame: usize,
    /// What [`process::fit_held_out`] returned.
    pub fit: Result<Option<HeldOutStage>, ProcessError>,
}

/// The first fit's task: `None` when the capture ended before it could
/// start.
pub type PendingFit = tokio::task::JoinHandle<Option<BegunFit>>;

/// Prepares the first fit of the estimate `spec` asks for, against
/// `material` as it stands before this run's first frame (a resume may
/// hold every image it needs already: it starts at once). `None` where
/// nothing is to be estimated or there is no held-out check.
pub fn begin(
    ctx: &CaptureContext,
    job: &Arc<JobHandle>,
    spec: &CaptureSpec,
    material: &Session,
) -> Option<(Readiness, PendingFit)> {
    let (Some(params), Some(reference_id)) = (spec.estimate.clone(), spec.reference.clone()) else {
        return None;
    };
    if spec.kind != SessionKind::Material {
        return None;
    }
    let needs = process::held_out_fit_needs(&params);
    if needs.is_empty() {
        return None;
    }
    let missing = needs
        .into_iter()
        .filter(|(name, stage)| match *stage {
            STORED_HDR => !material.has_hdr(name),
            STORED_SEPARATED => !material.has_separated(name),
            _ => true,
        })
        .collect();
    let (state_dir, limit) = (ctx.state_dir.clone(), ctx.estimate_memory_limit);
    let (go, started) = oneshot::channel();
    let material_dir = material.dir().to_path_buf();
    let progress = job.clone();
    let task = spawn_blocking_in_span(move || {
        started.blocking_recv().ok()?;
        let at_frame = progress.snapshot().progress.frames_done;
        tracing::info!(
            at_frame,
            "every image but the held-out patterns' is stored: fitting without them"
        );
        let fit = || {
            let reference = Session::open_in(&state_dir, &reference_id)?;
            let material = Session::open(&material_dir)?;
            process::fit_held_out(&reference, &material, &params, limit, &mut |p| {
                progress.estimation_progress(p)
            })
        };
        Some(BegunFit {
            at_frame,
            fit: fit(),
        })
    });
    let mut ready = Readiness {
        missing,
        go: Some(go),
    };
    ready.start_if_ready();
    Some((ready, task))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_fit_is_told_to_start_once_the_last_missing_image_is_stored() {
        let (go, mut started) = oneshot::channel();
        let mut ready = Readiness {
            missing: [("a".to_string(), STORED_HDR), ("b".to_string(), STORED_HDR)].into(),
            go: Some(go),
        };
        ready.stored(&[("a".into(), STORED_SEPARATED)]);
        ready.stored(&[("a".into(), STORED_HDR), ("c".into(), STORED_HDR)]);
        assert!(started.try_recv().is_err(), "started with b missing");
        ready.stored(&[("b".into(), STORED_HDR)]);
        assert_eq!(started.try_recv(), Ok(()));
        // Later images change nothing.
        ready.stored(&[("d".into(), STORED_HDR)]);
    }
}
