//! The HTTP API (axum): routes, JSON errors, SSE and the OpenAPI document.
//! Field-by-field reference: `docs/http-api.md`; machine-readable:
//! `GET /openapi.json`. Handlers are thin: they validate and call the
//! [`Service`]; nothing here touches the rig or the disk directly except
//! streaming a session file the service resolved.

pub mod auth;
pub mod console;
pub mod error;
pub mod extract;
pub mod guard;
pub mod live;
pub mod openapi;
pub mod results;
pub mod sse;

use crate::engine::job::JobStatus;
use crate::engine::request::{EstimateRequest, ReferenceRequest, ResumeRequest, ScanRequest};
use crate::engine::Service;
use auth::{Credentials, LoginRequest};
use axum::body::Body;
use axum::extract::rejection::PathRejection;
use axum::extract::{DefaultBodyLimit, Path, Request, State};
use axum::http::{header, HeaderMap, HeaderValue, StatusCode};
use axum::middleware::{self, Next};
use axum::response::{IntoResponse, Response};
use axum::routing::get;
use axum::{Json, Router};
use error::{ApiError, ErrorBody};
use extract::{check_id, JsonBody, PathId};
use guard::HostPolicy;
use openapi::{BodyErrors, GuardedErrors, Id, PathErrors, SessionList};
use std::sync::atomic::Ordering;
use std::sync::{Arc, LazyLock};
use utoipa::OpenApi;
use utoipa_axum::router::OpenApiRouter;
use utoipa_axum::routes;

/// Headers of a PNG drawn for one response (a live frame, a capture's
/// thumbnail, a relit preview): the next frame or request replaces it, so
/// nothing is gained by storing it.
const UNCACHED_PNG: [(header::HeaderName, HeaderValue); 2] = [
    (header::CONTENT_TYPE, HeaderValue::from_static("image/png")),
    (header::CACHE_CONTROL, HeaderValue::from_static("no-store")),
];

#[derive(Clone)]
pub struct AppState {
    pub service: Arc<Service>,
    /// The token, if one is required, and the browser sessions opened with it.
    pub credentials: Arc<Credentials>,
    /// The hosts the daemon answers for.
    pub hosts: Arc<HostPolicy>,
}

/// Where a job's status is read: the `Location` of every 202.
pub fn job_url(id: &str) -> String {
    format!("/v1/scans/{id}")
}

/// The routes anyone may call. `routes!` registers each handler at the
/// path its `#[utoipa::path]` names, so a route cannot be served without
/// being in the document.
fn open_routes() -> OpenApiRouter<AppState> {
    OpenApiRouter::new()
        .routes(routes!(get_health))
        .routes(routes!(get_openapi))
        .routes(routes!(post_login))
        .routes(routes!(post_logout))
        .routes(routes!(console::get_page))
        .routes(routes!(console::get_script))
        .routes(routes!(console::get_scan_script))
        .routes(routes!(console::get_style))
        .routes(routes!(console::get_icon))
        .routes(routes!(console::get_results_script))
}

/// The routes behind the bearer token, when one is configured.
fn guarded_routes() -> OpenApiRouter<AppState> {
    OpenApiRouter::new()
        .routes(routes!(post_reference))
        .routes(routes!(post_scan))
        .routes(routes!(get_scan))
        .routes(routes!(get_events))
        .routes(routes!(post_cancel))
        .routes(routes!(post_resume))
        .routes(routes!(get_sessions))
        .routes(routes!(get_session))
        .routes(routes!(post_estimate))
        .routes(routes!(get_metrics))
        .routes(routes!(live::post_live_frame))
        .routes(routes!(live::get_live_frame))
        .routes(routes!(live::get_job_frame))
        .routes(routes!(live::post_projector))
        .routes(routes!(results::get_relit))
        .routes(routes!(results::get_archive))
        // axum's wildcard `{*name}` is no OpenAPI path template: this one
        // route is registered by hand and documented through `ApiDoc`.
        .route("/v1/sessions/{id}/files/{*name}", get(get_session_file))
}

/// The OpenAPI document of [`router`]'s routes.
pub fn document() -> utoipa::openapi::OpenApi {
    let mut doc = OpenApiRouter::<AppState>::with_openapi(openapi::ApiDoc::openapi())
        .merge(open_routes())
        .merge(guarded_routes())
        .into_openapi();
    openapi::bodies_may_be_absent(&mut doc);
    openapi::browser_refusals(&mut doc);
    doc
}

static DOCUMENT: LazyLock<utoipa::openapi::OpenApi> = LazyLock::new(document);

/// The whole API. `max_body_bytes` bounds every request body.
///
/// Outermost first: the security headers go on every response, refusals
/// included; every request is counted; foreign hosts and origins are
/// refused before any route is looked up (`guard`). The token is checked
/// before the content type, and both only where a route matched, so an
/// unknown route is still a 404 and a wrong method a 405.
pub fn router(state: AppState, max_body_bytes: usize) -> Router {
    let guarded = guarded_routes()
        .route_layer(middleware::from_fn(guard::require_json))
        .route_layer(middleware::from_fn_with_state(state.clone(), require_token));
    let open = open_routes().route_layer(middleware::from_fn(guard::require_json));
    let (routes, _) = OpenApiRouter::new()
        .merge(open)
        .merge(guarded)
        .split_for_parts();
    routes
        .fallback(not_found)
        .method_not_allowed_fallback(method_not_allowed)
        .layer(DefaultBodyLimit::max(max_body_bytes))
        .layer(middleware::from_fn_with_state(
            state.hosts.clone(),
            guard::refuse_foreign,
        ))
        .layer(middleware::from_fn_with_state(
            state.clone(),
            count_requests,
        ))
        .layer(middleware::from_fn(guard::security_headers))
        .with_state(state)
}

/// 202 Accepted with the job's status, and its `Location`.
fn accepted(status: JobStatus) -> Result<Response, ApiError> {
    let location = HeaderValue::try_from(job_url(&status.id)).map_err(|e| {
        ApiError::internal(format!("job id {:?} is no header value: {e}", status.id))
    })?;
    Ok((
        StatusCode::ACCEPTED,
        [(header::LOCATION, location)],
        Json(status),
    )
        .into_response())
}

async fn require_token(State(st): State<AppState>, req: Request, next: Next) -> Response {
    match st.credentials.check(req.headers()) {
        Ok(()) => next.run(req).await,
        Err(e) => challenge(e),
    }
}

/// A 401 names the scheme that would be accepted.
fn challenge(e: ApiError) -> Response {
    let unauthorized = e.status == StatusCode::UNAUTHORIZED;
    let mut resp = e.into_response();
    if unauthorized {
        resp.headers_mut()
            .insert(header::WWW_AUTHENTICATE, HeaderValue::from_static("Bearer"));
    }
    resp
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

#[utoipa::path(
    get,
    path = "/healthz",
    operation_id = "get_health",
    summary = "Liveness and what the service runs on.",
    security(()),
    responses((status = 200, description = "Healthy.", body = Object))
)]
async fn get_health(State(st): State<AppState>) -> Json<serde_json::Value> {
    Json(st.service.health())
}

#[utoipa::path(
    get,
    path = "/openapi.json",
    operation_id = "get_openapi",
    summary = "This document.",
    security(()),
    responses((status = 200, description = "OpenAPI 3.1 document.", body = Object))
)]
async fn get_openapi() -> Json<utoipa::openapi::OpenApi> {
    Json(DOCUMENT.clone())
}

#[utoipa::path(
    post,
    path = "/v1/login",
    operation_id = "login",
    summary = "Exchange the token for a session cookie, so a browser page need not hold the token or put it in a URL.",
    security(()),
    request_body(content = LoginRequest),
    responses(
        (status = 204, description = "The token matches: `Set-Cookie` carries a new session (`HttpOnly; SameSite=Strict`), accepted by every guarded route until logout or a restart. Without a configured token: no cookie, none is needed.", headers(("Set-Cookie" = String, description = "`scatterscan_session=...; HttpOnly; SameSite=Strict; Path=/`"))),
        (status = 401, description = "Wrong token (code `unauthorized`).", body = ErrorBody, headers(("WWW-Authenticate" = String, description = "`Bearer`"))),
        BodyErrors
    )
)]
async fn post_login(State(st): State<AppState>, JsonBody(req): JsonBody<LoginRequest>) -> Response {
    match st.credentials.login(&req.token) {
        Ok(Some(cookie)) => {
            (StatusCode::NO_CONTENT, [(header::SET_COOKIE, cookie)]).into_response()
        }
        Ok(None) => StatusCode::NO_CONTENT.into_response(),
        Err(e) => challenge(e),
    }
}

#[utoipa::path(
    post,
    path = "/v1/logout",
    operation_id = "logout",
    summary = "End the request's browser session (if any) and clear its cookie.",
    security(()),
    responses((status = 204, description = "Logged out.", headers(("Set-Cookie" = String, description = "The session cookie, expired."))))
)]
async fn post_logout(State(st): State<AppState>, headers: HeaderMap) -> Response {
    let expired = st.credentials.logout(&headers);
    (StatusCode::NO_CONTENT, [(header::SET_COOKIE, expired)]).into_response()
}

#[utoipa::path(
    get,
    path = "/metrics",
    operation_id = "get_metrics",
    summary = "Prometheus text metrics.",
    responses(
        (status = 200, description = "Exposition format 0.0.4.", body = String, content_type = "text/plain"),
        GuardedErrors
    )
)]
async fn get_metrics(State(st): State<AppState>) -> impl IntoResponse {
    (
        [(
            header::CONTENT_TYPE,
            "text/plain; version=0.0.4; charset=utf-8",
        )],
        st.service.metrics().render(),
    )
}

#[utoipa::path(
    post,
    path = "/v1/references",
    operation_id = "start_reference",
    summary = "Capture a reference: the white plate under the 32 estimation patterns.",
    request_body(content = Option<ReferenceRequest>, description = "Empty or `{}` takes the configured values."),
    responses(
        (status = 202, description = "Capture started.", body = JobStatus, headers(("Location" = String, description = "The job: `GET` it for its status (`/v1/scans/{id}`)."))),
        (status = 409, description = "Another capture is running (code `busy`).", body = ErrorBody),
        BodyErrors,
        GuardedErrors
    )
)]
async fn post_reference(
    State(st): State<AppState>,
    JsonBody(req): JsonBody<ReferenceRequest>,
) -> Result<Response, ApiError> {
    accepted(st.service.start_reference(req)?)
}

#[utoipa::path(
    post,
    path = "/v1/scans",
    operation_id = "start_scan",
    summary = "Scan the material under the 128 patterns, separate, estimate.",
    request_body(content = Option<ScanRequest>, description = "Empty or `{}` takes the configured values and the latest compatible reference."),
    responses(
        (status = 202, description = "Capture started.", body = JobStatus, headers(("Location" = String, description = "The job: `GET` it for its status (`/v1/scans/{id}`)."))),
        (status = 404, description = "The named reference does not exist (code `not_found`).", body = ErrorBody),
        (status = 409, description = "Another capture is running (code `busy`), or no reference exists yet (code `no_reference`).", body = ErrorBody),
        BodyErrors,
        GuardedErrors
    )
)]
async fn post_scan(
    State(st): State<AppState>,
    JsonBody(req): JsonBody<ScanRequest>,
) -> Result<Response, ApiError> {
    accepted(st.service.start_scan(req).await?)
}

#[utoipa::path(
    get,
    path = "/v1/scans/{id}",
    operation_id = "get_job",
    summary = "A job's status.",
    params(("id" = Id, Path, description = "Job id (a capture's id is its session id).")),
    responses(
        (status = 200, description = "Status.", body = JobStatus),
        PathErrors,
        GuardedErrors
    )
)]
async fn get_scan(
    State(st): State<AppState>,
    PathId(id): PathId,
) -> Result<Json<JobStatus>, ApiError> {
    Ok(Json(st.service.job(&id).await?.snapshot()))
}

#[utoipa::path(
    get,
    path = "/v1/scans/{id}/events",
    operation_id = "follow_job",
    summary = "The job's progress as Server-Sent Events: status, then state/frame/retry/processed/estimation events, then end.",
    params(("id" = Id, Path, description = "Job id.")),
    responses(
        (status = 200, description = "Server-Sent Events; each event's data is one JSON object (docs/http-api.md).", body = sse::SseEvent, content_type = "text/event-stream"),
        PathErrors,
        GuardedErrors
    )
)]
async fn get_events(State(st): State<AppState>, PathId(id): PathId) -> Result<Response, ApiError> {
    let job = st.service.job(&id).await?;
    Ok(sse::events(job).into_response())
}

#[utoipa::path(
    post,
    path = "/v1/scans/{id}/cancel",
    operation_id = "cancel_job",
    summary = "Stop a job after the frame in progress; its session is marked cancelled.",
    params(("id" = Id, Path, description = "Job id.")),
    responses(
        (status = 202, description = "Cancel requested (or the job had already ended).", body = JobStatus, headers(("Location" = String, description = "The job: `GET` it for its status (`/v1/scans/{id}`)."))),
        PathErrors,
        GuardedErrors
    )
)]
async fn post_cancel(State(st): State<AppState>, PathId(id): PathId) -> Result<Response, ApiError> {
    accepted(st.service.cancel(&id).await?)
}

#[utoipa::path(
    post,
    path = "/v1/scans/{id}/resume",
    operation_id = "resume_scan",
    summary = "Continue an interrupted, failed or cancelled capture in the same session: only the missing frames are taken, with the settings it was started with.",
    params(("id" = Id, Path, description = "Job (session) id.")),
    request_body(content = Option<ResumeRequest>, description = "Empty or `{}` resumes as the scan was started."),
    responses(
        (status = 202, description = "Resumed; follow its events.", body = JobStatus, headers(("Location" = String, description = "The job: `GET` it for its status (`/v1/scans/{id}`)."))),
        (status = 409, description = "A capture runs (code `busy`), or the session cannot be resumed (code `not_resumable`: completed, built by hand, its reference is gone).", body = ErrorBody),
        PathErrors,
        BodyErrors,
        GuardedErrors
    )
)]
async fn post_resume(
    State(st): State<AppState>,
    PathId(id): PathId,
    JsonBody(req): JsonBody<ResumeRequest>,
) -> Result<Response, ApiError> {
    accepted(st.service.resume(&id, req).await?)
}

#[utoipa::path(
    get,
    path = "/v1/sessions",
    operation_id = "list_sessions",
    summary = "Every recorded session, newest first.",
    responses((status = 200, description = "List.", body = SessionList), GuardedErrors)
)]
async fn get_sessions(State(st): State<AppState>) -> Result<Json<serde_json::Value>, ApiError> {
    let list = st.service.list_sessions().await?;
    Ok(Json(serde_json::json!({ "sessions": list })))
}

#[utoipa::path(
    get,
    path = "/v1/sessions/{id}",
    operation_id = "get_session",
    summary = "A session's manifest summary and its files.",
    params(("id" = Id, Path, description = "Session id.")),
    responses(
        (status = 200, description = "Session.", body = Object),
        PathErrors,
        GuardedErrors
    )
)]
async fn get_session(
    State(st): State<AppState>,
    PathId(id): PathId,
) -> Result<Json<serde_json::Value>, ApiError> {
    let v = st.service.session(&id).await?;
    Ok(Json(v))
}

#[utoipa::path(
    get,
    path = "/v1/sessions/{id}/files/{name}",
    operation_id = "get_session_file",
    summary = "One file of a session (name relative to the session directory, e.g. results/estimate.json).",
    params(
        ("id" = Id, Path, description = "Session id."),
        ("name" = String, Path, description = "Relative path inside the session; '..', absolute and hidden paths are refused.")
    ),
    responses(
        (status = 200, description = "The file's bytes.", body = String, content_type = "application/octet-stream"),
        PathErrors,
        (status = 404, description = "No such session or file (code `not_found`).", body = ErrorBody),
        GuardedErrors
    )
)]
async fn get_session_file(
    State(st): State<AppState>,
    path: Result<Path<(String, String)>, PathRejection>,
) -> Result<Response, ApiError> {
    let Path((id, name)) =
        path.map_err(|e| ApiError::bad_request("invalid_path", e.body_text()))?;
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

#[utoipa::path(
    post,
    path = "/v1/sessions/{id}/estimate",
    operation_id = "start_estimate",
    summary = "Estimate again from a recorded material session with other settings.",
    params(("id" = Id, Path, description = "Material session id.")),
    request_body(content = Option<EstimateRequest>, description = "Empty or `{}` takes the configured estimator settings and the scan's reference."),
    responses(
        (status = 202, description = "Estimation started.", body = JobStatus, headers(("Location" = String, description = "The job: `GET` it for its status (`/v1/scans/{id}`)."))),
        (status = 409, description = "The session is not a finished material scan (code `not_finished`), or an estimate of it runs (code `busy`).", body = ErrorBody),
        PathErrors,
        BodyErrors,
        GuardedErrors
    )
)]
async fn post_estimate(
    State(st): State<AppState>,
    PathId(id): PathId,
    JsonBody(req): JsonBody<EstimateRequest>,
) -> Result<Response, ApiError> {
    accepted(st.service.start_estimate(&id, req).await?)
}
