//! The service's counters, gauges and histograms, rendered as Prometheus
//! text (exposition format 0.0.4) for `GET /metrics`.

use std::fmt::Write as _;
use std::sync::atomic::{AtomicI64, AtomicU64, Ordering};
use std::sync::Mutex;

/// Upper bounds (seconds) of the scan-duration histogram: a virtual-clock
/// scan takes seconds, a real one about half an hour.
const SCAN_BUCKETS: &[f64] = &[1.0, 5.0, 15.0, 60.0, 300.0, 900.0, 1800.0, 3600.0, 7200.0];
/// Upper bounds (seconds) of the estimator-duration histogram.
const ESTIMATOR_BUCKETS: &[f64] = &[0.1, 0.5, 1.0, 2.5, 5.0, 10.0, 30.0, 60.0, 300.0, 1200.0];

#[derive(Debug)]
struct Histogram {
    bounds: &'static [f64],
    counts: Vec<u64>,
    sum: f64,
    count: u64,
}

impl Histogram {
    fn new(bounds: &'static [f64]) -> Self {
        Histogram {
            bounds,
            counts: vec![0; bounds.len()],
            sum: 0.0,
            count: 0,
        }
    }

    fn observe(&mut self, v: f64) {
        for (c, &b) in self.counts.iter_mut().zip(self.bounds) {
            if v <= b {
                *c += 1;
            }
        }
        self.sum += v;
        self.count += 1;
    }

    fn render(&self, out: &mut String, name: &str, labels: &str) {
        let sep = if labels.is_empty() { "" } else { "," };
        for (c, b) in self.counts.iter().zip(self.bounds) {
            let _ = writeln!(out, "{name}_bucket{{{labels}{sep}le=\"{b}\"}} {c}");
        }
        let _ = writeln!(
            out,
            "{name}_bucket{{{labels}{sep}le=\"+Inf\"}} {}",
            self.count
        );
        let braces = if labels.is_empty() {
            String::new()
        } else {
            format!("{{{labels}}}")
        };
        let _ = writeln!(out, "{name}_sum{braces} {}", self.sum);
        let _ = writeln!(out, "{name}_count{braces} {}", self.count);
    }
}

/// Process-wide metrics; share one behind an `Arc`.
#[derive(Debug)]
pub struct Metrics {
    pub frames_captured: AtomicU64,
    pub frames_retried: AtomicU64,
    pub frames_failed: AtomicU64,
    /// Brackets waiting for HDR merge / separation right now.
    pub processing_queue: AtomicI64,
    /// Largest `processing_queue` seen.
    pub processing_queue_max: AtomicI64,
    pub http_requests: AtomicU64,
    pub http_client_errors: AtomicU64,
    pub http_server_errors: AtomicU64,
    jobs: Mutex<Vec<(String, String, u64)>>,
    scan_seconds: Mutex<Vec<(String, Histogram)>>,
    estimator_seconds: Mutex<Histogram>,
}

impl Default for Metrics {
    fn default() -> Self {
        Metrics {
            frames_captured: AtomicU64::new(0),
            frames_retried: AtomicU64::new(0),
            frames_failed: AtomicU64::new(0),
            processing_queue: AtomicI64::new(0),
            processing_queue_max: AtomicI64::new(0),
            http_requests: AtomicU64::new(0),
            http_client_errors: AtomicU64::new(0),
            http_server_errors: AtomicU64::new(0),
            jobs: Mutex::new(Vec::new()),
            scan_seconds: Mutex::new(Vec::new()),
            estimator_seconds: Mutex::new(Histogram::new(ESTIMATOR_BUCKETS)),
        }
    }
}

fn lock<T>(m: &Mutex<T>) -> std::sync::MutexGuard<'_, T> {
    m.lock().unwrap_or_else(|p| p.into_inner())
}

impl Metrics {
    pub fn queue_enter(&self) {
        let now = self.processing_queue.fetch_add(1, Ordering::Relaxed) + 1;
        self.processing_queue_max.fetch_max(now, Ordering::Relaxed);
    }

    pub fn queue_leave(&self) {
        self.processing_queue.fetch_sub(1, Ordering::Relaxed);
    }

    /// A job ended: count it by kind and final state, and time captures.
    pub fn job_finished(&self, kind: &str, state: &str, capture_seconds: Option<f64>) {
        {
            let mut jobs = lock(&self.jobs);
            match jobs.iter_mut().find(|(k, s, _)| k == kind && s == state) {
                Some(entry) => entry.2 += 1,
                None => jobs.push((kind.to_string(), state.to_string(), 1)),
            }
        }
        if let Some(secs) = capture_seconds {
            let mut h = lock(&self.scan_seconds);
            match h.iter_mut().find(|(k, _)| k == kind) {
                Some((_, hist)) => hist.observe(secs),
                None => {
                    let mut hist = Histogram::new(SCAN_BUCKETS);
                    hist.observe(secs);
                    h.push((kind.to_string(), hist));
                }
            }
        }
    }

    pub fn estimator_finished(&self, seconds: f64) {
        lock(&self.estimator_seconds).observe(seconds);
    }

    pub fn render(&self) -> String {
        let mut out = String::new();
        let counter = |out: &mut String, name: &str, help: &str, v: u64| {
            let _ = writeln!(
                out,
                "# HELP {name} {help}\n# TYPE {name} counter\n{name} {v}"
            );
        };
        counter(
            &mut out,
            "scatterscan_frames_captured_total",
            "Frames taken and recorded.",
            self.frames_captured.load(Ordering::Relaxed),
        );
        counter(
            &mut out,
            "scatterscan_frames_retried_total",
            "Frame attempts that failed and were taken again.",
            self.frames_retried.load(Ordering::Relaxed),
        );
        counter(
            &mut out,
            "scatterscan_frames_failed_total",
            "Frames that failed after every retry (each fails its scan).",
            self.frames_failed.load(Ordering::Relaxed),
        );
        counter(
            &mut out,
            "scatterscan_http_requests_total",
            "HTTP requests answered.",
            self.http_requests.load(Ordering::Relaxed),
        );
        counter(
            &mut out,
            "scatterscan_http_client_errors_total",
            "HTTP requests answered with a 4xx status.",
            self.http_client_errors.load(Ordering::Relaxed),
        );
        counter(
            &mut out,
            "scatterscan_http_server_errors_total",
            "HTTP requests answered with a 5xx status.",
            self.http_server_errors.load(Ordering::Relaxed),
        );
        let _ = writeln!(
            out,
            "# HELP scatterscan_processing_queue_depth Brackets waiting for HDR merge and separation.\n# TYPE scatterscan_processing_queue_depth gauge\nscatterscan_processing_queue_depth {}",
            self.processing_queue.load(Ordering::Relaxed)
        );
        let _ = writeln!(
            out,
            "# HELP scatterscan_processing_queue_depth_max Largest processing queue depth seen.\n# TYPE scatterscan_processing_queue_depth_max gauge\nscatterscan_processing_queue_depth_max {}",
            self.processing_queue_max.load(Ordering::Relaxed)
        );
        let _ = writeln!(out, "# HELP scatterscan_jobs_total Jobs ended, by kind and final state.\n# TYPE scatterscan_jobs_total counter");
        for (kind, state, n) in lock(&self.jobs).iter() {
            let _ = writeln!(
                out,
                "scatterscan_jobs_total{{kind=\"{kind}\",state=\"{state}\"}} {n}"
            );
        }
        let _ = writeln!(out, "# HELP scatterscan_scan_duration_seconds Wall time of captures, by kind.\n# TYPE scatterscan_scan_duration_seconds histogram");
        for (kind, hist) in lock(&self.scan_seconds).iter() {
            hist.render(
                &mut out,
                "scatterscan_scan_duration_seconds",
                &format!("kind=\"{kind}\""),
            );
        }
        let _ = writeln!(out, "# HELP scatterscan_estimator_duration_seconds Wall time of estimator runs.\n# TYPE scatterscan_estimator_duration_seconds histogram");
        lock(&self.estimator_seconds).render(
            &mut out,
            "scatterscan_estimator_duration_seconds",
            "",
        );
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn render_has_counters_and_cumulative_buckets() {
        let m = Metrics::default();
        m.frames_captured.fetch_add(3, Ordering::Relaxed);
        m.job_finished("material", "completed", Some(20.0));
        m.job_finished("material", "completed", Some(2000.0));
        m.estimator_finished(3.0);
        m.queue_enter();
        m.queue_enter();
        m.queue_leave();
        let text = m.render();
        assert!(
            text.contains("scatterscan_frames_captured_total 3\n"),
            "{text}"
        );
        assert!(text.contains("scatterscan_jobs_total{kind=\"material\",state=\"completed\"} 2\n"));
        // 20 s falls in le=60 and above; 2000 s only in le=3600 and above.
        assert!(text
            .contains("scatterscan_scan_duration_seconds_bucket{kind=\"material\",le=\"15\"} 0\n"));
        assert!(text
            .contains("scatterscan_scan_duration_seconds_bucket{kind=\"material\",le=\"60\"} 1\n"));
        assert!(text.contains(
            "scatterscan_scan_duration_seconds_bucket{kind=\"material\",le=\"3600\"} 2\n"
        ));
        assert!(text.contains(
            "scatterscan_scan_duration_seconds_bucket{kind=\"material\",le=\"+Inf\"} 2\n"
        ));
        assert!(text.contains("scatterscan_estimator_duration_seconds_bucket{le=\"5\"} 1\n"));
        assert!(text.contains("scatterscan_estimator_duration_seconds_count 1\n"));
        assert!(text.contains("scatterscan_processing_queue_depth 1\n"));
        assert!(text.contains("scatterscan_processing_queue_depth_max 2\n"));
    }
}
