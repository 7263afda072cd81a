//! The OpenAPI 3.0 description of the API, served at `GET /openapi.json`.
//! Written by hand next to the handlers so the limits it states are the
//! limits the service checks (tests post the documented extremes).

use crate::config::{MAX_BRACKET_LEN, MAX_EXPOSURE_S, MAX_GAUSSIANS, MAX_SETTLE_S};
use crate::engine::request::MAX_LABEL_LEN;
use serde_json::{json, Value};

fn error_response(description: &str) -> Value {
    json!({
        "description": description,
        "content": {"application/json": {"schema": {"$ref": "#/components/schemas/Error"}}}
    })
}

fn job_response(description: &str) -> Value {
    json!({
        "description": description,
        "content": {"application/json": {"schema": {"$ref": "#/components/schemas/JobStatus"}}}
    })
}

/// Job and session ids, as `extract::check_id` accepts them.
pub const ID_PATTERN: &str = "^[A-Za-z0-9_][A-Za-z0-9._-]{0,127}$";

fn id_param(name: &str, what: &str) -> Value {
    json!({
        "name": name, "in": "path", "required": true,
        "description": what,
        "schema": {"type": "string", "pattern": ID_PATTERN}
    })
}

fn body(schema: &str) -> Value {
    json!({
        "required": false,
        "content": {"application/json": {"schema": {"$ref": format!("#/components/schemas/{schema}")}}}
    })
}

pub fn document() -> Value {
    let exposures = json!({
        "type": "array", "minItems": 1, "maxItems": MAX_BRACKET_LEN,
        "description": "Exposure bracket in seconds, strictly increasing.",
        "items": {"type": "number", "exclusiveMinimum": true, "minimum": 0, "maximum": MAX_EXPOSURE_S}
    });
    let settle = json!({"type": "number", "minimum": 0, "maximum": MAX_SETTLE_S,
        "description": "Wait after each pattern change, seconds."});
    let label = json!({"type": "string", "maxLength": MAX_LABEL_LEN, "description": "Free text kept in the session."});
    let estimator_props = json!({
        "input": {"type": "string", "enum": ["total", "separated"], "description": "Material images fitted: total (the products as captured, with a surface reflectance; default) or separated (the paper's global images)."},
        "gaussians": {"type": "integer", "minimum": 1, "maximum": MAX_GAUSSIANS, "description": "Gaussians per profile (NG)."},
        "heldout": {"type": "integer", "minimum": 0, "maximum": 16, "description": "Patterns held out to report a prediction error."},
        "max_outer_iterations": {"type": "integer", "minimum": 1, "maximum": 10000},
        "target_rel_residual": {"type": "number", "minimum": 0, "exclusiveMaximum": true, "maximum": 1}
    });
    let mut estimate_props = estimator_props.clone();
    estimate_props["reference"] = json!({"type": "string", "pattern": ID_PATTERN, "description": "Reference session; default: the one the scan used."});

    let auth_responses = json!({
        "401": error_response("A bearer token is configured and the request lacks it.")
    });
    let std_errors = |extra: Value| {
        let mut r = json!({
            "400": error_response("Malformed JSON or path."),
            "401": auth_responses["401"].clone(),
            "413": error_response("Body larger than server.max_body_bytes."),
            "415": error_response("Body is not application/json."),
            "422": error_response("A field has the wrong type or is out of range (the message names it)."),
        });
        if let (Some(r), Some(extra)) = (r.as_object_mut(), extra.as_object()) {
            for (k, v) in extra {
                r.insert(k.clone(), v.clone());
            }
        }
        r
    };

    let mut doc = json!({
        "openapi": "3.0.3",
        "info": {
            "title": "scatterscan",
            "version": env!("CARGO_PKG_VERSION"),
            "description": "Capture service for heterogeneous subsurface scattering. See docs/http-api.md."
        },
        "components": {
            "securitySchemes": {"bearer": {"type": "http", "scheme": "bearer"}},
            "schemas": {
                "Error": {
                    "type": "object", "required": ["error"],
                    "properties": {"error": {"type": "object", "required": ["code", "message"],
                        "properties": {"code": {"type": "string"}, "message": {"type": "string"}}}}
                },
                "ReferenceRequest": {
                    "type": "object", "additionalProperties": false,
                    "properties": {
                        "exposures_s": exposures,
                        "settle_s": settle,
                        "plate_albedo": {"type": "number", "exclusiveMinimum": true, "minimum": 0, "maximum": 1},
                        "label": label
                    }
                },
                "EstimatorSettings": {
                    "type": "object", "additionalProperties": false, "properties": estimator_props
                },
                "ScanRequest": {
                    "type": "object", "additionalProperties": false,
                    "properties": {
                        "reference": {"type": "string", "pattern": ID_PATTERN, "description": "Reference session; default: latest compatible."},
                        "exposures_s": exposures,
                        "settle_s": settle,
                        "estimate": {"type": "boolean", "description": "Run the estimator after capture (default true)."},
                        "estimator": {"$ref": "#/components/schemas/EstimatorSettings"},
                        "label": label
                    }
                },
                "EstimateRequest": {
                    "type": "object", "additionalProperties": false, "properties": estimate_props
                },
                "ResumeRequest": {
                    "type": "object", "additionalProperties": false,
                    "properties": {
                        "estimate": {"type": "boolean", "description": "Run the estimator once a resumed material scan completes (default: as the scan was started)."}
                    }
                },
                "Progress": {
                    "type": "object",
                    "properties": {
                        "frames_done": {"type": "integer"}, "frames_total": {"type": "integer"},
                        "patterns_done": {"type": "integer"}, "patterns_total": {"type": "integer"},
                        "current_pattern": {"type": "string", "nullable": true},
                        "current_exposure_s": {"type": "number", "nullable": true},
                        "frames_retried": {"type": "integer"},
                        "eta_s": {"type": "number", "nullable": true}
                    }
                },
                "JobStatus": {
                    "type": "object",
                    "required": ["id", "kind", "state", "session", "created_at", "progress"],
                    "properties": {
                        "id": {"type": "string"},
                        "kind": {"type": "string", "enum": ["reference", "material", "estimate"]},
                        "state": {"type": "string", "enum": ["queued", "capturing", "processing", "estimating", "completed", "failed", "cancelled", "interrupted"]},
                        "session": {"type": "string"},
                        "reference": {"type": "string", "nullable": true},
                        "created_at": {"type": "string", "format": "date-time"},
                        "finished_at": {"type": "string", "format": "date-time", "nullable": true},
                        "progress": {"$ref": "#/components/schemas/Progress"},
                        "error": {"type": "string", "nullable": true},
                        "result": {"type": "object", "nullable": true}
                    }
                }
            }
        },
        "security": [{}, {"bearer": []}],
        "paths": {
            "/healthz": {"get": {
                "summary": "Liveness and what the service runs on.",
                "security": [],
                "responses": {"200": {"description": "Healthy.", "content": {"application/json": {"schema": {"type": "object"}}}}}
            }},
            "/openapi.json": {"get": {
                "summary": "This document.", "security": [],
                "responses": {"200": {"description": "OpenAPI 3.0 document.", "content": {"application/json": {"schema": {"type": "object"}}}}}
            }},
            "/metrics": {"get": {
                "summary": "Prometheus text metrics.",
                "responses": {
                    "200": {"description": "Exposition format 0.0.4.", "content": {"text/plain": {"schema": {"type": "string"}}}},
                    "401": auth_responses["401"].clone()
                }
            }},
            "/v1/references": {"post": {
                "summary": "Capture a reference: the white plate under the 32 estimation patterns.",
                "requestBody": body("ReferenceRequest"),
                "responses": std_errors(json!({
                    "202": job_response("Capture started."),
                    "409": error_response("Another capture is running (the message names it).")
                }))
            }},
            "/v1/scans": {"post": {
                "summary": "Scan the material under the 128 patterns, separate, estimate.",
                "requestBody": body("ScanRequest"),
                "responses": std_errors(json!({
                    "202": job_response("Capture started."),
                    "404": error_response("The named reference does not exist."),
                    "409": error_response("Another capture is running, or no reference exists yet."),
                    "422": error_response("Out-of-range field, or the reference is incompatible (other ROI, rig or bracket).")
                }))
            }},
            "/v1/scans/{id}": {"get": {
                "summary": "A job's status.",
                "parameters": [id_param("id", "Job id (a capture's id is its session id).")],
                "responses": {"200": job_response("Status."), "400": error_response("Malformed id."), "401": auth_responses["401"].clone(), "404": error_response("No such job.")}
            }},
            "/v1/scans/{id}/events": {"get": {
                "summary": "The job's progress as Server-Sent Events: status, then state/frame/retry/processed events, then end.",
                "parameters": [id_param("id", "Job id.")],
                "responses": {
                    "200": {"description": "Server-Sent Events; each event's data is one JSON object (docs/http-api.md).",
                        "content": {"text/event-stream": {"schema": {"type": "object", "required": ["event", "data"],
                            "properties": {"event": {"type": "string", "enum": ["status", "state", "frame", "retry", "processed", "end"]},
                                "data": {"type": "string"}}}}}},
                    "400": error_response("Malformed id."), "401": auth_responses["401"].clone(), "404": error_response("No such job.")
                }
            }},
            "/v1/scans/{id}/cancel": {"post": {
                "summary": "Stop a job after the frame in progress; its session is marked cancelled.",
                "parameters": [id_param("id", "Job id.")],
                "responses": {
                    "202": job_response("Cancel requested (or the job had already ended)."),
                    "400": error_response("Malformed id."), "401": auth_responses["401"].clone(), "404": error_response("No such job.")
                }
            }},
            "/v1/scans/{id}/resume": {"post": {
                "summary": "Continue an interrupted, failed or cancelled capture in the same session: only the missing frames are taken, with the settings it was started with.",
                "parameters": [id_param("id", "Job (session) id.")],
                "requestBody": body("ResumeRequest"),
                "responses": std_errors(json!({
                    "202": job_response("Resumed; follow its events."),
                    "404": error_response("No such session."),
                    "409": error_response("A capture runs, or the session cannot be resumed (completed, built by hand, its reference is gone)."),
                    "422": error_response("The rig or the reference no longer fits the session.")
                }))
            }},
            "/v1/sessions": {"get": {
                "summary": "Every recorded session, newest first.",
                "responses": {"200": {"description": "List.", "content": {"application/json": {"schema": {"type": "object",
                    "properties": {"sessions": {"type": "array", "items": {"type": "object",
                        "required": ["id", "kind", "status", "created", "finished", "reference", "label", "frames_recorded", "frames_planned"]}}}}}}},
                    "401": auth_responses["401"].clone()}
            }},
            "/v1/sessions/{id}": {"get": {
                "summary": "A session's manifest summary and its files.",
                "parameters": [id_param("id", "Session id.")],
                "responses": {"200": {"description": "Session.", "content": {"application/json": {"schema": {"type": "object"}}}},
                    "400": error_response("Malformed id."), "401": auth_responses["401"].clone(), "404": error_response("No such session.")}
            }},
            "/v1/sessions/{id}/files/{name}": {"get": {
                "summary": "One file of a session (name relative to the session directory, e.g. results/estimate.json).",
                "parameters": [id_param("id", "Session id."),
                    {"name": "name", "in": "path", "required": true, "schema": {"type": "string"},
                     "description": "Relative path inside the session; '..', absolute and hidden paths are refused."}],
                "responses": {"200": {"description": "The file's bytes.", "content": {"application/octet-stream": {"schema": {"type": "string", "format": "binary"}}}},
                    "400": error_response("Malformed path."), "401": auth_responses["401"].clone(), "404": error_response("No such session or file.")}
            }},
            "/v1/sessions/{id}/estimate": {"post": {
                "summary": "Estimate again from a recorded material session with other settings.",
                "parameters": [id_param("id", "Material session id.")],
                "requestBody": body("EstimateRequest"),
                "responses": std_errors(json!({
                    "202": job_response("Estimation started."),
                    "404": error_response("No such session or reference."),
                    "409": error_response("The session is not a finished material scan, or an estimate of it runs.")
                }))
            }}
        }
    });
    optional_fields_accept_null(&mut doc);
    doc
}

/// Every request field is optional, and `null` reads as leaving it out
/// (serde's `Option`): say so, so clients and fuzzers know `null` is valid.
fn optional_fields_accept_null(doc: &mut Value) {
    for name in [
        "ReferenceRequest",
        "ScanRequest",
        "EstimateRequest",
        "ResumeRequest",
        "EstimatorSettings",
    ] {
        let props = &mut doc["components"]["schemas"][name]["properties"];
        if let Some(props) = props.as_object_mut() {
            for prop in props.values_mut() {
                if prop.get("$ref").is_none() {
                    prop["nullable"] = json!(true);
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_operation_documents_its_responses_and_refs_resolve() {
        let doc = document();
        let paths = doc["paths"].as_object().unwrap();
        assert_eq!(paths.len(), 13);
        let text = doc.to_string();
        for r in text.split("\"$ref\":\"#/components/schemas/").skip(1) {
            let name = r.split('"').next().unwrap();
            assert!(
                doc["components"]["schemas"][name].is_object(),
                "dangling $ref {name}"
            );
        }
        for (path, item) in paths {
            for (method, op) in item.as_object().unwrap() {
                assert!(
                    op["responses"].as_object().is_some_and(|r| !r.is_empty()),
                    "{method} {path}"
                );
            }
        }
    }
}
