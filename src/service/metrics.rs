//! Process metrics in the Prometheus text format, without a metrics library.

use std::collections::BTreeMap;
use std::fmt::Write;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Mutex;
use std::time::Duration;

/// Trial events counted by the service.
#[derive(Debug, Clone, Copy)]
pub enum TrialEvent {
    /// A trial was leased by an ask.
    Asked,
    /// A tell completed a trial in time.
    Told,
    /// A tell completed a trial after its lease lapsed.
    ToldLate,
    /// A worker failed a trial.
    Failed,
    /// The reaper expired a lapsed lease.
    Expired,
}

impl TrialEvent {
    const ALL: [TrialEvent; 5] = [
        TrialEvent::Asked,
        TrialEvent::Told,
        TrialEvent::ToldLate,
        TrialEvent::Failed,
        TrialEvent::Expired,
    ];

    fn label(self) -> &'static str {
        match self {
            TrialEvent::Asked => "asked",
            TrialEvent::Told => "told",
            TrialEvent::ToldLate => "told_late",
            TrialEvent::Failed => "failed",
            TrialEvent::Expired => "expired",
        }
    }
}

/// Where a panic was caught.
#[derive(Debug, Clone, Copy)]
pub enum PanicSite {
    /// In a request handler (answered 500).
    Handler,
    /// In CPU-bound work on the blocking pool (its request answered 500).
    BlockingWork,
}

impl PanicSite {
    const ALL: [PanicSite; 2] = [PanicSite::Handler, PanicSite::BlockingWork];

    fn label(self) -> &'static str {
        match self {
            PanicSite::Handler => "handler",
            PanicSite::BlockingWork => "blocking",
        }
    }
}

#[derive(Debug, Default, Clone, Copy)]
struct RequestStats {
    count: u64,
    seconds: f64,
}

/// Counters of HTTP requests and trial events.
#[derive(Debug, Default)]
pub struct Metrics {
    requests: Mutex<BTreeMap<(String, String, u16), RequestStats>>,
    trial_events: [AtomicU64; 5],
    reaper_passes: AtomicU64,
    panics: [AtomicU64; 2],
    cancelled_steps: AtomicU64,
}

impl Metrics {
    /// Records one finished HTTP request.
    pub fn record_request(&self, method: &str, route: &str, status: u16, elapsed: Duration) {
        let mut requests = self.requests.lock().unwrap_or_else(|e| e.into_inner());
        let entry = requests
            .entry((method.to_owned(), route.to_owned(), status))
            .or_default();
        entry.count += 1;
        entry.seconds += elapsed.as_secs_f64();
    }

    /// Counts `n` trial events of one kind.
    pub fn record_trials(&self, event: TrialEvent, n: u64) {
        self.trial_events[event as usize].fetch_add(n, Ordering::Relaxed);
    }

    /// Counts one caught panic.
    pub fn record_panic(&self, site: PanicSite) {
        self.panics[site as usize].fetch_add(1, Ordering::Relaxed);
    }

    /// Counts one step that stopped early because its request was gone.
    pub fn record_cancelled_step(&self) {
        self.cancelled_steps.fetch_add(1, Ordering::Relaxed);
    }

    /// Counts one finished pass of the lease reaper.
    pub fn record_reaper_pass(&self) {
        self.reaper_passes.fetch_add(1, Ordering::Relaxed);
    }

    /// The metrics in the Prometheus text exposition format.
    pub fn render(&self) -> String {
        let mut out = String::new();
        out.push_str(
            "# HELP apprentice_http_requests_total HTTP requests by method, route and status.\n",
        );
        out.push_str("# TYPE apprentice_http_requests_total counter\n");
        let requests = self
            .requests
            .lock()
            .unwrap_or_else(|e| e.into_inner())
            .clone();
        for ((method, route, status), stats) in &requests {
            let _ = writeln!(
                out,
                "apprentice_http_requests_total{{method=\"{method}\",route=\"{route}\",status=\"{status}\"}} {}",
                stats.count
            );
        }
        out.push_str(
            "# HELP apprentice_http_request_seconds_total Time spent serving HTTP requests.\n",
        );
        out.push_str("# TYPE apprentice_http_request_seconds_total counter\n");
        for ((method, route, status), stats) in &requests {
            let _ = writeln!(
                out,
                "apprentice_http_request_seconds_total{{method=\"{method}\",route=\"{route}\",status=\"{status}\"}} {}",
                stats.seconds
            );
        }
        out.push_str("# HELP apprentice_trial_events_total Trial state transitions by event.\n");
        out.push_str("# TYPE apprentice_trial_events_total counter\n");
        for event in TrialEvent::ALL {
            let _ = writeln!(
                out,
                "apprentice_trial_events_total{{event=\"{}\"}} {}",
                event.label(),
                self.trial_events[event as usize].load(Ordering::Relaxed)
            );
        }
        out.push_str(
            "# HELP apprentice_reaper_passes_total Finished passes of the lease reaper.\n",
        );
        out.push_str("# TYPE apprentice_reaper_passes_total counter\n");
        let _ = writeln!(
            out,
            "apprentice_reaper_passes_total {}",
            self.reaper_passes.load(Ordering::Relaxed)
        );
        out.push_str(
            "# HELP apprentice_panics_total Panics caught, by where (each answered 500).\n",
        );
        out.push_str("# TYPE apprentice_panics_total counter\n");
        for site in PanicSite::ALL {
            let _ = writeln!(
                out,
                "apprentice_panics_total{{site=\"{}\"}} {}",
                site.label(),
                self.panics[site as usize].load(Ordering::Relaxed)
            );
        }
        out.push_str(
            "# HELP apprentice_cancelled_steps_total CPU-bound steps stopped early because their request was gone (timed out or disconnected).\n",
        );
        out.push_str("# TYPE apprentice_cancelled_steps_total counter\n");
        let _ = writeln!(
            out,
            "apprentice_cancelled_steps_total {}",
            self.cancelled_steps.load(Ordering::Relaxed)
        );
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn renders_counters_in_prometheus_format() {
        let metrics = Metrics::default();
        metrics.record_request(
            "POST",
            "/v1/runs/{run_id}/ask",
            200,
            Duration::from_millis(2),
        );
        metrics.record_request(
            "POST",
            "/v1/runs/{run_id}/ask",
            200,
            Duration::from_millis(2),
        );
        metrics.record_trials(TrialEvent::Asked, 2);
        let text = metrics.render();
        assert!(text.contains(
            "apprentice_http_requests_total{method=\"POST\",route=\"/v1/runs/{run_id}/ask\",status=\"200\"} 2"
        ));
        assert!(text.contains("apprentice_trial_events_total{event=\"asked\"} 2"));
        assert!(text.contains("apprentice_trial_events_total{event=\"expired\"} 0"));
        assert!(text.contains("apprentice_reaper_passes_total 0"));
        metrics.record_reaper_pass();
        assert!(metrics
            .render()
            .contains("apprentice_reaper_passes_total 1"));
    }
}
