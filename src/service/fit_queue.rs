//! The fit worker: every instance runs one, and the fits (latent and perception
//! models) of every instance on the database are its shared work queue.
//!
//! `POST .../models` (and `.../perception`) stores a `queued` row that carries
//! everything its fit reads and wakes the local worker. The worker claims the
//! oldest queued row whenever one of its fit slots (`limits.concurrent_fits`)
//! is free ([`store::fit_status::claim`]: on PostgreSQL `FOR UPDATE SKIP
//! LOCKED` in a short transaction of its own), runs the fit on the blocking
//! pool and extends the fit's lease every third of it; the outcome is written
//! only while the lease is still this instance's. Rows queued on other
//! instances are found by a poll every [`POLL`]. Each poll also re-queues the
//! fits whose lease lapsed (their instance was killed), or fails them once
//! they made [`MAX_FIT_ATTEMPTS`] attempts. A graceful shutdown stops the fits
//! in flight after their current iteration and gives their claims back, so
//! another instance, or the next start, fits them again from the start.

use std::time::{Duration, Instant};

use tokio::sync::OwnedSemaphorePermit;

use super::App;
use crate::core::budget::Cancel;
use crate::store::fit_status::{self, Claim, FitTable, Lapsed};
use crate::store::StoreResult;

/// The default fit lease, in seconds.
pub const DEFAULT_FIT_LEASE_SECONDS: u32 = 30;

/// Attempts a fit may make; a fit whose instance stopped this many times fails.
pub const MAX_FIT_ATTEMPTS: i64 = 5;

/// How often the worker looks for fits other instances queued and for lapsed
/// fit leases (a fit queued on this instance wakes it at once).
pub const POLL: Duration = Duration::from_secs(2);

/// This process's name as a lease owner: its pid and 64 random bits, so a
/// restarted process (which may get its predecessor's pid) never owns its
/// predecessor's leases.
pub(super) fn instance_name() -> String {
    let random = getrandom::u64().expect("OS randomness");
    format!("{}-{random:016x}", std::process::id())
}

/// How a claimed fit ended short of `ready`.
#[derive(Debug)]
pub(super) enum FitEnd {
    /// The fit failed; the reason is stored.
    Failed(String),
    /// The server is shutting down: the claim goes back to the queue.
    Stopped,
    /// Another instance took the row back (this instance's lease lapsed):
    /// nothing of this attempt is written.
    LeaseLost,
}

impl<E: std::fmt::Display> From<E> for FitEnd {
    fn from(error: E) -> FitEnd {
        FitEnd::Failed(error.to_string())
    }
}

/// What the fit of a claimed row may check between iterations: whether it
/// should stop (shutdown, or the lease was lost).
#[derive(Debug, Clone)]
pub(super) struct FitStop {
    shutdown: Cancel,
    lease_lost: Cancel,
}

impl FitStop {
    /// Whether the fit should stop now.
    pub fn is_raised(&self) -> bool {
        self.shutdown.is_cancelled() || self.lease_lost.is_cancelled()
    }

    /// Runs `fit` on the blocking pool, handing it a clone of this stop to poll
    /// between iterations; returns what it returned, or why it stopped early.
    pub async fn run_blocking<T: Send + 'static>(
        &self,
        fit: impl FnOnce(FitStop) -> T + Send + 'static,
    ) -> Result<T, FitEnd> {
        let raised = self.clone();
        let outcome = tokio::task::spawn_blocking(move || fit(raised))
            .await
            .map_err(|e| FitEnd::Failed(format!("the fit panicked: {e}")))?;
        match self.end() {
            Some(end) => Err(end),
            None => Ok(outcome),
        }
    }

    /// Why the fit stopped, once it stopped early (or `None` to carry on).
    pub fn end(&self) -> Option<FitEnd> {
        if self.lease_lost.is_cancelled() {
            Some(FitEnd::LeaseLost)
        } else if self.shutdown.is_cancelled() {
            Some(FitEnd::Stopped)
        } else {
            None
        }
    }
}

impl App {
    /// Makes the fits a stopped server left unfinished run again; called at
    /// start-up. On SQLite (one process per database) every `fitting` row is
    /// the previous process's: each goes back to the queue at once, or fails
    /// once it made [`MAX_FIT_ATTEMPTS`] attempts. On PostgreSQL the fits may be
    /// running on another instance: none is touched, and a killed instance's
    /// fits go back to the queue when their lease lapses (see docs/RELIABILITY.md).
    pub async fn recover_fits(&self) -> StoreResult<u64> {
        if self.store.is_shared() {
            tracing::info!(
                "shared database: unfinished fits stay with their instances until their leases lapse"
            );
            return Ok(0);
        }
        self.reap_fits(true).await
    }

    /// Re-queues (or fails) the fits of both tables whose lease lapsed by the
    /// store's clock (`every_fitting_row`: all of them); returns how many rows changed.
    async fn reap_fits(&self, every_fitting_row: bool) -> StoreResult<u64> {
        let mut tx = self.store.begin_write().await?;
        let now = tx.now();
        let lapsed = if every_fitting_row {
            Lapsed::All
        } else {
            Lapsed::Before(now)
        };
        let mut changed = 0;
        for table in FitTable::ALL {
            let reaped = fit_status::reap(&mut tx, table, lapsed, MAX_FIT_ATTEMPTS, now).await?;
            if reaped.requeued + reaped.failed > 0 {
                tracing::warn!(
                    ?table,
                    requeued = reaped.requeued,
                    failed = reaped.failed,
                    "fits whose server stopped went back to the queue"
                );
            }
            changed += reaped.requeued + reaped.failed;
        }
        tx.commit().await?;
        Ok(changed)
    }

    /// Wakes the local fit worker: a fit was queued on this instance.
    pub(super) fn wake_fit_worker(&self) {
        self.fit_wake.notify_one();
    }

    /// Runs this instance's fit worker until [`App::stop_fits`]: claims queued
    /// fits while a fit slot is free, and every [`POLL`] re-queues lapsed ones.
    pub async fn run_fit_worker(self) {
        let mut last_reap: Option<Instant> = None;
        loop {
            if last_reap.is_none_or(|at| at.elapsed() >= POLL) {
                last_reap = Some(Instant::now());
                if let Err(error) = self.reap_fits(false).await {
                    tracing::warn!(%error, "could not re-queue lapsed fits");
                }
            }
            let Ok(slot) = self.fit_slots.clone().acquire_owned().await else {
                break;
            };
            if self.stop_fits.is_cancelled() {
                break;
            }
            match self.claim_fit().await {
                Ok(Some((table, claim))) => {
                    tokio::spawn(self.clone().run_claimed(table, claim, slot));
                    continue;
                }
                Ok(None) => drop(slot),
                Err(error) => {
                    drop(slot);
                    tracing::warn!(%error, "could not claim a fit");
                }
            }
            let wait = POLL.saturating_sub(last_reap.map_or(POLL, |at| at.elapsed()));
            tokio::select! {
                () = self.fit_wake.notified() => {}
                () = tokio::time::sleep(wait.max(Duration::from_millis(50))) => {}
            }
            if self.stop_fits.is_cancelled() {
                break;
            }
        }
        tracing::debug!("fit worker stopped");
    }

    /// Claims the oldest queued latent model, else the oldest queued perception
    /// model, for this instance.
    async fn claim_fit(&self) -> StoreResult<Option<(FitTable, Claim)>> {
        let lease = i64::from(self.limits.fit_lease_seconds);
        for table in FitTable::ALL {
            let mut tx = self.store.begin_row_locked().await?;
            let now = tx.now();
            let claim =
                fit_status::claim(&mut tx, table, &self.instance, now, now.plus_seconds(lease))
                    .await?;
            tx.commit().await?;
            if let Some(claim) = claim {
                tracing::info!(
                    ?table,
                    id = claim.id,
                    attempt = claim.attempt,
                    "fit claimed"
                );
                return Ok(Some((table, claim)));
            }
        }
        Ok(None)
    }

    /// Runs a claimed fit holding `slot`, extending its lease meanwhile, and
    /// records how it ended: `ready` (written by the fit itself), `failed`, or
    /// back in the queue at shutdown.
    async fn run_claimed(self, table: FitTable, claim: Claim, slot: OwnedSemaphorePermit) {
        let stop = FitStop {
            shutdown: self.stop_fits.clone(),
            lease_lost: Cancel::new(),
        };
        let heartbeat = tokio::spawn(self.clone().heartbeat_fit(
            table,
            claim.id,
            stop.lease_lost.clone(),
        ));
        let outcome = match table {
            FitTable::Models => self.fit_claimed_model(claim.id, &stop).await,
            FitTable::PerceptionModels => self.fit_claimed_perception(claim.id, &stop).await,
        };
        heartbeat.abort();
        let recorded = match outcome {
            Ok(()) => Ok(()),
            Err(FitEnd::LeaseLost) => {
                tracing::warn!(?table, id = claim.id, "the fit's lease lapsed and another instance took it back; this attempt is dropped");
                Ok(())
            }
            Err(FitEnd::Stopped) => self.give_back(table, claim.id).await,
            Err(FitEnd::Failed(reason)) => self.record_failed(table, claim.id, &reason).await,
        };
        if let Err(error) = recorded {
            tracing::error!(?table, id = claim.id, %error, "could not record how the fit ended");
        }
        match table {
            FitTable::Models => {
                self.model_progress
                    .write()
                    .unwrap_or_else(|e| e.into_inner())
                    .remove(&claim.id);
            }
            FitTable::PerceptionModels => {
                self.perception_progress
                    .write()
                    .unwrap_or_else(|e| e.into_inner())
                    .remove(&claim.id);
            }
        }
        drop(slot);
        // A slot is free again: look for the next queued fit now.
        self.wake_fit_worker();
    }

    /// Extends the lease of fit `id` every third of its length until it is
    /// aborted; raises `lost` and stops when the lease is no longer this instance's.
    async fn heartbeat_fit(self, table: FitTable, id: i64, lost: Cancel) {
        let lease = i64::from(self.limits.fit_lease_seconds);
        let every = Duration::from_millis(u64::from(self.limits.fit_lease_seconds) * 1000 / 3);
        loop {
            tokio::time::sleep(every).await;
            let extended = async {
                let mut tx = self.store.begin_row_locked().await?;
                let until = tx.now().plus_seconds(lease);
                let held = fit_status::heartbeat(&mut tx, table, id, &self.instance, until).await?;
                tx.commit().await?;
                StoreResult::Ok(held)
            }
            .await;
            match extended {
                Ok(true) => {}
                Ok(false) => {
                    lost.cancel();
                    return;
                }
                // A failed heartbeat is retried; the lease covers two more.
                Err(error) => tracing::warn!(?table, id, %error, "could not extend a fit's lease"),
            }
        }
    }

    /// Gives fit `id` back to the queue (shutdown).
    async fn give_back(&self, table: FitTable, id: i64) -> StoreResult<()> {
        let mut tx = self.store.begin_row_locked().await?;
        let now = tx.now();
        let released = fit_status::release(&mut tx, table, id, &self.instance, now).await?;
        tx.commit().await?;
        tracing::info!(
            ?table,
            id,
            released,
            "shutdown: the fit went back to the queue"
        );
        Ok(())
    }

    /// Records fit `id` failed with `reason`, while this instance holds it.
    async fn record_failed(&self, table: FitTable, id: i64, reason: &str) -> StoreResult<()> {
        tracing::warn!(?table, id, %reason, "fit failed");
        let mut tx = self.store.begin_write().await?;
        let now = tx.now();
        fit_status::set_failed(&mut tx, table, id, &self.instance, reason, now).await?;
        tx.commit().await
    }
}
