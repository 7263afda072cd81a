//! The HTTP API fuzzed from its own `/openapi.json` with schemathesis
//! (PyPI; `scripts/install-deps.sh` puts it in `/opt/schemathesis`): every
//! operation, with generated valid and invalid bodies, paths and methods,
//! against the real `serve` on the simulated rig. Every answer must be a
//! documented status with a body matching the schema, invalid input must be
//! refused, and no request may get a 5xx or bring the service down.
//!
//! Schemathesis's `positive_data_acceptance` check is left out: OpenAPI 3.0
//! cannot state cross-field rules (a strictly increasing bracket, an id that
//! names an existing compatible reference), so schema-valid requests are
//! rightly refused with 4xx (see docs/reliability.md). One worker: with
//! two, schemathesis 4.32 sometimes fails inside its own value cache.

use crate::skip_support;

use crate::service_support::Server;
use std::path::PathBuf;
use std::process::Command;

const CONFIG: &str = r#"
[capture]
default_roi_size = 32
# The ROI alone (no margin): the quickest rig, frames of 32x32.
margin_mm = 0.0
exposures_s = [0.16, 3.0]

[estimator]
gaussians = 2
max_outer_iterations = 3

[sim]
clock = "virtual"
"#;

/// Seconds of random fuzzing and stateful sequences after the whole
/// coverage phase; `SCATTERSCAN_FUZZ_SECONDS` runs longer. 30 s sent about
/// 900 requests beside the coverage phase's 400 here (60 s sent 940 of
/// them, the fuzzing phase ending on its own in 40 s). Not a case count:
/// `--max-examples 25` ran 2352 cases in 300 s, longer than the default.
fn budget() -> u64 {
    std::env::var("SCATTERSCAN_FUZZ_SECONDS")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(30)
}

fn schemathesis() -> Option<PathBuf> {
    let candidates = [
        std::env::var_os("SCHEMATHESIS").map(PathBuf::from),
        Some(PathBuf::from("/opt/schemathesis/bin/schemathesis")),
    ];
    candidates.into_iter().flatten().find(|p| p.is_file())
}

/// One schemathesis run over every operation with `phase_args`; its
/// report. A run that fails only inside schemathesis itself (a "Runtime
/// Error": CPython 3.11's `ast.parse` can raise "AST constructor recursion
/// depth mismatch" in hypothesis's lambda descriptions) is tried again, up
/// to three times; any failure found in the API fails the test at once.
async fn fuzz(st: &std::path::Path, schema: &str, phase_args: &[&str]) -> String {
    let mut last = String::new();
    for attempt in 1..=3 {
        let mut cmd = Command::new(st);
        cmd.args(["run", schema])
            .args([
                "--checks",
                "all",
                "--exclude-checks",
                "positive_data_acceptance",
            ])
            .args(["--workers", "1", "--seed", "20261213"])
            .args(["--continue-on-failure", "--warnings", "off"])
            .args(phase_args)
            .env("NO_COLOR", "1");
        let out = tokio::task::spawn_blocking(move || cmd.output().expect("run schemathesis"))
            .await
            .unwrap();
        let report = String::from_utf8_lossy(&out.stdout).into_owned();
        eprintln!("{report}");
        if out.status.success() {
            return report;
        }
        assert!(
            !report.contains("Failures:"),
            "schemathesis found failures:\n{report}"
        );
        assert!(
            report.contains("Runtime Error"),
            "schemathesis failed:\n{report}"
        );
        eprintln!("schemathesis stopped on an error of its own (attempt {attempt} of 3)");
        last = report;
    }
    panic!("schemathesis kept failing on errors of its own:\n{last}");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn fuzzing_the_api_from_its_openapi_document_finds_no_5xx_and_no_schema_violation() {
    let _running = crate::beside_others();
    let Some(st) = schemathesis() else {
        skip_support::skip(
            "the API fuzz",
            "schemathesis is not installed (scripts/install-deps.sh installs it)",
        );
        return;
    };
    let server = Server::start(CONFIG);
    // A finished reference and scan, so ids in paths can hit real sessions.
    let (s, job) = server.post("/v1/references", "{}").await;
    assert_eq!(s, 202, "{job}");
    let id = job["id"].as_str().unwrap().to_string();
    server.follow(&id, |_, _| true).await;

    let schema = server.url("/openapi.json");
    // The coverage phase (boundary and wrong-type values, every operation)
    // runs first and whole; then random fuzzing and stateful sequences for
    // the time budget.
    let coverage = fuzz(&st, &schema, &["--phases", "coverage"]).await;
    let seconds = budget().to_string();
    let random = fuzz(
        &st,
        &schema,
        &["--phases", "fuzzing,stateful", "--max-time", &seconds],
    )
    .await;
    for report in [&coverage, &random] {
        assert!(report.contains("Test cases:"), "no summary:\n{report}");
    }

    // The service is up and counted no 5xx.
    let (s, health) = server.get("/healthz").await;
    assert_eq!((s, health["status"].as_str()), (200, Some("ok")));
    let (_, metrics) = server.get_bytes("/metrics").await;
    let metrics = String::from_utf8(metrics).unwrap();
    assert!(
        metrics.contains("scatterscan_http_server_errors_total 0\n"),
        "{metrics}"
    );
    let requests: u64 = metrics
        .lines()
        .find_map(|l| l.strip_prefix("scatterscan_http_requests_total "))
        .and_then(|v| v.parse().ok())
        .expect("request count in /metrics");
    eprintln!("{requests} requests, no 5xx");
    assert!(requests > 500, "the fuzzer sent only {requests} requests");
}
