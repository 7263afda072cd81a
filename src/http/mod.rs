//! The HTTP API (axum): routes, JSON errors, SSE and the OpenAPI document.
//! Field-by-field reference: `docs/http-api.md`; machine-readable:
//! `GET /openapi.json`. Handlers are thin: they validate and call the
//! [`Service`]; nothing here touches the rig or the disk directly except
//! streaming a session file the service resolved.

pub mod auth;
pub mod error;
pub mod extract;
pub mod openapi;
pub mod sse;

use crate::engine::request::{EstimateRequest, ReferenceRequest, ResumeRequest, ScanRequest};
use crate::engine::Service;
use axum::body::Body;
use axum::extract::{DefaultBodyLimit, Path, Request, State};
use axum::http::{header, HeaderValue, StatusCode};
use axum::middleware::{self, Next};
use axum::response::{IntoResponse, Response};
use axum::routing::{get, post};
use axum::{Json, Router};
use error::ApiError;
use extract::{check_id, JsonBody, PathId};
use std::sync::atomic::Ordering;
use std::sync::Arc;

#[derive(Clone)]
pub struct AppState {
    pub service: Arc<Service>,
    /// Required bearer token, if any.
    pub token: Option<Arc<str>>,
}

/// The whole API. `max_body_bytes` bounds every request body.
pub fn router(state: AppState, max_body_bytes: usize) -> Router {
    let api = Router::new()
        .route("/v1/references", post(post_reference))
        .route("/v1/scans", post(post_scan))
        .route("/v1/scans/{id}", get(get_scan))
        .route("/v1/scans/{id}/events", get(get_events))
        .route("/v1/scans/{id}/cancel", post(post_cancel))
        .route("/v1/scans/{id}/resume", post(post_resume))
        .route("/v1/sessions", get(get_sessions))
        .route("/v1/sessions/{id}", get(get_session))
        .route("/v1/sessions/{id}/files/{*name}", get(get_session_file))
        .route("/v1/sessions/{id}/estimate", post(post_estimate))
        .route("/metrics", get(get_metrics))
        .route_layer(middleware::from_fn_with_state(state.clone(), require_token));
    Router::new()
        .route("/healthz", get(get_health))
        .route("/openapi.json", get(get_openapi))
        .merge(api)
        .fallback(not_found)
        .method_not_allowed_fallback(method_not_allowed)
        .layer(DefaultBodyLimit::max(max_body_bytes))
        .layer(middleware::from_fn_with_state(
            state.clone(),
            count_requests,
        ))
        .with_state(state)
}

async fn require_token(State(st): State<AppState>, req: Request, next: Next) -> Response {
    match auth::check(st.token.as_deref(), req.headers()) {
        Ok(()) => next.run(req).await,
        Err(e) => {
            let mut resp = e.into_response();
            resp.headers_mut()
                .insert(header::WWW_AUTHENTICATE, HeaderValue::from_static("Bearer"));
            resp
        }
    }
}

async fn count_requests(State(st): State<AppState>, req: Request, next: Next) -> Response {
    let resp = next.run(req).await;
    let m = st.service.metrics();
    m.http_requests.fetch_add(1, Ordering::Relaxed);
    if resp.status().is_client_error() {
        m.http_client_errors.fetch_add(1, Ordering::Relaxed);
    } else if resp.status().is_server_error() {
        m.http_server_errors.fetch_add(1, Ordering::Relaxed);
    }
    resp
}

async fn not_found(req: Request) -> ApiError {
    ApiError::not_found(format!(
        "no route {} {} (see GET /openapi.json)",
        req.method(),
        req.uri().path()
    ))
}

async fn method_not_allowed(req: Request) -> ApiError {
    ApiError::new(
        StatusCode::METHOD_NOT_ALLOWED,
        "method_not_allowed",
        format!("{} is not allowed on {}", req.method(), req.uri().path()),
    )
}

async fn get_health(State(st): State<AppState>) -> Json<serde_json::Value> {
    Json(st.service.health())
}

async fn get_openapi() -> Json<serde_json::Value> {
    Json(openapi::document())
}

async fn get_metrics(State(st): State<AppState>) -> impl IntoResponse {
    (
        [(
            header::CONTENT_TYPE,
            "text/plain; version=0.0.4; charset=utf-8",
        )],
        st.service.metrics().render(),
    )
}

async fn post_reference(
    State(st): State<AppState>,
    JsonBody(req): JsonBody<ReferenceRequest>,
) -> Result<(StatusCode, Json<crate::engine::job::JobStatus>), ApiError> {
    let status = st.service.start_reference(req)?;
    Ok((StatusCode::ACCEPTED, Json(status)))
}

async fn post_scan(
    State(st): State<AppState>,
    JsonBody(req): JsonBody<ScanRequest>,
) -> Result<(StatusCode, Json<crate::engine::job::JobStatus>), ApiError> {
    let status = st.service.start_scan(req).await?;
    Ok((StatusCode::ACCEPTED, Json(status)))
}

async fn get_scan(
    State(st): State<AppState>,
    PathId(id): PathId,
) -> Result<Json<crate::engine::job::JobStatus>, ApiError> {
    Ok(Json(st.service.job(&id).await?.snapshot()))
}

async fn get_events(State(st): State<AppState>, PathId(id): PathId) -> Result<Response, ApiError> {
    let job = st.service.job(&id).await?;
    Ok(sse::events(job).into_response())
}

async fn post_cancel(
    State(st): State<AppState>,
    PathId(id): PathId,
) -> Result<(StatusCode, Json<crate::engine::job::JobStatus>), ApiError> {
    let status = st.service.cancel(&id).await?;
    Ok((StatusCode::ACCEPTED, Json(status)))
}

async fn post_resume(
    State(st): State<AppState>,
    PathId(id): PathId,
    JsonBody(req): JsonBody<ResumeRequest>,
) -> Result<(StatusCode, Json<crate::engine::job::JobStatus>), ApiError> {
    let status = st.service.resume(&id, req).await?;
    Ok((StatusCode::ACCEPTED, Json(status)))
}

async fn get_sessions(State(st): State<AppState>) -> Result<Json<serde_json::Value>, ApiError> {
    let list = st.service.list_sessions().await?;
    Ok(Json(serde_json::json!({ "sessions": list })))
}

async fn get_session(
    State(st): State<AppState>,
    PathId(id): PathId,
) -> Result<Json<serde_json::Value>, ApiError> {
    let v = st.service.session(&id).await?;
    Ok(Json(v))
}

async fn get_session_file(
    State(st): State<AppState>,
    Path((id, name)): Path<(String, String)>,
) -> Result<Response, ApiError> {
    check_id("session", &id)?;
    let path = st.service.session_file(&id, &name).await?;
    let file = tokio::fs::File::open(&path).await.map_err(|e| {
        ApiError::not_found(format!("session {id:?} has no readable file {name:?}: {e}"))
    })?;
    let len = file.metadata().await.map(|m| m.len()).ok();
    let content_type = match path.extension().and_then(|e| e.to_str()) {
        Some("json") => "application/json",
        Some("png") => "image/png",
        Some("exr") => "image/x-exr",
        Some("csv") => "text/csv",
        Some("txt") | Some("md") => "text/plain; charset=utf-8",
        _ => "application/octet-stream",
    };
    let stream = file_chunks(file);
    let mut resp = Response::new(Body::from_stream(stream));
    let h = resp.headers_mut();
    h.insert(header::CONTENT_TYPE, HeaderValue::from_static(content_type));
    if let Some(len) = len {
        h.insert(header::CONTENT_LENGTH, HeaderValue::from(len));
    }
    Ok(resp)
}

/// A file as a stream of chunks, so large EXRs are not held in memory.
fn file_chunks(
    file: tokio::fs::File,
) -> impl futures::Stream<Item = std::io::Result<axum::body::Bytes>> {
    use tokio::io::AsyncReadExt;
    futures::stream::unfold(Some(file), |state| async move {
        let mut file = state?;
        let mut buf = vec![0u8; 256 * 1024];
        match file.read(&mut buf).await {
            Ok(0) => None,
            Ok(n) => {
                buf.truncate(n);
                Some((Ok(axum::body::Bytes::from(buf)), Some(file)))
            }
            Err(e) => Some((Err(e), None)),
        }
    })
}

async fn post_estimate(
    State(st): State<AppState>,
    PathId(id): PathId,
    JsonBody(req): JsonBody<EstimateRequest>,
) -> Result<(StatusCode, Json<crate::engine::job::JobStatus>), ApiError> {
    let status = st.service.start_estimate(&id, req).await?;
    Ok((StatusCode::ACCEPTED, Json(status)))
}
