//! The live view and the projector control the console drives: thin
//! handlers over `Service::live_frame` and `Service::show_on_projector`.

use super::error::{ApiError, ErrorBody};
use super::extract::{JsonBody, PathId};
use super::openapi::{BodyErrors, GuardedErrors, Id, PathErrors};
use super::AppState;
use crate::engine::live::LiveFrameStatus;
use crate::engine::request::{LiveFrameRequest, ProjectorRequest};
use axum::extract::rejection::PathRejection;
use axum::extract::{Path, State};
use axum::http::StatusCode;
use axum::response::{IntoResponse, Response};
use axum::Json;

#[utoipa::path(
    post,
    path = "/v1/live/frame",
    operation_id = "take_live_frame",
    summary = "Take one frame for the live view: its statistics (histogram, clipped fractions, focus) and where its picture is.",
    request_body(content = Option<LiveFrameRequest>, description = "Empty or `{}` exposes for the middle of the configured bracket, with overlays."),
    responses(
        (status = 200, description = "The frame.", body = LiveFrameStatus),
        (status = 409, description = "A capture holds the camera, or another live request does (code `busy`).", body = ErrorBody),
        BodyErrors,
        GuardedErrors
    )
)]
pub async fn post_live_frame(
    State(st): State<AppState>,
    JsonBody(req): JsonBody<LiveFrameRequest>,
) -> Result<Json<LiveFrameStatus>, ApiError> {
    Ok(Json(st.service.live_frame(req).await?))
}

#[utoipa::path(
    get,
    path = "/v1/live/frames/{seq}",
    operation_id = "get_live_frame",
    summary = "A live frame's picture (8-bit PNG; with overlays, saturated pixels red and under-exposed ones blue), while it is the latest.",
    params(("seq" = u64, Path, description = "The frame's `seq`.")),
    responses(
        (status = 200, description = "PNG.", body = String, content_type = "image/png"),
        (status = 400, description = "`seq` is no number (code `invalid_path`).", body = ErrorBody),
        (status = 404, description = "No such frame, or a newer one replaced it (code `not_found`).", body = ErrorBody),
        GuardedErrors
    )
)]
pub async fn get_live_frame(
    State(st): State<AppState>,
    seq: Result<Path<u64>, PathRejection>,
) -> Result<Response, ApiError> {
    let Path(seq) = seq.map_err(|e| ApiError::bad_request("invalid_path", e.body_text()))?;
    let frame = st.service.live_png(seq)?;
    Ok((super::UNCACHED_PNG, frame.png.clone()).into_response())
}

#[utoipa::path(
    get,
    path = "/v1/scans/{id}/frame",
    operation_id = "get_job_frame",
    summary = "A running capture's latest recorded frame, drawn as the live view draws it (8-bit PNG, overlays on): the console's thumbnail.",
    params(("id" = Id, Path, description = "Job id.")),
    responses(
        (status = 200, description = "PNG.", body = String, content_type = "image/png"),
        (status = 204, description = "The job has no frame to show: none taken yet, or it has ended (a 204, not an error, so a page polling for it logs nothing when a capture ends)."),
        PathErrors,
        GuardedErrors
    )
)]
pub async fn get_job_frame(
    State(st): State<AppState>,
    PathId(id): PathId,
) -> Result<Response, ApiError> {
    let Some(png) = st.service.job_frame_png(&id).await? else {
        return Ok(StatusCode::NO_CONTENT.into_response());
    };
    Ok((super::UNCACHED_PNG, png).into_response())
}

#[utoipa::path(
    post,
    path = "/v1/projector",
    operation_id = "show_on_projector",
    summary = "Show a capture pattern by id, or an alignment aid (crosshair, grid, outline of the pattern region), while no capture runs.",
    request_body(content = Option<ProjectorRequest>, description = "Exactly one of `pattern` and `aid`; anything else is refused (code `invalid_field`)."),
    responses(
        (status = 204, description = "Shown."),
        (status = 409, description = "A capture holds the rig (code `busy`).", body = ErrorBody),
        BodyErrors,
        GuardedErrors
    )
)]
pub async fn post_projector(
    State(st): State<AppState>,
    JsonBody(req): JsonBody<ProjectorRequest>,
) -> Result<StatusCode, ApiError> {
    st.service.show_on_projector(req).await?;
    Ok(StatusCode::NO_CONTENT)
}
