//! The HTTP contract `/openapi.json` states, held against the service that
//! serves it and against `docs/http-api.md`: the operations and their ids,
//! the bounds of every request field (each probed at and just past the
//! bound, so a bound the document states and the service does not enforce,
//! or the other way round, fails), the `Location` of every 202, and one
//! error shape for every refusal, axum's own rejections included.

use crate::service_support::{self, Server, QUICK_RIG};
use serde_json::{json, Value};

/// `(operation id, METHOD, path)` as the operation table of
/// `docs/http-api.md` lists them.
fn documented_operations() -> Vec<(String, String, String)> {
    let doc = include_str!("../../docs/http-api.md");
    let section = &doc[doc.find("## Operations").expect("an Operations section")..];
    let table = &section[..section[3..].find("\n## ").map_or(section.len(), |i| i + 3)];
    let mut ops: Vec<(String, String, String)> = table
        .lines()
        .filter(|l| l.starts_with("| `"))
        .map(|l| {
            let cells: Vec<&str> = l
                .trim_matches('|')
                .split('|')
                .map(|c| c.trim().trim_matches('`'))
                .collect();
            assert!(cells.len() >= 3, "operation row {l:?}");
            (cells[0].into(), cells[1].into(), cells[2].into())
        })
        .collect();
    ops.sort();
    ops
}

/// Every operation of the document: `(operation id, METHOD, path, operation)`.
fn operations(doc: &Value) -> Vec<(String, String, String, Value)> {
    let mut ops = Vec::new();
    for (path, item) in doc["paths"].as_object().expect("paths") {
        for (method, op) in item.as_object().expect("path item") {
            let id = op["operationId"]
                .as_str()
                .unwrap_or_else(|| panic!("{method} {path} has no operationId"));
            ops.push((
                id.to_string(),
                method.to_uppercase(),
                path.clone(),
                op.clone(),
            ));
        }
    }
    ops.sort_by(|a, b| a.0.cmp(&b.0));
    ops
}

/// Follows a `$ref` to `#/components/schemas/...`, also as the one
/// alternative of a `oneOf` (how a field with a default refers).
fn resolve<'a>(doc: &'a Value, schema: &'a Value) -> &'a Value {
    if let Some([only]) = schema["oneOf"].as_array().map(Vec::as_slice) {
        return resolve(doc, only);
    }
    match schema["$ref"].as_str() {
        Some(r) => {
            let name = r
                .strip_prefix("#/components/schemas/")
                .unwrap_or_else(|| panic!("unexpected $ref {r}"));
            &doc["components"]["schemas"][name]
        }
        None => schema,
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn every_operation_is_served_has_the_documented_id_and_declares_its_errors() {
    let _running = crate::beside_others();
    let server = Server::start(QUICK_RIG);
    let (s, doc) = server.get("/openapi.json").await;
    assert_eq!(s, 200, "{doc}");
    let ops = operations(&doc);

    let mut listed: Vec<(String, String, String)> = ops
        .iter()
        .map(|(id, m, p, _)| (id.clone(), m.clone(), p.clone()))
        .collect();
    listed.sort();
    assert_eq!(
        listed,
        documented_operations(),
        "the document's operations against docs/http-api.md's table"
    );
    let mut ids: Vec<&str> = ops.iter().map(|o| o.0.as_str()).collect();
    ids.dedup();
    assert_eq!(ids.len(), ops.len(), "operation ids are unique: {ids:?}");
    for id in &ids {
        assert!(
            id.bytes()
                .all(|b| b.is_ascii_lowercase() || b.is_ascii_digit() || b == b'_')
                && id.as_bytes()[0].is_ascii_lowercase(),
            "{id} is not snake_case"
        );
    }

    let text = doc.to_string();
    for r in text.split("\"$ref\":\"").skip(1) {
        let target = r.split('"').next().unwrap();
        assert!(
            resolve(&doc, &json!({ "$ref": target })).is_object(),
            "dangling $ref {target}"
        );
    }

    for (id, method, path, op) in &ops {
        // An empty body is `{}`: bodies are optional, and `null` is none;
        // but a login must carry the token.
        if let Some(body) = op.get("requestBody") {
            assert_eq!(body["required"] == true, id == "login", "{id}: {body}");
            assert!(
                body["content"]["application/json"]["schema"]["$ref"].is_string(),
                "{id}: {body}"
            );
        }
        let responses = op["responses"].as_object().expect("responses");
        // Errors: declared, and every one of them is the one error shape.
        assert!(
            responses.keys().any(|k| k.starts_with('4'))
                || path == "/healthz"
                || path == "/openapi.json",
            "{id} declares no 4xx"
        );
        for (status, r) in responses {
            if status.starts_with('4') || status.starts_with('5') {
                assert_eq!(
                    r["content"]["application/json"]["schema"]["$ref"],
                    "#/components/schemas/ErrorBody",
                    "{id} {status}"
                );
            }
            if status == "202" {
                assert!(
                    r["headers"]["Location"]["schema"].is_object(),
                    "{id}'s 202 declares no Location: {r}"
                );
            }
        }

        // The route is served: a request that cannot start anything (an id
        // no job has, a body that is not an object) reaches its handler,
        // not the fallback, and answers with a status the operation
        // declares.
        let url = server.url(
            &path
                .replace("{id}", "no-such-job")
                .replace("{name}", "manifest.json"),
        );
        let req = match method.as_str() {
            "GET" => server.client.get(url),
            "POST" => server
                .client
                .post(url)
                .header("content-type", "application/json")
                .body("[]"),
            other => panic!("{id}: unexpected method {other}"),
        };
        let r = req.send().await.unwrap();
        let status = r.status().as_u16();
        let text = r.text().await.unwrap();
        assert!(
            !text.contains("no route") && status != 405,
            "{method} {path} ({id}) is not routed: {status} {text}"
        );
        assert!(
            responses.contains_key(&status.to_string()),
            "{method} {path} ({id}) answered {status}, which it does not declare: {text}"
        );
    }
}

/// The next representable numbers above and below `x`.
fn above(x: f64) -> f64 {
    x.next_up()
}
fn below(x: f64) -> f64 {
    x.next_down()
}

fn number(schema: &Value, key: &str, what: &str) -> f64 {
    schema[key]
        .as_f64()
        .unwrap_or_else(|| panic!("{what} has no {key}: {schema}"))
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_documented_bounds_are_the_bounds_the_service_enforces() {
    let _running = crate::beside_others();
    let server = Server::start(QUICK_RIG);
    let (_, doc) = server.get("/openapi.json").await;
    let schemas = &doc["components"]["schemas"];

    // With no reference yet, a scan that passes validation is refused
    // with 409 no_reference, an estimate of an unknown session with 404:
    // neither starts anything, so every probe sees a fresh service.
    let accepted = |what: String, (s, v): (u16, Value)| {
        assert!(
            (s == 409 && v["error"]["code"] == "no_reference")
                || (s == 404 && v["error"]["code"] == "not_found"),
            "{what} is within the documented bounds but was refused: {s} {v}"
        );
    };
    let refused = |what: String, field: &str, (s, v): (u16, Value)| {
        assert_eq!(
            (s, v["error"]["code"].as_str()),
            (422, Some("invalid_field")),
            "{what} is outside the documented bounds: {v}"
        );
        let msg = v["error"]["message"].as_str().unwrap_or_default();
        assert!(msg.contains(field), "{what}: {msg:?} names no {field}");
    };

    // Numbers of the scan request.
    let scan = &schemas["ScanRequest"]["properties"];
    let settle = &scan["settle_s"];
    let (lo, hi) = (
        number(settle, "minimum", "settle_s"),
        number(settle, "maximum", "settle_s"),
    );
    assert_eq!(hi, scatterscan::config::MAX_SETTLE_S);
    for (v, ok) in [
        (lo, true),
        (below(lo), false),
        (hi, true),
        (above(hi), false),
    ] {
        let body = json!({ "settle_s": v }).to_string();
        let r = server.post("/v1/scans", &body).await;
        if ok {
            accepted(body, r)
        } else {
            refused(body, "settle_s", r)
        }
    }

    // The bracket modes the document lists are the ones a scan accepts.
    let modes = scan["bracket"]["enum"].as_array().expect("bracket's enum");
    assert_eq!(modes, &[json!("fixed"), json!("adaptive"), Value::Null]);
    for mode in modes {
        let body = json!({ "bracket": mode }).to_string();
        let r = server.post("/v1/scans", &body).await;
        accepted(body, r);
    }
    let (s, v) = server.post("/v1/scans", r#"{"bracket": "auto"}"#).await;
    assert_eq!(
        (s, v["error"]["code"].as_str()),
        (422, Some("invalid_field")),
        "{v}"
    );

    let exposures = &scan["exposures_s"];
    let item = &exposures["items"];
    let (lo, hi) = (
        number(item, "exclusiveMinimum", "exposures_s[]"),
        number(item, "maximum", "exposures_s[]"),
    );
    assert_eq!(hi, scatterscan::config::MAX_EXPOSURE_S);
    let (min_items, max_items) = (
        number(exposures, "minItems", "exposures_s") as usize,
        number(exposures, "maxItems", "exposures_s") as usize,
    );
    assert_eq!(max_items, scatterscan::config::MAX_BRACKET_LEN);
    let increasing = |n: usize| (1..=n).map(|i| i as f64 * 1e-3).collect::<Vec<_>>();
    for (bracket, ok) in [
        (vec![lo], false),
        (vec![above(lo)], true),
        (vec![hi], true),
        (vec![above(hi)], false),
        (increasing(min_items), true),
        (increasing(min_items - 1), false),
        (increasing(max_items), true),
        (increasing(max_items + 1), false),
    ] {
        let body = json!({ "exposures_s": bracket }).to_string();
        let r = server.post("/v1/scans", &body).await;
        if ok {
            accepted(body, r)
        } else {
            refused(body, "exposures_s", r)
        }
    }

    let max_label = number(&scan["label"], "maxLength", "label") as usize;
    for (n, ok) in [(max_label, true), (max_label + 1, false)] {
        let body = json!({ "label": "x".repeat(n) }).to_string();
        let r = server.post("/v1/scans", &body).await;
        if ok {
            accepted(format!("a label of {n} bytes"), r)
        } else {
            refused(format!("a label of {n} bytes"), "label", r)
        }
    }

    // The estimator's settings, inside a scan request and in an estimate
    // request: two schemas, one validation.
    let settings = resolve(&doc, &scan["estimator"])["properties"].clone();
    let estimate = schemas["EstimateRequest"]["properties"].clone();
    for (schema, path, wrap) in [
        (&settings, "/v1/scans", true),
        (&estimate, "/v1/sessions/no-such-scan/estimate", false),
    ] {
        let post = |field: &str, v: Value| {
            let body = if wrap {
                json!({ "estimator": { field: v } })
            } else {
                json!({ field: v })
            };
            body.to_string()
        };
        for field in ["gaussians", "heldout", "max_outer_iterations"] {
            let s = &schema[field];
            let (lo, hi) = (
                number(s, "minimum", field) as u64,
                number(s, "maximum", field) as u64,
            );
            let mut probes = vec![(lo, true), (hi, true), (hi + 1, false)];
            if lo > 0 {
                probes.push((lo - 1, false));
            }
            for (v, ok) in probes {
                let body = post(field, json!(v));
                let r = server.post(path, &body).await;
                if ok {
                    accepted(format!("{path} {body}"), r)
                } else {
                    refused(format!("{path} {body}"), field, r)
                }
            }
        }
        let field = "target_rel_residual";
        let s = &schema[field];
        let (lo, hi) = (
            number(s, "minimum", field),
            number(s, "exclusiveMaximum", field),
        );
        for (v, ok) in [
            (lo, true),
            (below(lo), false),
            (below(hi), true),
            (hi, false),
        ] {
            let body = post(field, json!(v));
            let r = server.post(path, &body).await;
            if ok {
                accepted(format!("{path} {body}"), r)
            } else {
                refused(format!("{path} {body}"), field, r)
            }
        }
    }
    assert_eq!(
        settings["gaussians"]["maximum"].as_u64(),
        Some(scatterscan::config::MAX_GAUSSIANS as u64)
    );

    // The plate's albedo is a reference's field: the refusals first, then
    // the bound itself, which starts the capture.
    let albedo = &schemas["ReferenceRequest"]["properties"]["plate_albedo"];
    let (lo, hi) = (
        number(albedo, "exclusiveMinimum", "plate_albedo"),
        number(albedo, "maximum", "plate_albedo"),
    );
    for v in [lo, above(hi)] {
        let body = json!({ "plate_albedo": v }).to_string();
        let r = server.post("/v1/references", &body).await;
        refused(body, "plate_albedo", r);
    }
    let (s, job) = server
        .post("/v1/references", &json!({ "plate_albedo": hi }).to_string())
        .await;
    assert_eq!(s, 202, "plate_albedo {hi}: {job}");
    let ev = server
        .follow(job["id"].as_str().unwrap(), |_, _| true)
        .await;
    assert_eq!(service_support::final_status(&ev)["state"], "completed");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn every_202_carries_a_location_that_gets_the_job() {
    let _running = crate::beside_others();
    let server = Server::start(QUICK_RIG);
    let post = |path: String, body: &'static str| {
        let req = server
            .client
            .post(server.url(&path))
            .header("content-type", "application/json")
            .body(body);
        async move {
            let r = req.send().await.unwrap();
            let status = r.status().as_u16();
            let location = r
                .headers()
                .get("location")
                .map(|l| l.to_str().unwrap().to_string());
            let body: Value = r.json().await.unwrap();
            assert_eq!(status, 202, "POST {path}: {body}");
            let location = location.unwrap_or_else(|| panic!("POST {path}: 202 without Location"));
            (location, body)
        }
    };
    let get_job = |location: String| {
        let url = server.url(&location);
        let client = server.client.clone();
        async move {
            let r = client.get(url).send().await.unwrap();
            assert_eq!(r.status().as_u16(), 200, "GET {location}");
            r.json::<Value>().await.unwrap()
        }
    };

    let (location, job) = post("/v1/references".into(), "{}").await;
    let id = job["id"].as_str().unwrap().to_string();
    assert_eq!(get_job(location).await["id"], id.as_str());
    let ev = server.follow(&id, |_, _| true).await;
    assert_eq!(service_support::final_status(&ev)["state"], "completed");

    // Fixed: cancelled at once, an adaptive scan would still be metering
    // and leave no session to resume.
    let (location, job) = post(
        "/v1/scans".into(),
        r#"{"estimate": false, "bracket": "fixed"}"#,
    )
    .await;
    let id = job["id"].as_str().unwrap().to_string();
    assert_eq!(get_job(location.clone()).await["id"], id.as_str());
    let (cancel_location, job) = post(format!("/v1/scans/{id}/cancel"), "").await;
    assert_eq!(cancel_location, location, "{job}");
    let ev = server.follow(&id, |_, _| true).await;
    assert_eq!(service_support::final_status(&ev)["state"], "cancelled");

    let (resume_location, job) = post(format!("/v1/scans/{id}/resume"), "").await;
    assert_eq!(resume_location, location, "{job}");
    assert_eq!(get_job(resume_location).await["id"], id.as_str());
    let ev = server.follow(&id, |_, _| true).await;
    assert_eq!(service_support::final_status(&ev)["state"], "completed");
}

/// A request and the refusal it must get: method, path, content type,
/// body; status, error code.
type Rejection = (
    &'static str,
    &'static str,
    Option<&'static str>,
    Vec<u8>,
    u16,
    &'static str,
);

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn axum_rejections_answer_in_the_one_error_shape() {
    let _running = crate::beside_others();
    let server = Server::start(QUICK_RIG);
    let client = reqwest::Client::new();
    let json = "application/json";
    let cases: Vec<Rejection> = vec![
        ("GET", "/v1/scans/%FF", None, vec![], 400, "invalid_path"),
        ("GET", "/v1/sessions/%FF", None, vec![], 400, "invalid_path"),
        (
            "GET",
            "/v1/sessions/%FF/files/manifest.json",
            None,
            vec![],
            400,
            "invalid_path",
        ),
        (
            "GET",
            "/v1/sessions/no-such-session/files/%FF",
            None,
            vec![],
            400,
            "invalid_path",
        ),
        (
            "GET",
            "/v1/sessions/no-such-session/files/",
            None,
            vec![],
            404,
            "not_found",
        ),
        (
            "POST",
            "/v1/scans/%FF/resume",
            Some(json),
            b"{}".to_vec(),
            400,
            "invalid_path",
        ),
        (
            "POST",
            "/v1/references",
            Some(json),
            b"{".to_vec(),
            400,
            "invalid_json",
        ),
        (
            "POST",
            "/v1/references",
            Some(json),
            vec![b'{', 0xff, b'}'],
            400,
            "invalid_json",
        ),
        (
            "POST",
            "/v1/references",
            Some("text/plain"),
            b"{}".to_vec(),
            415,
            "unsupported_media_type",
        ),
        (
            "POST",
            "/v1/references",
            Some(json),
            format!(r#"{{"label": "{}"}}"#, "x".repeat(200_000)).into_bytes(),
            413,
            "body_too_large",
        ),
        ("GET", "/v2/nothing", None, vec![], 404, "not_found"),
        // `/` is the console; a page it does not have is no route.
        ("GET", "/index.html", None, vec![], 404, "not_found"),
        (
            "DELETE",
            "/v1/scans",
            None,
            vec![],
            405,
            "method_not_allowed",
        ),
        (
            "PUT",
            "/openapi.json",
            None,
            vec![],
            405,
            "method_not_allowed",
        ),
        (
            "OPTIONS",
            "/healthz",
            None,
            vec![],
            405,
            "method_not_allowed",
        ),
        (
            "POST",
            "/v1/scans/no-such-job",
            Some(json),
            b"{}".to_vec(),
            405,
            "method_not_allowed",
        ),
    ];
    for (method, path, content_type, body, want, code) in cases {
        let what = format!("{method} {path}");
        // A connection each: the server may close one after refusing a
        // body it did not read.
        let mut req = reqwest::Client::new()
            .request(method.parse().unwrap(), server.url(path))
            .body(body);
        if let Some(ct) = content_type {
            req = req.header("content-type", ct);
        }
        let r = req.send().await.unwrap();
        let status = r.status().as_u16();
        let ct = r
            .headers()
            .get("content-type")
            .map(|v| v.to_str().unwrap().to_string());
        let text = r.text().await.unwrap();
        assert_eq!(status, want, "{what}: {text}");
        assert_eq!(ct.as_deref(), Some(json), "{what}: {text}");
        let v: Value =
            serde_json::from_str(&text).unwrap_or_else(|e| panic!("{what}: {e}: {text}"));
        assert_error_shape(&v, code, &what);
    }

    // With a token configured, its refusal too.
    let dir = tempfile::tempdir().unwrap();
    let token_file = dir.path().join("token");
    std::fs::write(&token_file, "correct-horse-battery-staple\n").unwrap();
    let guarded = Server::start_with_server_table(
        &format!(
            "bearer_token_file = {:?}\n",
            token_file.display().to_string()
        ),
        QUICK_RIG,
    );
    let r = client
        .post(guarded.url("/v1/references"))
        .bearer_auth("wrong-horse-battery-staple")
        .send()
        .await
        .unwrap();
    assert_eq!(r.status().as_u16(), 401);
    assert_eq!(
        r.headers()
            .get("www-authenticate")
            .map(|v| v.to_str().unwrap()),
        Some("Bearer")
    );
    assert_error_shape(&r.json().await.unwrap(), "unauthorized", "wrong token");
}

/// Exactly `{"error": {"code": code, "message": "<non-empty>"}}`.
fn assert_error_shape(v: &Value, code: &str, what: &str) {
    let keys = |v: &Value| {
        let mut k: Vec<String> = v
            .as_object()
            .map(|o| o.keys().cloned().collect())
            .unwrap_or_default();
        k.sort();
        k
    };
    assert_eq!(keys(v), ["error"], "{what}: {v}");
    assert_eq!(keys(&v["error"]), ["code", "message"], "{what}: {v}");
    assert_eq!(v["error"]["code"], code, "{what}: {v}");
    assert!(
        v["error"]["message"]
            .as_str()
            .is_some_and(|m| !m.is_empty()),
        "{what}: {v}"
    );
}
