//! `scatterscan scan --server URL ...`: start a capture on a running service
//! and follow its event stream with a progress bar for the capture and,
//! once the estimator runs, a second one below it for its iterations,
//! reconnecting when the stream drops.

use crate::cli::exit::{mark, Exit};
use anyhow::{anyhow, bail, Context};
use eventsource_stream::Eventsource;
use futures::StreamExt;
use indicatif::{MultiProgress, ProgressBar, ProgressStyle};
use serde_json::{json, Value};
use std::time::Duration;

#[derive(clap::Args, Debug)]
pub struct Args {
    /// Base URL of the service.
    #[arg(long, default_value = "http://127.0.0.1:7878")]
    pub server: String,
    /// Bearer token (default: the SCATTERSCAN_TOKEN environment variable,
    /// which keeps it out of the process list).
    #[arg(long)]
    pub token: Option<String>,
    /// Capture a reference (white plate) instead of a material scan.
    #[arg(long)]
    pub reference_capture: bool,
    /// Reference session the material scan uses (default: latest compatible).
    #[arg(long)]
    pub reference: Option<String>,
    /// Exposure bracket, seconds, comma-separated (default: the service's).
    #[arg(long, value_delimiter = ',')]
    pub exposures: Option<Vec<f64>>,
    /// Settle time after each pattern change, seconds.
    #[arg(long)]
    pub settle: Option<f64>,
    /// How the capture chooses its exposures: `adaptive` (each pattern
    /// metered, then given the least exposure that reaches the noise
    /// target) or `fixed` (every pattern at the bracket). Default: the
    /// service's `capture.bracket`.
    #[arg(long, value_enum)]
    pub bracket: Option<Bracket>,
    /// Skip estimation after a material scan.
    #[arg(long)]
    pub no_estimate: bool,
    /// Gaussians per profile.
    #[arg(long)]
    pub gaussians: Option<usize>,
    /// Label recorded in the session.
    #[arg(long)]
    pub label: Option<String>,
    /// Follow an existing job instead of starting one.
    #[arg(long)]
    pub follow: Option<String>,
}

#[derive(clap::ValueEnum, Clone, Copy, Debug, PartialEq, Eq)]
pub enum Bracket {
    Adaptive,
    Fixed,
}

impl Bracket {
    /// As the request names it.
    fn name(self) -> &'static str {
        match self {
            Bracket::Adaptive => "adaptive",
            Bracket::Fixed => "fixed",
        }
    }
}

fn body(args: &Args) -> Value {
    let mut b = json!({});
    if let Some(e) = &args.exposures {
        b["exposures_s"] = json!(e);
    }
    if let Some(m) = args.bracket {
        b["bracket"] = json!(m.name());
    }
    if let Some(s) = args.settle {
        b["settle_s"] = json!(s);
    }
    if let Some(l) = &args.label {
        b["label"] = json!(l);
    }
    if !args.reference_capture {
        if let Some(r) = &args.reference {
            b["reference"] = json!(r);
        }
        if args.no_estimate {
            b["estimate"] = json!(false);
        }
        if let Some(g) = args.gaussians {
            b["estimator"] = json!({ "gaussians": g });
        }
    }
    b
}

fn authed(req: reqwest::RequestBuilder, token: &Option<String>) -> reqwest::RequestBuilder {
    match token {
        Some(t) => req.bearer_auth(t),
        None => req,
    }
}

/// The service's refusal of `what`, marked by what a script can do about
/// it: wait (busy), fix the request (any other 4xx) or report a fault.
async fn refusal(resp: reqwest::Response, what: &str) -> anyhow::Error {
    let status = resp.status();
    let text = resp.text().await.unwrap_or_default();
    let (code, message) = match serde_json::from_str::<Value>(&text) {
        Ok(v) => (
            v["error"]["code"].as_str().unwrap_or("?").to_string(),
            v["error"]["message"].as_str().unwrap_or(&text).to_string(),
        ),
        Err(_) => ("?".to_string(), text),
    };
    let exit = if status == reqwest::StatusCode::CONFLICT && code == "busy" {
        Exit::Busy
    } else if status.is_client_error() {
        Exit::Usage
    } else {
        Exit::Error
    };
    mark(anyhow!("{what}: {status}: {message} ({code})"), exit)
}

/// A request that got no answer: the service is unreachable (or the URL
/// is not one).
fn no_answer(e: reqwest::Error, base: &str) -> anyhow::Error {
    let exit = if e.is_builder() {
        Exit::Usage
    } else {
        Exit::Unreachable
    };
    mark(
        anyhow::Error::new(e).context(format!("cannot reach the service at {base}")),
        exit,
    )
}

/// How long `follow` waits before reopening a dropped event stream, and
/// how many times in a row it tries (about 30 s: a service restarting).
const RECONNECT_WAIT: Duration = Duration::from_millis(500);
const RECONNECT_TRIES: u32 = 60;

/// Follow job `id`'s events to its `end` event and return that final
/// status. A stream that drops or closes before `end` is reopened; the
/// service's stream has no event ids, so the reopened one starts from a
/// fresh `status` (the progress so far) and events sent in between are not
/// seen (docs/http-api.md).
async fn follow(
    client: &reqwest::Client,
    base: &str,
    id: &str,
    token: &Option<String>,
    bars: &mut Bars,
) -> anyhow::Result<Value> {
    let url = format!("{base}/v1/scans/{id}/events");
    let mut failures = 0;
    let mut connected = false;
    loop {
        let why = match authed(client.get(&url), token).send().await {
            Err(e) if !connected => return Err(no_answer(e, base)),
            Err(e) => format!("{e}"),
            Ok(resp) if resp.status() == reqwest::StatusCode::NOT_FOUND && connected => {
                let gone =
                    refusal(resp, &format!("job {id} is gone (the service restarted?)")).await;
                return Err(mark(gone, Exit::Failed));
            }
            Ok(resp) if !resp.status().is_success() => {
                return Err(refusal(resp, &format!("cannot follow job {id}")).await);
            }
            Ok(resp) => {
                connected = true;
                let mut events = resp.bytes_stream().eventsource();
                loop {
                    match events.next().await {
                        Some(Ok(ev)) => {
                            failures = 0;
                            if let Some(end) = bars.show(&ev) {
                                return Ok(end);
                            }
                        }
                        Some(Err(e)) => break format!("{e}"),
                        None => break "the service closed it".to_string(),
                    }
                }
            }
        };
        failures += 1;
        if failures > RECONNECT_TRIES {
            return Err(mark(
                anyhow!("the event stream of job {id} broke off and could not be reopened: {why}"),
                Exit::Unreachable,
            ));
        }
        bars.multi
            .suspend(|| eprintln!("event stream of job {id} lost ({why}); reconnecting"));
        tokio::time::sleep(RECONNECT_WAIT).await;
    }
}

/// The capture's progress bar and, once the estimator reports, the
/// estimation's below it.
struct Bars {
    multi: MultiProgress,
    capture: ProgressBar,
    estimation: Option<ProgressBar>,
    /// The estimator's latest iteration, for the line left after the bars.
    last_estimation: Option<Value>,
}

impl Bars {
    fn new() -> Bars {
        let multi = MultiProgress::new();
        let capture = multi.add(ProgressBar::new(0));
        capture.set_style(style(
            "{spinner} [{elapsed_precise}] {bar:40} {pos}/{len} frames  {msg}",
        ));
        Bars {
            multi,
            capture,
            estimation: None,
            last_estimation: None,
        }
    }

    /// Show one event; the final status if it is `end`.
    fn show(&mut self, ev: &eventsource_stream::Event) -> Option<Value> {
        let data: Value = serde_json::from_str(&ev.data).unwrap_or(Value::Null);
        let bar = &self.capture;
        match ev.event.as_str() {
            "status" => {
                let p = &data["progress"];
                let (done, total) = match data["state"].as_str() {
                    Some("metering") => (
                        &p["metering"]["patterns_done"],
                        &p["metering"]["patterns_total"],
                    ),
                    _ => (&p["frames_done"], &p["frames_total"]),
                };
                bar.set_length(total.as_u64().unwrap_or(0));
                bar.set_position(done.as_u64().unwrap_or(0));
                bar.set_message(data["state"].as_str().unwrap_or("").to_string());
                if p["estimation"].is_object() {
                    self.show_estimation(&p["estimation"]);
                }
            }
            "frame" => {
                bar.set_length(data["frames_total"].as_u64().unwrap_or(0));
                bar.set_position(data["frames_done"].as_u64().unwrap_or(0));
                let eta = data["eta_s"]
                    .as_f64()
                    .map(|e| format!(", ETA {e:.0} s"))
                    .unwrap_or_default();
                bar.set_message(format!(
                    "pattern {}/{} {} @ {} s{eta}",
                    data["pattern_index"],
                    data["patterns_total"],
                    data["pattern"].as_str().unwrap_or(""),
                    data["exposure_s"]
                ));
            }
            "metering" => {
                // The frame bar waits for the plan: meanwhile it counts
                // the metered patterns.
                bar.set_length(data["patterns_total"].as_u64().unwrap_or(0));
                bar.set_position(data["pattern_index"].as_u64().unwrap_or(0));
                bar.set_message(metering_message(&data));
            }
            "retry" => bar.println(format!(
                "retrying {} @ {} s (attempt {}): {}",
                data["pattern"].as_str().unwrap_or(""),
                data["exposure_s"],
                data["attempt"],
                data["why"].as_str().unwrap_or("")
            )),
            "state" => bar.set_message(data["state"].as_str().unwrap_or("").to_string()),
            "estimation" => self.show_estimation(&data),
            "end" => return Some(data),
            _ => {}
        }
        None
    }

    fn show_estimation(&mut self, p: &Value) {
        let bar = self.estimation.get_or_insert_with(|| {
            let bar = self.multi.add(ProgressBar::new(0));
            bar.set_style(style(
                "{spinner} [{elapsed_precise}] {bar:40} {pos}/{len} iterations  {msg}",
            ));
            bar
        });
        bar.set_length(p["max_iterations"].as_u64().unwrap_or(0));
        bar.set_position(p["iteration"].as_u64().unwrap_or(0));
        bar.set_message(estimation_message(p));
        self.last_estimation = Some(p.clone());
    }

    /// Clear the bars, leaving a line on where the estimator stopped.
    fn finish(self) {
        self.capture.finish_and_clear();
        if let Some(bar) = self.estimation {
            bar.finish_and_clear();
        }
        if let Some(p) = self.last_estimation {
            eprintln!(
                "estimation: iteration {} of at most {}, {}",
                p["iteration"],
                p["max_iterations"],
                estimation_message(&p)
            );
        }
    }
}

fn style(template: &str) -> ProgressStyle {
    ProgressStyle::with_template(template).unwrap_or_else(|_| ProgressStyle::default_bar())
}

/// A `metering` event (`docs/http-api.md`) as a person reads it.
fn metering_message(p: &Value) -> String {
    format!(
        "metering pattern {}/{} {} @ {} s",
        p["pattern_index"],
        p["patterns_total"],
        p["pattern"].as_str().unwrap_or(""),
        p["exposure_s"]
    )
}

/// An `estimation` event (`docs/http-api.md`) as a person reads it.
fn estimation_message(p: &Value) -> String {
    let stage = match p["stage"].as_str() {
        Some("held_out") => "held-out fit",
        Some("final") => "refit",
        _ => "fit",
    };
    format!(
        "channel {} ({}/{}), {stage}: objective {:.4e}, residual {:.2} %",
        p["channel"].as_str().unwrap_or("?"),
        p["channel_index"],
        p["channels"],
        p["objective"].as_f64().unwrap_or(f64::NAN),
        100.0 * p["rel_residual"].as_f64().unwrap_or(f64::NAN),
    )
}

pub fn run(args: Args) -> anyhow::Result<()> {
    let rt = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .context("starting the async runtime")?;
    rt.block_on(run_async(args))
}

async fn run_async(mut args: Args) -> anyhow::Result<()> {
    if args.token.is_none() {
        args.token = std::env::var("SCATTERSCAN_TOKEN")
            .ok()
            .filter(|t| !t.is_empty());
    }
    let base = args.server.trim_end_matches('/').to_string();
    let client = reqwest::Client::builder()
        .connect_timeout(Duration::from_secs(10))
        .build()
        .context("building the HTTP client")?;
    let id = match &args.follow {
        Some(id) => id.clone(),
        None => {
            let path = if args.reference_capture {
                "/v1/references"
            } else {
                "/v1/scans"
            };
            let resp = authed(
                client.post(format!("{base}{path}")).json(&body(&args)),
                &args.token,
            )
            .send()
            .await
            .map_err(|e| no_answer(e, &base))?;
            if !resp.status().is_success() {
                return Err(refusal(resp, "the service refused the scan").await);
            }
            let status: Value = resp.json().await.context("reading the service's answer")?;
            let id = status["id"]
                .as_str()
                .context("the service's answer has no job id")?
                .to_string();
            eprintln!(
                "started {} {id} (session {})",
                status["kind"].as_str().unwrap_or("job"),
                status["session"].as_str().unwrap_or("?")
            );
            id
        }
    };
    let mut bars = Bars::new();
    let last = follow(&client, &base, &id, &args.token, &mut bars).await;
    bars.finish();
    let status = last?;
    println!("{}", serde_json::to_string_pretty(&status)?);
    match status["state"].as_str() {
        Some("completed") => Ok(()),
        Some(state) => Err(mark(
            anyhow!(
                "job {id} ended {state}: {}",
                status["error"].as_str().unwrap_or("no reason given")
            ),
            Exit::Failed,
        )),
        None => bail!("job {id} ended without a state"),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_metering_event_reads_as_the_pattern_metered_of_how_many() {
        let p = json!({"type": "metering", "pattern": "est-x-c4-p0", "pattern_index": 3,
                       "patterns_total": 32, "exposure_s": 0.02, "chosen_s": [0.08]});
        assert_eq!(
            metering_message(&p),
            "metering pattern 3/32 est-x-c4-p0 @ 0.02 s"
        );
    }

    #[test]
    fn the_bracket_is_asked_for_only_when_named() {
        use clap::Parser;
        #[derive(clap::Parser)]
        struct Cli {
            #[command(flatten)]
            args: Args,
        }
        let args = |extra: &[&str]| Cli::parse_from(["scan"].iter().chain(extra)).args;
        assert_eq!(body(&args(&[])).get("bracket"), None);
        assert_eq!(body(&args(&["--bracket", "fixed"]))["bracket"], "fixed");
        let reference = body(&args(&["--reference-capture", "--bracket", "adaptive"]));
        assert_eq!(reference["bracket"], "adaptive");
    }

    #[test]
    fn an_estimation_event_reads_as_channel_fit_objective_and_residual() {
        let p = json!({"type": "estimation", "channel": "G", "channel_index": 2, "channels": 3,
                       "stage": "held_out", "iteration": 4, "max_iterations": 40,
                       "objective": 1234.5, "rel_residual": 0.0213, "seconds": 3.0});
        assert_eq!(
            estimation_message(&p),
            "channel G (2/3), held-out fit: objective 1.2345e3, residual 2.13 %"
        );
    }
}
