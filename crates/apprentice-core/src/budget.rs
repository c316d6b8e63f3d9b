//! Resource budgets: what one step of an algorithm may cost before it starts, and
//! the cancellation flag of a step nobody waits for any more.
//!
//! A *step* is one unit of work done for one request or one background job:
//! creating a run, an ask, an optimiser update, one iteration of a latent fit, a
//! decode. Each kind states its [`Cost`] from the sizes it will see (parameters,
//! contexts, demonstrations, its settings) *before* allocating anything, and the
//! service refuses work over the [`Budget`] with the field and a way out named.
//!
//! Costs are estimates with constants measured on the reference machine (see
//! docs/OPTIMIZERS.md, "Resource limits"): memory in bytes of the largest working
//! set of a step, the stored size of the state or model it produces, and the
//! floating-point operations of its most expensive step, turned into seconds at
//! [`REFERENCE_FLOPS_PER_SECOND`].

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;

use crate::settings::SettingError;

/// Operations per second the time budget assumes of one core. The steps the
/// budget guards ran at 2–15 GFLOP/s on the reference machine (2 cores), so an
/// estimate at this rate is deliberately pessimistic.
pub const REFERENCE_FLOPS_PER_SECOND: f64 = 1e9;

/// Bytes a stored number takes in the JSON the store keeps (17 significant
/// digits, an exponent, a sign and a separator).
pub const STORED_BYTES_PER_NUMBER: f64 = 24.0;

/// Bytes of one `f64` in working memory.
const F64_BYTES: f64 = 8.0;

/// What one step may cost.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Budget {
    /// Working memory of one step, in bytes.
    pub memory_bytes: u64,
    /// Stored size of one optimiser state, latent model or response body, in bytes.
    pub state_bytes: u64,
    /// Estimated time of one request-path step, in seconds.
    pub step_seconds: f64,
    /// Estimated time of one whole background fit, in seconds.
    pub fit_seconds: f64,
}

impl Default for Budget {
    /// The server's defaults: 2 GiB of working memory, 64 MiB per stored state,
    /// 10 s per step (a third of the default request timeout), one hour per fit.
    fn default() -> Budget {
        Budget {
            memory_bytes: 2 << 30,
            state_bytes: 64 << 20,
            step_seconds: 10.0,
            fit_seconds: 3600.0,
        }
    }
}

/// Whether a step runs on a request's path or as a background fit (which has
/// its own, longer time budget).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum StepKind {
    /// Creating a run, an ask, an update or a decode: the client waits for it.
    Request,
    /// A whole latent-model fit, run in the background.
    Fit,
}

/// The estimated cost of the work a request starts.
#[derive(Debug, Clone, PartialEq)]
pub struct Cost {
    /// What is being paid for, for the message (e.g. "a ccmaes run on 4000 parameters").
    pub subject: String,
    /// The setting (relative to the settings object) that drives the cost, or
    /// empty for the object as a whole.
    pub field: &'static str,
    /// Largest working set of one step, in `f64`s.
    pub working_numbers: f64,
    /// Numbers of the stored state, model or response.
    pub stored_numbers: f64,
    /// Floating-point operations of the most expensive step.
    pub flops: f64,
    /// Whether the flops are of a request step or of a whole background fit.
    pub step: StepKind,
    /// How to stay within the budget (appended to the message).
    pub way_out: &'static str,
}

impl Cost {
    /// Working memory in bytes.
    pub fn memory_bytes(&self) -> f64 {
        self.working_numbers * F64_BYTES
    }

    /// Stored size in bytes.
    pub fn state_bytes(&self) -> f64 {
        self.stored_numbers * STORED_BYTES_PER_NUMBER
    }

    /// Estimated seconds at [`REFERENCE_FLOPS_PER_SECOND`].
    pub fn seconds(&self) -> f64 {
        self.flops / REFERENCE_FLOPS_PER_SECOND
    }
}

impl Budget {
    /// `Ok` when `cost` fits every part of the budget; otherwise the first part
    /// exceeded, as an error on `cost.field` naming the estimate, the limit, the
    /// flag that sets it and the way out.
    pub fn check(&self, cost: &Cost) -> Result<(), SettingError> {
        let (time_limit, time_flag) = match cost.step {
            StepKind::Request => (self.step_seconds, "--max-step-seconds"),
            StepKind::Fit => (self.fit_seconds, "--max-fit-seconds"),
        };
        let over = if cost.memory_bytes() > self.memory_bytes as f64 {
            Some(format!(
                "needs about {} of working memory, over the limit of {} (--max-memory-bytes)",
                human_bytes(cost.memory_bytes()),
                human_bytes(self.memory_bytes as f64)
            ))
        } else if cost.state_bytes() > self.state_bytes as f64 {
            Some(format!(
                "would store about {} per state, over the limit of {} (--max-state-bytes)",
                human_bytes(cost.state_bytes()),
                human_bytes(self.state_bytes as f64)
            ))
        } else if cost.seconds() > time_limit {
            Some(format!(
                "needs about {:.3e} operations (~{:.0} s at the reference 1 GFLOP/s), over the limit of {time_limit} s ({time_flag})",
                cost.flops,
                cost.seconds()
            ))
        } else {
            None
        };
        match over {
            None => Ok(()),
            Some(over) => Err(SettingError::new(
                cost.field,
                format!("{} {over}; {}", cost.subject, cost.way_out),
            )),
        }
    }
}

/// `bytes` in binary units, three significant digits.
fn human_bytes(bytes: f64) -> String {
    const UNITS: [&str; 6] = ["B", "KiB", "MiB", "GiB", "TiB", "PiB"];
    let mut value = bytes;
    let mut unit = 0;
    while value >= 1024.0 && unit + 1 < UNITS.len() {
        value /= 1024.0;
        unit += 1;
    }
    if unit == 0 {
        format!("{value:.0} B")
    } else {
        format!("{value:.3} {}", UNITS[unit])
    }
}

/// A step was abandoned: whoever waited for it is gone.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
#[error("the step was cancelled")]
pub struct Cancelled;

/// The cancellation flag of one step: the service raises it when the request
/// the step works for is dropped (a timeout, a closed connection); long loops
/// check it between phases and stop with [`Cancelled`].
#[derive(Debug, Clone, Default)]
pub struct Cancel(Arc<AtomicBool>);

impl Cancel {
    /// A flag that is not raised.
    pub fn new() -> Cancel {
        Cancel::default()
    }

    /// Raises the flag.
    pub fn cancel(&self) {
        self.0.store(true, Ordering::Relaxed);
    }

    /// Whether the flag is raised.
    pub fn is_cancelled(&self) -> bool {
        self.0.load(Ordering::Relaxed)
    }

    /// `Err(Cancelled)` once the flag is raised.
    pub fn check(&self) -> Result<(), Cancelled> {
        if self.is_cancelled() {
            Err(Cancelled)
        } else {
            Ok(())
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn cost(working: f64, stored: f64, flops: f64, step: StepKind) -> Cost {
        Cost {
            subject: "a test run".into(),
            field: "pool_size",
            working_numbers: working,
            stored_numbers: stored,
            flops,
            step,
            way_out: "use less",
        }
    }

    #[test]
    fn each_part_of_the_budget_is_enforced_with_its_flag_named() {
        let budget = Budget {
            memory_bytes: 8_000,
            state_bytes: 2_400,
            step_seconds: 1.0,
            fit_seconds: 10.0,
        };
        assert_eq!(
            budget.check(&cost(1000.0, 100.0, 1e9, StepKind::Request)),
            Ok(())
        );
        let err = budget
            .check(&cost(1001.0, 100.0, 1e9, StepKind::Request))
            .unwrap_err();
        assert_eq!(err.field, "pool_size");
        assert!(
            err.message.contains("--max-memory-bytes"),
            "{}",
            err.message
        );
        assert!(err.message.ends_with("; use less"), "{}", err.message);
        let err = budget
            .check(&cost(1000.0, 101.0, 1e9, StepKind::Request))
            .unwrap_err();
        assert!(err.message.contains("--max-state-bytes"), "{}", err.message);
        let err = budget
            .check(&cost(1000.0, 100.0, 1.01e9, StepKind::Request))
            .unwrap_err();
        assert!(
            err.message.contains("--max-step-seconds"),
            "{}",
            err.message
        );
        // A fit has its own time limit.
        assert_eq!(
            budget.check(&cost(1000.0, 100.0, 9e9, StepKind::Fit)),
            Ok(())
        );
        let err = budget
            .check(&cost(1000.0, 100.0, 1.1e10, StepKind::Fit))
            .unwrap_err();
        assert!(err.message.contains("--max-fit-seconds"), "{}", err.message);
    }

    #[test]
    fn bytes_read_in_binary_units() {
        assert_eq!(human_bytes(512.0), "512 B");
        assert_eq!(human_bytes(64.0 * 1024.0 * 1024.0), "64.000 MiB");
        assert_eq!(human_bytes(8e10), "74.506 GiB");
    }

    #[test]
    fn a_raised_flag_is_seen_by_every_clone() {
        let flag = Cancel::new();
        let seen_by_work = flag.clone();
        assert_eq!(seen_by_work.check(), Ok(()));
        flag.cancel();
        assert_eq!(seen_by_work.check(), Err(Cancelled));
    }
}
