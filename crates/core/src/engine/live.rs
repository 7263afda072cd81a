//! The console's hold on the rig between captures: single live frames and
//! what the projector shows for alignment. A capture owns the rig for its
//! whole length, so while one runs both refuse with `Busy`; a capture that
//! starts while a live frame is being taken waits for that one frame.

use super::request::{LiveFrameRequest, ProjectorChoice, ProjectorRequest};
use super::{lock_live, Service, ServiceError};
use crate::image::Rect;
use crate::live::{self, FrameStats};
use crate::rig::Rig;
use serde::Serialize;
use std::sync::atomic::Ordering;
use std::sync::Arc;
use std::time::Duration;

/// How long a live request waits for the rig another live request holds
/// (one frame, on a healthy camera) before it gives up as busy.
const RIG_WAIT: Duration = Duration::from_secs(3);

/// The latest live frame, kept until the next one replaces it.
pub struct LiveFrame {
    pub seq: u64,
    pub png: Vec<u8>,
}

/// What `POST /v1/live/frame` answers.
#[derive(Clone, Debug, Serialize, utoipa::ToSchema)]
pub struct LiveFrameStatus {
    /// Increases with every live frame.
    pub seq: u64,
    /// Where the frame's PNG is fetched (until the next frame replaces it).
    pub image: String,
    /// The exposure the camera reports, seconds.
    pub exposure_s: f64,
    /// The gain the camera reports for this frame (linear, 1.0 = unity).
    pub gain: f64,
    pub stats: FrameStats,
    /// The reported ROI in the frame's pixels: inside it the results;
    /// between it and the frame's border the fit margin.
    #[schema(value_type = Object)]
    pub roi_in_frame: Rect,
    /// The captured region on the sensor, which the frame shows.
    #[schema(value_type = Object)]
    pub captured_region: Rect,
    /// Where the projector's pattern region lands in the frame: its four
    /// corners `[x, y]` (frame pixels; the region's top left, top right,
    /// bottom right, bottom left), where the rig knows how projector maps
    /// onto camera (the simulated rig); null on a real rig.
    #[schema(value_type = Option<Vec<Vec<f64>>>)]
    pub pattern_region_in_frame: Option<[[f64; 2]; 4]>,
}

/// Where live frame `seq` is served.
pub fn live_frame_url(seq: u64) -> String {
    format!("/v1/live/frames/{seq}")
}

impl Service {
    /// The rig, while no capture runs: `Busy` naming the capture that holds
    /// it, also when one claims it while this waits.
    async fn idle_rig(&self) -> Result<tokio::sync::MutexGuard<'_, Rig>, ServiceError> {
        self.check_idle()?;
        let rig = tokio::time::timeout(RIG_WAIT, self.rig.lock()).await;
        self.check_idle()?;
        rig.map_err(|_| {
            ServiceError::CameraBusy(format!(
                "another live request has held the camera for over {} s",
                RIG_WAIT.as_secs()
            ))
        })
    }

    /// Take one frame for the live view and keep its picture.
    pub async fn live_frame(&self, req: LiveFrameRequest) -> Result<LiveFrameStatus, ServiceError> {
        let exposure = req.exposure(&self.config, self.exposure_range)?;
        let gain = req.gain(&self.config, self.gain_range)?;
        let (frame, pattern_region_in_frame) = {
            let mut rig = self.idle_rig().await?;
            rig.set_gain(gain).await.map_err(|e| {
                ServiceError::Internal(format!("live frame: setting gain {gain}: {e}"))
            })?;
            let frame = rig
                .capture(exposure)
                .await
                .map_err(|e| ServiceError::Internal(format!("live frame: {e}")))?;
            (frame, rig.pattern_region_in_frame())
        };
        let overlays = req.overlays.unwrap_or(true);
        let (frame, stats, png) = tokio::task::spawn_blocking(move || {
            let stats = live::stats(&frame)?;
            let png = live::render_png(&frame, overlays)?;
            Ok::<_, live::LiveError>((frame, stats, png))
        })
        .await
        .map_err(|e| ServiceError::Internal(format!("the live-frame thread stopped: {e}")))?
        .map_err(|e| ServiceError::Internal(e.to_string()))?;
        let seq = self.live_seq.fetch_add(1, Ordering::Relaxed) + 1;
        *lock_live(&self.live) = Some(Arc::new(LiveFrame { seq, png }));
        let captured = self.template.roi;
        // A validated rig's reported ROI lies inside the captured region;
        // where it would not, the frame shows no margin.
        let roi_in_frame = self
            .template
            .reported_in_frame()
            .unwrap_or_else(|| Rect::new(0, 0, captured.width, captured.height));
        Ok(LiveFrameStatus {
            seq,
            image: live_frame_url(seq),
            exposure_s: frame.meta.exposure_s,
            gain: frame.meta.gain,
            stats,
            roi_in_frame,
            captured_region: captured,
            pattern_region_in_frame,
        })
    }

    /// Live frame `seq`'s PNG, while it is the latest.
    pub fn live_png(&self, seq: u64) -> Result<Arc<LiveFrame>, ServiceError> {
        match &*lock_live(&self.live) {
            Some(f) if f.seq == seq => Ok(f.clone()),
            _ => Err(ServiceError::NotFound {
                what: "live frame (only the latest is kept)",
                id: seq.to_string(),
            }),
        }
    }

    /// The latest frame capture `id` recorded, as the live view draws it
    /// (overlays on); none before its first frame and once it ended.
    pub async fn job_frame_png(
        self: &Arc<Self>,
        id: &str,
    ) -> Result<Option<Vec<u8>>, ServiceError> {
        let Some(frame) = self.job(id).await?.latest_frame() else {
            return Ok(None);
        };
        tokio::task::spawn_blocking(move || live::render_png(&frame, true))
            .await
            .map_err(|e| ServiceError::Internal(format!("the thumbnail thread stopped: {e}")))?
            .map(Some)
            .map_err(|e| ServiceError::Internal(e.to_string()))
    }

    /// Show a pattern or an alignment aid on the projector.
    pub async fn show_on_projector(&self, req: ProjectorRequest) -> Result<(), ServiceError> {
        let choice = req.choice()?;
        let mut rig = self.idle_rig().await?;
        match choice {
            ProjectorChoice::Pattern(id) => rig.show(id, 0.0).await,
            ProjectorChoice::Aid(aid) => rig.show_aid(aid).await,
        }
        .map_err(|e| ServiceError::Internal(format!("projector: {e}")))
    }
}
