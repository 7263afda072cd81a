//! The request fields' schemas for the HTTP contract (utoipa), built from
//! the constants the validation checks against (`config::MAX_*`,
//! [`super::MAX_LABEL_LEN`]), so the document's bounds and the service's
//! cannot drift apart.

use super::{MAX_LABEL_LEN, MAX_LIVE_EXPOSURE_S};
use crate::config::{
    MAX_BRACKET_LEN, MAX_EXPOSURE_S, MAX_GAUSSIANS, MAX_HELDOUT, MAX_OUTER_ITERATIONS, MAX_SETTLE_S,
};
use utoipa::openapi::schema::{ArrayBuilder, Object, ObjectBuilder, SchemaType, Type};
use utoipa::openapi::{RefOr, Schema};

/// Job and session ids, as the session store's name rules accept them.
pub const ID_PATTERN: &str = "^[A-Za-z0-9_][A-Za-z0-9._-]{0,127}$";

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

pub fn live_exposure_s() -> Object {
    ObjectBuilder::new()
        .schema_type(or_null(Type::Number))
        .description(Some("Exposure of the live frame, seconds."))
        .exclusive_minimum(Some(0.0))
        .maximum(Some(MAX_LIVE_EXPOSURE_S))
        .build()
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

pub fn bracket() -> Object {
    ObjectBuilder::new()
        .schema_type(or_null(Type::String))
        .description(Some(
            "How the capture chooses its exposures: `fixed` (every pattern at the bracket) \
             or `adaptive` (each pattern metered, then given the least exposure that reaches \
             the noise target). Default `capture.bracket`.",
        ))
        .enum_values(Some([
            serde_json::json!("fixed"),
            serde_json::json!("adaptive"),
            serde_json::Value::Null,
        ]))
        .build()
}
