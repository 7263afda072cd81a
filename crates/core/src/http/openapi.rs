//! The OpenAPI 3.1 description of the API, served at `GET /openapi.json`,
//! generated from the handlers' `#[utoipa::path]` attributes and the
//! request and response types' `ToSchema` derives. The bounds of request
//! fields are stated beside the requests (`engine::request::schema`), built
//! from the constants the validation checks against, so the two cannot
//! drift.

use super::auth::SESSION_COOKIE;
use super::error::{ErrorBody, ErrorDetail};
use crate::engine::request::schema::ID_PATTERN;
use std::collections::BTreeMap;
use utoipa::openapi::header::HeaderBuilder;
use utoipa::openapi::path::Operation;
use utoipa::openapi::response::{Response, ResponseBuilder};
use utoipa::openapi::schema::{ObjectBuilder, Type};
use utoipa::openapi::security::{ApiKey, ApiKeyValue, Http, HttpAuthScheme, SecurityScheme};
use utoipa::openapi::{ContentBuilder, Ref, RefOr, Schema};
use utoipa::{IntoResponses, Modify, OpenApi, PartialSchema, ToSchema};

/// The document's frame: what no handler says. Operations come from
/// `http::document`, which registers the handlers with their routes.
#[derive(OpenApi)]
#[openapi(
    info(
        title = "scatterscan",
        description = "Capture service for heterogeneous subsurface scattering. See docs/http-api.md."
    ),
    paths(super::get_session_file),
    // `Id` names path parameters, whose schemas no route registers.
    components(schemas(ErrorBody, ErrorDetail, Id)),
    // A token is needed only where the service is configured with one;
    // a browser presents the session cookie `POST /v1/login` hands out.
    security((), ("bearer" = []), ("session" = [])),
    modifiers(&SecuritySchemes)
)]
pub struct ApiDoc;

struct SecuritySchemes;

impl Modify for SecuritySchemes {
    fn modify(&self, openapi: &mut utoipa::openapi::OpenApi) {
        let components = openapi.components.get_or_insert_with(Default::default);
        components.add_security_scheme(
            "bearer",
            SecurityScheme::Http(Http::new(HttpAuthScheme::Bearer)),
        );
        components.add_security_scheme(
            "session",
            SecurityScheme::ApiKey(ApiKey::Cookie(ApiKeyValue::new(SESSION_COOKIE))),
        );
    }
}

/// A request body may be left out (it reads as `{}`), but `null` is no
/// body: utoipa states an optional body (`Option<T>`) as "`T` or `null`",
/// so this keeps its `T` alone, still not required.
pub fn bodies_may_be_absent(doc: &mut utoipa::openapi::OpenApi) {
    for (_, op) in operations(doc) {
        let Some(body) = op.request_body.as_mut() else {
            continue;
        };
        for content in body.content.values_mut() {
            if let Some(RefOr::T(Schema::OneOf(one_of))) = &content.schema {
                let refs: Vec<&RefOr<Schema>> = one_of
                    .items
                    .iter()
                    .filter(|s| matches!(s, RefOr::Ref(_)))
                    .collect();
                if let [only] = refs[..] {
                    content.schema = Some(only.clone());
                }
            }
        }
    }
}

/// Every operation of the document, with whether its method may change
/// state (all but `GET`).
fn operations(doc: &mut utoipa::openapi::OpenApi) -> impl Iterator<Item = (bool, &mut Operation)> {
    doc.paths.paths.values_mut().flat_map(|item| {
        [
            (false, &mut item.get),
            (true, &mut item.put),
            (true, &mut item.post),
            (true, &mut item.delete),
            (true, &mut item.patch),
        ]
        .into_iter()
        .filter_map(|(changes_state, op)| Some((changes_state, op.as_mut()?)))
    })
}

/// What `http::guard` refuses before any route runs, stated once for
/// every operation: a foreign `Host` or origin on any, a missing or
/// non-JSON content type on those that may change state.
pub fn browser_refusals(doc: &mut utoipa::openapi::OpenApi) {
    let any = responses(&[
        (
            403,
            "Sent from a page of another origin or site (`Origin`, `Sec-Fetch-Site`; code \
             `cross_site`).",
        ),
        (
            421,
            "The `Host` is not one the daemon answers for: its listening address, or \
             `server.allowed_hosts` (code `unknown_host`).",
        ),
    ]);
    let changing = responses(&[(
        415,
        "No `Content-Type: application/json`, also required with an empty body (code \
         `unsupported_media_type`).",
    )]);
    for (changes_state, op) in operations(doc) {
        let declared = &mut op.responses.responses;
        let refusals = any
            .iter()
            .chain(changes_state.then_some(&changing).into_iter().flatten());
        for (status, response) in refusals {
            declared
                .entry(status.clone())
                .or_insert_with(|| response.clone());
        }
    }
}

/// A job or session id in a path.
pub struct Id;

impl PartialSchema for Id {
    fn schema() -> RefOr<Schema> {
        ObjectBuilder::new()
            .schema_type(Type::String)
            .pattern(Some(ID_PATTERN))
            .into()
    }
}

impl ToSchema for Id {}

/// One entry of `GET /v1/sessions` (built as JSON by the service). Every
/// key is always there, `null` where it has no value.
#[derive(ToSchema)]
pub struct SessionEntry {
    pub id: String,
    /// `reference` or `material`.
    pub kind: String,
    /// The manifest's status: `{"state": ...}` and what the state carries.
    #[schema(value_type = Object)]
    pub status: serde_json::Value,
    pub created: String,
    /// `null` while it runs.
    #[schema(required = true)]
    pub finished: Option<String>,
    #[schema(required = true)]
    pub reference: Option<String>,
    #[schema(required = true)]
    pub label: Option<String>,
    /// `null` where the journal cannot be read.
    #[schema(required = true)]
    pub frames_recorded: Option<usize>,
    #[schema(required = true)]
    pub frames_planned: Option<usize>,
}

/// The body of `GET /v1/sessions`, newest first.
#[derive(ToSchema)]
pub struct SessionList {
    pub sessions: Vec<SessionEntry>,
}

fn error_response(description: &str) -> RefOr<Response> {
    ResponseBuilder::new()
        .description(description)
        .content(
            "application/json",
            ContentBuilder::new()
                .schema(Some(Ref::from_schema_name(ErrorBody::name())))
                .build(),
        )
        .into()
}

fn responses(list: &[(u16, &str)]) -> BTreeMap<String, RefOr<Response>> {
    list.iter()
        .map(|&(status, description)| (status.to_string(), error_response(description)))
        .collect()
}

/// What any route behind the bearer token can answer besides its own.
pub struct GuardedErrors;

impl IntoResponses for GuardedErrors {
    fn responses() -> BTreeMap<String, RefOr<Response>> {
        let mut r = responses(&[(
            500,
            "A fault of the service (code `internal`); never the client's input.",
        )]);
        r.insert(
            "401".into(),
            ResponseBuilder::new()
                .description(
                    "A bearer token is configured and the request lacks it or has another \
                     (code `unauthorized`).",
                )
                .header(
                    "WWW-Authenticate",
                    HeaderBuilder::new()
                        .schema(String::schema())
                        .description(Some("`Bearer`"))
                        .build(),
                )
                .content(
                    "application/json",
                    ContentBuilder::new()
                        .schema(Some(Ref::from_schema_name(ErrorBody::name())))
                        .build(),
                )
                .into(),
        );
        r
    }
}

/// The 400 of a route with a path parameter or a body: both are checked
/// before the handler runs, so either may be what is wrong.
const MALFORMED: &str =
    "The path or the body is malformed (code `invalid_path`, `invalid_json` or \
                         `unreadable_body`).";

/// What a route with an `{id}` in its path can answer besides its own.
pub struct PathErrors;

impl IntoResponses for PathErrors {
    fn responses() -> BTreeMap<String, RefOr<Response>> {
        responses(&[
            (400, MALFORMED),
            (404, "No such job or session (code `not_found`)."),
        ])
    }
}

/// What a route reading a JSON body can answer besides its own.
pub struct BodyErrors;

impl IntoResponses for BodyErrors {
    fn responses() -> BTreeMap<String, RefOr<Response>> {
        responses(&[
            (400, MALFORMED),
            (
                413,
                "Body larger than `server.max_body_bytes` (code `body_too_large`).",
            ),
            (
                422,
                "A field has the wrong type or is out of range, the message names it (code \
                 `invalid_field`), the reference does not fit (code \
                 `incompatible_reference`), or the estimate asked for would need more \
                 memory than `estimator.memory_limit_mib` allows (code `estimate_too_large`).",
            ),
        ])
    }
}
