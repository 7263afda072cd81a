//! The OpenAPI 3.1 description of the API, served at `GET /openapi.json`,
//! generated from the handlers' `#[utoipa::path]` attributes and the
//! request and response types' `ToSchema` derives. The bounds it states are
//! built here from the constants the request validation checks against
//! (`config::MAX_*`, `request::MAX_LABEL_LEN`), so the two cannot drift.

use super::error::{ErrorBody, ErrorDetail};
use crate::config::{
    MAX_BRACKET_LEN, MAX_EXPOSURE_S, MAX_GAUSSIANS, MAX_HELDOUT, MAX_OUTER_ITERATIONS, MAX_SETTLE_S,
};
use crate::engine::request::MAX_LABEL_LEN;
use std::collections::BTreeMap;
use utoipa::openapi::header::HeaderBuilder;
use utoipa::openapi::response::{Response, ResponseBuilder};
use utoipa::openapi::schema::{ArrayBuilder, Object, ObjectBuilder, SchemaType, Type};
use utoipa::openapi::security::{Http, HttpAuthScheme, SecurityScheme};
use utoipa::openapi::{ContentBuilder, Ref, RefOr, Schema};
use utoipa::{IntoResponses, Modify, OpenApi, PartialSchema, ToSchema};

/// Job and session ids, as `extract::check_id` accepts them.
pub const ID_PATTERN: &str = "^[A-Za-z0-9_][A-Za-z0-9._-]{0,127}$";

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
    // A token is needed only where the service is configured with one.
    security((), ("bearer" = [])),
    modifiers(&BearerScheme)
)]
pub struct ApiDoc;

struct BearerScheme;

impl Modify for BearerScheme {
    fn modify(&self, openapi: &mut utoipa::openapi::OpenApi) {
        openapi
            .components
            .get_or_insert_with(Default::default)
            .add_security_scheme(
                "bearer",
                SecurityScheme::Http(Http::new(HttpAuthScheme::Bearer)),
            );
    }
}

/// A request body may be left out (it reads as `{}`), but `null` is no
/// body: utoipa states an optional body (`Option<T>`) as "`T` or `null`",
/// so this keeps its `T` alone, still not required.
pub fn bodies_may_be_absent(doc: &mut utoipa::openapi::OpenApi) {
    for item in doc.paths.paths.values_mut() {
        for op in [
            &mut item.get,
            &mut item.put,
            &mut item.post,
            &mut item.delete,
            &mut item.patch,
        ]
        .into_iter()
        .flatten()
        {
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
}

/// Every request field may be left out, and `null` reads as leaving it out
/// (serde's `Option`): the schemas say so, so clients and fuzzers know.
fn or_null(t: Type) -> SchemaType {
    SchemaType::from_iter([t, Type::Null])
}

pub fn exposures_s() -> impl Into<RefOr<Schema>> {
    ArrayBuilder::new()
        .schema_type(or_null(Type::Array))
        .description(Some("Exposure bracket in seconds, strictly increasing."))
        .min_items(Some(1))
        .max_items(Some(MAX_BRACKET_LEN))
        .items(
            ObjectBuilder::new()
                .schema_type(Type::Number)
                .exclusive_minimum(Some(0.0))
                .maximum(Some(MAX_EXPOSURE_S)),
        )
}

pub fn settle_s() -> Object {
    ObjectBuilder::new()
        .schema_type(or_null(Type::Number))
        .description(Some("Wait after each pattern change, seconds."))
        .minimum(Some(0.0))
        .maximum(Some(MAX_SETTLE_S))
        .build()
}

pub fn label() -> Object {
    ObjectBuilder::new()
        .schema_type(or_null(Type::String))
        .description(Some(
            "Free text kept in the session (bytes; no control characters).",
        ))
        .max_length(Some(MAX_LABEL_LEN))
        .build()
}

pub fn reference() -> Object {
    ObjectBuilder::new()
        .schema_type(or_null(Type::String))
        .description(Some("Reference session id."))
        .pattern(Some(ID_PATTERN))
        .build()
}

fn count(description: &str, min: usize, max: usize) -> Object {
    ObjectBuilder::new()
        .schema_type(or_null(Type::Integer))
        .description(Some(description))
        .minimum(Some(min))
        .maximum(Some(max))
        .build()
}

pub fn gaussians() -> Object {
    count("Gaussians per profile (NG).", 1, MAX_GAUSSIANS)
}

pub fn heldout() -> Object {
    count(
        "Patterns held out to report a prediction error.",
        0,
        MAX_HELDOUT,
    )
}

pub fn max_outer_iterations() -> Object {
    count(
        "Cap on outer iterations (each: weight steps, then a width step).",
        1,
        MAX_OUTER_ITERATIONS,
    )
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

/// What a route with an `{id}` in its path can answer besides its own.
pub struct PathErrors;

impl IntoResponses for PathErrors {
    fn responses() -> BTreeMap<String, RefOr<Response>> {
        responses(&[
            (
                400,
                "The path or the body is malformed (code `invalid_path`, `invalid_json` or \
                 `unreadable_body`).",
            ),
            (404, "No such job or session (code `not_found`)."),
        ])
    }
}

/// What a route reading a JSON body can answer besides its own.
pub struct BodyErrors;

impl IntoResponses for BodyErrors {
    fn responses() -> BTreeMap<String, RefOr<Response>> {
        responses(&[
            (
                400,
                "The path or the body is malformed (code `invalid_path`, `invalid_json` or \
                 `unreadable_body`).",
            ),
            (
                413,
                "Body larger than `server.max_body_bytes` (code `body_too_large`).",
            ),
            (
                415,
                "Body is not `application/json` (code `unsupported_media_type`).",
            ),
            (
                422,
                "A field has the wrong type or is out of range, the message names it (code \
                 `invalid_field`), or the reference does not fit (code \
                 `incompatible_reference`).",
            ),
        ])
    }
}
