//! A session's results for the console beyond its files: the estimate
//! relit under a light the user picks, and the whole session as one
//! archive. Thin handlers over `Service::relight` and
//! `Service::session_archive` (`engine::results`).

use super::error::{ApiError, ErrorBody};
use super::extract::PathId;
use super::openapi::{GuardedErrors, Id, PathErrors};
use super::AppState;
use axum::body::{Body, Bytes};
use axum::extract::rejection::QueryRejection;
use axum::extract::{Query, State};
use axum::http::{header, HeaderValue};
use axum::response::{IntoResponse, Response};
use serde::Deserialize;
use utoipa::IntoParams;

/// The header of a relit picture that says which value it shows as white.
pub const PREVIEW_WHITE_HEADER: &str = "x-preview-white";

#[derive(Debug, Deserialize, IntoParams)]
#[serde(deny_unknown_fields)]
#[into_params(parameter_in = Query)]
pub struct RelightQuery {
    /// The incident light, in ROI pixels (origin top left), `render
    /// --light`'s syntax: `uniform` (the default), `line:x=COLUMN`,
    /// `line:y=ROW`, `point:x=X,y=Y`, `disc:r=R,cx=X,cy=Y`.
    pub light: Option<String>,
}

#[utoipa::path(
    get,
    path = "/v1/sessions/{id}/relight",
    operation_id = "relight_session",
    summary = "The session's estimate relit under a light (its subsurface light, eq. 8 on the ROI) as an 8-bit sRGB PNG, 0 black and the 99.5th percentile white.",
    params(("id" = Id, Path, description = "Material session id."), RelightQuery),
    responses(
        (status = 200, description = "PNG, grey or RGB, ROI-sized; in the units of the light the estimate was fitted to, the lit pixels' light being 1.", body = String, content_type = "image/png",
         headers(("X-Preview-White" = f32, description = "The value shown as white."))),
        (status = 409, description = "The session holds no estimate (code `not_finished`).", body = ErrorBody),
        (status = 422, description = "The light does not parse, is an image light, or lies outside the ROI (code `invalid_field`).", body = ErrorBody),
        PathErrors,
        GuardedErrors
    )
)]
pub async fn get_relit(
    State(st): State<AppState>,
    PathId(id): PathId,
    query: Result<Query<RelightQuery>, QueryRejection>,
) -> Result<Response, ApiError> {
    let Query(query) =
        query.map_err(|e| ApiError::invalid_field(format!("query: {}", e.body_text())))?;
    let spec = query.light.unwrap_or_else(|| "uniform".into());
    let relit = st.service.relight(&id, &spec).await?;
    // A float's decimal text is always a valid header value.
    let white = HeaderValue::try_from(relit.white.to_string()).map_err(|e| {
        ApiError::internal(format!("white {} is no header value: {e}", relit.white))
    })?;
    Ok((
        super::UNCACHED_PNG,
        [(PREVIEW_WHITE_HEADER, white)],
        relit.png,
    )
        .into_response())
}

#[utoipa::path(
    get,
    path = "/v1/sessions/{id}/archive",
    operation_id = "get_session_archive",
    summary = "The whole session as one tar archive (every file under `<id>/`), streamed as it is read.",
    params(("id" = Id, Path, description = "Session id.")),
    responses(
        (status = 200, description = "A tar archive; a download that stops early is cut off, not ended.", body = String, content_type = "application/x-tar",
         headers(("Content-Disposition" = String, description = "`attachment; filename=\"<id>.tar\"`"))),
        PathErrors,
        GuardedErrors
    )
)]
pub async fn get_archive(
    State(st): State<AppState>,
    PathId(id): PathId,
) -> Result<Response, ApiError> {
    let chunks = st.service.session_archive(&id).await?;
    let stream = futures::stream::unfold(chunks, |mut rx| async move {
        let chunk = rx.recv().await?;
        Some((chunk.map(Bytes::from), rx))
    });
    // Ids are letters, digits, '-', '_' and '.' (checked): a safe file name.
    let disposition = HeaderValue::try_from(format!("attachment; filename=\"{id}.tar\""))
        .map_err(|e| ApiError::internal(format!("session id {id:?} is no header value: {e}")))?;
    Ok((
        [
            (
                header::CONTENT_TYPE,
                HeaderValue::from_static("application/x-tar"),
            ),
            (header::CONTENT_DISPOSITION, disposition),
        ],
        Body::from_stream(stream),
    )
        .into_response())
}
