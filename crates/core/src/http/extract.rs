//! Request extractors that turn every malformed input into an [`ApiError`]
//! (axum's own rejections are plain text).

use super::error::ApiError;
use axum::body::Bytes;
use axum::extract::{FromRequest, FromRequestParts, Request};
use axum::http::request::Parts;
use axum::http::StatusCode;
use serde::de::DeserializeOwned;

/// A JSON body. An empty body reads as `{}` (so `curl -X POST -H
/// 'Content-Type: application/json'` works). Its content type was checked
/// before the route ran (`guard::require_json`, on every route).
pub struct JsonBody<T>(pub T);

impl<S, T> FromRequest<S> for JsonBody<T>
where
    S: Send + Sync,
    T: DeserializeOwned,
{
    type Rejection = ApiError;

    async fn from_request(req: Request, state: &S) -> Result<Self, Self::Rejection> {
        let bytes = Bytes::from_request(req, state).await.map_err(|e| {
            let status = e.status();
            if status == StatusCode::PAYLOAD_TOO_LARGE {
                ApiError::new(
                    status,
                    "body_too_large",
                    format!("request body too large: {}", e.body_text()),
                )
            } else {
                ApiError::bad_request(
                    "unreadable_body",
                    format!("cannot read the request body: {}", e.body_text()),
                )
            }
        })?;
        let text: &[u8] = if bytes.iter().all(|b| b.is_ascii_whitespace()) {
            b"{}"
        } else {
            &bytes
        };
        parse_json(text).map(JsonBody)
    }
}

/// Syntax errors are 400 `invalid_json`; well-formed JSON of the wrong shape
/// (unknown field, wrong type) is 422 `invalid_field`.
pub fn parse_json<T: DeserializeOwned>(text: &[u8]) -> Result<T, ApiError> {
    // Syntax first, so a truncated document is reported as such even when
    // its first value already has the wrong type.
    let value: serde_json::Value = serde_json::from_slice(text).map_err(|e| {
        ApiError::bad_request(
            "invalid_json",
            format!("request body is not valid JSON: {e}"),
        )
    })?;
    // serde reads a struct from an array too (fields by position): only an
    // object is a request body.
    if !value.is_object() {
        return Err(ApiError::invalid_field(format!(
            "request body must be a JSON object, not {}",
            json_kind(&value)
        )));
    }
    serde_json::from_value(value).map_err(|e| ApiError::invalid_field(format!("request body: {e}")))
}

fn json_kind(v: &serde_json::Value) -> &'static str {
    match v {
        serde_json::Value::Null => "null",
        serde_json::Value::Bool(_) => "a boolean",
        serde_json::Value::Number(_) => "a number",
        serde_json::Value::String(_) => "a string",
        serde_json::Value::Array(_) => "an array",
        serde_json::Value::Object(_) => "an object",
    }
}

/// An id in the path: letters, digits, `-`, `_`, `.`, at most 128 of them,
/// not starting with `.` (so it can never name a parent or hidden path) or
/// `-` (so it never reads as an option); `engine::request::schema::ID_PATTERN` says the same.
pub struct PathId(pub String);

pub fn check_id(what: &str, id: &str) -> Result<(), ApiError> {
    let ok = !id.is_empty()
        && id.len() <= 128
        && !id.starts_with('.')
        && !id.starts_with('-')
        && id
            .bytes()
            .all(|b| b.is_ascii_alphanumeric() || matches!(b, b'-' | b'_' | b'.'));
    if ok {
        Ok(())
    } else {
        Err(ApiError::not_found(format!(
            "no {what} with id {id:?} (ids are letters, digits, '-', '_' and '.')"
        )))
    }
}

impl<S: Send + Sync> FromRequestParts<S> for PathId {
    type Rejection = ApiError;

    async fn from_request_parts(parts: &mut Parts, state: &S) -> Result<Self, Self::Rejection> {
        let axum::extract::Path(id) =
            axum::extract::Path::<String>::from_request_parts(parts, state)
                .await
                .map_err(|e| ApiError::bad_request("invalid_path", e.body_text()))?;
        check_id("job or session", &id)?;
        Ok(PathId(id))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[derive(serde::Deserialize, Debug)]
    #[serde(deny_unknown_fields)]
    #[allow(dead_code)]
    struct Body {
        x: Option<f64>,
    }

    #[test]
    fn syntax_errors_are_400_and_shape_errors_422() {
        assert_eq!(
            parse_json::<Body>(b"{").unwrap_err().status,
            StatusCode::BAD_REQUEST
        );
        assert_eq!(
            parse_json::<Body>(b"{\"x\": \"a\"}").unwrap_err().status,
            StatusCode::UNPROCESSABLE_ENTITY
        );
        let e = parse_json::<Body>(b"{\"y\": 1}").unwrap_err();
        assert_eq!(e.status, StatusCode::UNPROCESSABLE_ENTITY);
        assert!(e.message.contains("unknown field `y`"), "{}", e.message);
        assert!(parse_json::<Body>(b"{}").is_ok());
        for not_object in ["[null, null]", "null", "3", "\"x\"", "true"] {
            let e = parse_json::<Body>(not_object.as_bytes()).unwrap_err();
            assert_eq!(e.status, StatusCode::UNPROCESSABLE_ENTITY, "{not_object}");
            assert!(e.message.contains("must be a JSON object"), "{}", e.message);
        }
    }

    #[test]
    fn ids_that_could_escape_a_directory_are_refused() {
        for bad in [
            "..",
            ".hidden",
            "-x",
            "a/b",
            "a\\b",
            "",
            "a b",
            &"x".repeat(129),
        ] {
            assert!(check_id("session", bad).is_err(), "{bad:?}");
        }
        for good in ["20260101T120000Z-ref-1", "scan_2.estimate-1"] {
            assert!(check_id("session", good).is_ok(), "{good:?}");
        }
    }
}
