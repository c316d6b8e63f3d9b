//! Use cases: the operations of the API, owning transactions and validation.
//!
//! Each public method of [`App`] is one use case. Reads go to the read pool; every
//! change runs in one write transaction on the writer connection, so a request
//! either changes everything it should or nothing at all.

pub mod auth;
pub mod dashboard;
mod fit_queue;
pub mod metrics;
mod model_based;
mod models;
mod motion;
mod perception;
mod runs;
mod shared;
mod spaces;
mod surrogate;
mod tasks;
mod trials;
mod validate;

use std::collections::HashMap;
use std::sync::{Arc, RwLock};

pub use metrics::Metrics;
pub use validate::FieldErrors;

use crate::api::FieldError;
use crate::core::budget::{Budget, Cancel, Cancelled};
use crate::core::optimizer::{self, OptimizerState};
use crate::store::{self, Store, StoreError};
use metrics::PanicSite;

/// Limits of the service, from the configuration.
#[derive(Debug, Clone, Copy)]
pub struct Limits {
    /// Default lease of a trial in seconds when a run does not set one.
    pub default_lease_seconds: u32,
    /// Fits (latent and perception models) this instance runs at once; more wait `queued`.
    pub concurrent_fits: usize,
    /// The lease of a claimed fit in seconds: its instance extends it every
    /// third of it, and any instance re-queues the fit once it lapses.
    pub fit_lease_seconds: u32,
    /// What one step (a run's creation, ask or update, a fit, a decode) may cost.
    pub budget: Budget,
}

impl Default for Limits {
    fn default() -> Self {
        Limits {
            default_lease_seconds: 300,
            concurrent_fits: 1,
            fit_lease_seconds: fit_queue::DEFAULT_FIT_LEASE_SECONDS,
            budget: Budget::default(),
        }
    }
}

/// The application: the store, metrics and limits every use case needs.
#[derive(Debug, Clone)]
pub struct App {
    store: Store,
    metrics: Arc<Metrics>,
    limits: Limits,
    run_specs: Arc<RwLock<HashMap<i64, Arc<RunSpec>>>>,
    states: Arc<RwLock<HashMap<i64, CachedState>>>,
    /// The number each run's next ask is expected to take, by run id.
    positions: Arc<std::sync::Mutex<HashMap<i64, ExpectedNumber>>>,
    /// Progress of latent-model fits in flight, by model id.
    model_progress: Arc<RwLock<HashMap<i64, models::FitProgress>>>,
    /// Fitted latent models, decoded once, by model id.
    latent_models: Arc<RwLock<HashMap<i64, Arc<models::StoredModel>>>>,
    /// Progress of perception fits in flight, by perception model id.
    perception_progress: Arc<RwLock<HashMap<i64, crate::api::PerceptionProgress>>>,
    /// Fitted perception models, decoded once, by id.
    perception_models: Arc<RwLock<HashMap<i64, Arc<crate::core::perception::PerceptionModel>>>>,
    /// Concurrent latent-model fits allowed (each uses one core of the blocking pool).
    fit_slots: Arc<tokio::sync::Semaphore>,
    /// Raised at shutdown: fits in flight stop ([`App::stop_fits`]).
    stop_fits: Cancel,
    /// Wakes this instance's fit worker: a fit was queued here, or shutdown began.
    fit_wake: Arc<tokio::sync::Notify>,
    /// This instance's name as the owner of the fit leases it holds.
    instance: Arc<str>,
    /// The model-based optimisers' hooks, ask locks and background refits.
    model_based: Arc<model_based::ModelBasedRuns>,
}

/// A run's decoded optimiser state, the id of the snapshot it came from and
/// the store's rollback epoch before it was read ([`Store::rollback_epoch`]).
#[derive(Debug)]
struct CachedState {
    snapshot: i64,
    epoch: u64,
    state: Arc<OptimizerState>,
}

/// The number a run's next ask is expected to take: the one after this
/// process's last ask of the run, with the store's rollback epoch then. Only a
/// guess (another instance may have asked since, or the ask's group rolled
/// back): the insert that uses it checks it in its own statement
/// (`store::trials::insert_leased_at`), with the snapshot of `states`.
#[derive(Debug, Clone, Copy)]
struct ExpectedNumber {
    number: i64,
    epoch: u64,
    /// Asks left that read the position instead of guessing, after a guess
    /// missed (another instance asks the same run: most guesses would).
    paused_asks: u32,
}

/// How many asks of a run read their position after one guess of it missed.
const ASKS_WITHOUT_A_GUESS_AFTER_A_MISS: u32 = 16;

/// What never changes about a run after its creation: its task, seed and lease,
/// cached so the ask/tell path does not read them from the database every time.
#[derive(Debug)]
struct RunSpec {
    task: crate::api::Task,
    seed: u64,
    lease_seconds: u32,
    /// The hooks of a model-based optimiser; `None` for sampling optimisers.
    model: Option<Arc<dyn model_based::ModelBasedHooks>>,
    /// The space the run searches.
    space: spaces::RunSpace,
}

/// Why a use case did not succeed; `http` maps each to a problem+json response.
#[derive(Debug, thiserror::Error)]
pub enum ServiceError {
    /// The named resource does not exist.
    #[error("{0}")]
    NotFound(String),
    /// The request is well-formed JSON but its values are unusable.
    #[error("invalid request: {0:?}")]
    Validation(Vec<FieldError>),
    /// A field of the request is over its size limit (413).
    #[error("too large: {0:?}")]
    TooLarge(Vec<FieldError>),
    /// The request conflicts with the stored state.
    #[error("{0}")]
    Conflict(String),
    /// An invariant of the stored data is broken (a bug, never the client's fault).
    #[error("internal error: {0}")]
    Internal(String),
    /// The database failed.
    #[error(transparent)]
    Store(#[from] StoreError),
}

/// Result of a use case.
pub type ServiceResult<T> = Result<T, ServiceError>;

impl App {
    /// An application over an open store.
    pub fn new(store: Store, metrics: Arc<Metrics>, limits: Limits) -> App {
        App {
            store,
            metrics,
            limits,
            run_specs: Arc::default(),
            states: Arc::default(),
            positions: Arc::default(),
            model_progress: Arc::default(),
            latent_models: Arc::default(),
            perception_progress: Arc::default(),
            perception_models: Arc::default(),
            fit_slots: Arc::new(tokio::sync::Semaphore::new(limits.concurrent_fits.max(1))),
            stop_fits: Cancel::new(),
            fit_wake: Arc::default(),
            instance: fit_queue::instance_name().into(),
            model_based: Arc::default(),
        }
    }

    /// The metrics registry.
    pub fn metrics(&self) -> &Metrics {
        &self.metrics
    }

    /// The run's immutable spec (404 for an unknown run), from the cache when it can.
    async fn run_spec(&self, run_id: i64) -> ServiceResult<Arc<RunSpec>> {
        let cached = self
            .run_specs
            .read()
            .unwrap_or_else(|e| e.into_inner())
            .get(&run_id)
            .cloned();
        if let Some(spec) = cached {
            return Ok(spec);
        }
        let record = self.run_record(run_id).await?;
        let space = match record.space {
            crate::api::Space::Weights => spaces::RunSpace::Weights,
            crate::api::Space::Latent { model_id } => {
                spaces::RunSpace::Latent(self.stored_model(model_id).await?)
            }
        };
        let spec = Arc::new(RunSpec {
            space,
            task: self.task(record.task_id).await?,
            seed: record.seed,
            lease_seconds: record.lease_seconds,
            model: self.model_based.hooks_for(&record.optimizer_kind)?,
        });
        self.run_specs
            .write()
            .unwrap_or_else(|e| e.into_inner())
            .insert(run_id, spec.clone());
        Ok(spec)
    }

    /// The newest optimiser state of a run, read on `conn`. Decoded states are
    /// cached by snapshot id (snapshots never change), so asks and tells parse a
    /// run's state — for ES runs the whole covariance — once per generation, not
    /// once per request. Only states read from the database enter the cache.
    async fn optimizer_state(
        &self,
        conn: &mut store::Connection,
        run_id: i64,
    ) -> ServiceResult<Arc<OptimizerState>> {
        Ok(self.optimizer_snapshot(conn, run_id).await?.1)
    }

    /// [`App::optimizer_state`] with the id of its snapshot.
    async fn optimizer_snapshot(
        &self,
        conn: &mut store::Connection,
        run_id: i64,
    ) -> ServiceResult<(i64, Arc<OptimizerState>)> {
        // Taken before the reads: a rollback after them moves it, and the
        // entry cached below is then never trusted.
        let epoch = self.store.rollback_epoch();
        let id = store::optimizer_states::latest_id(conn, run_id).await?;
        self.snapshot_state(conn, run_id, id, epoch).await
    }

    /// Where the run's next ask is expected (see [`ExpectedNumber`]), with
    /// the state of its snapshot, unless guesses of the run are paused after a
    /// miss (this call then counts one paused ask).
    fn guessed_ask(
        &self,
        run_id: i64,
        epoch: u64,
    ) -> Option<(store::trials::AskPosition, Arc<OptimizerState>)> {
        let number = {
            let mut positions = self.positions.lock().unwrap_or_else(|e| e.into_inner());
            let expected = positions.get_mut(&run_id).filter(|p| p.epoch == epoch)?;
            if expected.paused_asks > 0 {
                expected.paused_asks -= 1;
                return None;
            }
            expected.number
        };
        let (snapshot, state) = self.newest_cached_state(run_id, epoch)?;
        let position = store::trials::AskPosition {
            number,
            snapshot: Some(snapshot),
        };
        Some((position, state))
    }

    /// Pauses the guesses of the run's next asks after one missed.
    fn missed_ask_guess(&self, run_id: i64) {
        let mut positions = self.positions.lock().unwrap_or_else(|e| e.into_inner());
        if let Some(expected) = positions.get_mut(&run_id) {
            expected.paused_asks = ASKS_WITHOUT_A_GUESS_AFTER_A_MISS;
        }
    }

    /// Records that the run's next ask is expected to take `number`, as
    /// written at rollback epoch `epoch`.
    fn expect_number(&self, run_id: i64, number: i64, epoch: u64) {
        let mut positions = self.positions.lock().unwrap_or_else(|e| e.into_inner());
        let paused_asks = positions.get(&run_id).map_or(0, |p| p.paused_asks);
        let expected = ExpectedNumber {
            number,
            epoch,
            paused_asks,
        };
        positions.insert(run_id, expected);
    }

    /// Caches `state` as the run's snapshot `snapshot`, read or written at
    /// rollback epoch `epoch` (an update's new state is cached as it is
    /// written, so neither the next ask nor tell reads it back).
    fn cache_state(&self, run_id: i64, snapshot: i64, epoch: u64, state: Arc<OptimizerState>) {
        let cached = CachedState {
            snapshot,
            epoch,
            state,
        };
        self.states
            .write()
            .unwrap_or_else(|e| e.into_inner())
            .insert(run_id, cached);
    }

    /// The run's cached snapshot id and state, if the cache holds them as read
    /// or written at rollback epoch `epoch`: the newest snapshot this process
    /// knows, a guess that the writes using it check.
    fn newest_cached_state(&self, run_id: i64, epoch: u64) -> Option<(i64, Arc<OptimizerState>)> {
        self.states
            .read()
            .unwrap_or_else(|e| e.into_inner())
            .get(&run_id)
            .filter(|cached| cached.epoch == epoch)
            .map(|cached| (cached.snapshot, cached.state.clone()))
    }

    /// The state of a run's snapshot `id` (the newest, read on `conn` after the
    /// store's rollback epoch was `epoch`), from the cache when it holds that
    /// snapshot. Read `epoch` just before `id`, and when `id` is read in a write
    /// transaction, inside it: rollbacks hold the writer, so none comes between.
    async fn snapshot_state(
        &self,
        conn: &mut store::Connection,
        run_id: i64,
        id: Option<i64>,
        epoch: u64,
    ) -> ServiceResult<(i64, Arc<OptimizerState>)> {
        let id = id.ok_or_else(|| {
            ServiceError::Internal(format!("run {run_id} has no optimiser state"))
        })?;
        if let Some((_, state)) = self
            .newest_cached_state(run_id, epoch)
            .filter(|(snapshot, _)| *snapshot == id)
        {
            return Ok((id, state));
        }
        let (version, json) = store::optimizer_states::get(conn, id)
            .await?
            .ok_or_else(|| ServiceError::Internal(format!("snapshot {id} vanished")))?;
        if version != optimizer::STATE_FORMAT_VERSION {
            return Err(ServiceError::Internal(format!(
                "run {run_id} has optimiser state format {version}, this server reads {}",
                optimizer::STATE_FORMAT_VERSION
            )));
        }
        let state: Arc<OptimizerState> =
            Arc::new(store::from_json("optimizer_states.state_json", &json)?);
        self.cache_state(run_id, id, epoch, state.clone());
        Ok((id, state))
    }

    /// True when the database answers and the schema is current.
    pub async fn is_ready(&self) -> bool {
        self.store.is_ready().await
    }
}

impl App {
    /// Runs CPU-bound work (acquisitions, updates, fits) on tokio's blocking
    /// pool, never on an async worker thread. A panic in it is counted and
    /// becomes an internal error (a 500 for the request).
    async fn on_blocking_pool<T: Send + 'static>(
        &self,
        what: &str,
        work: impl FnOnce() -> T + Send + 'static,
    ) -> ServiceResult<T> {
        self.cancellable_on_blocking_pool(what, move |_| Ok(work()))
            .await
    }

    /// [`App::on_blocking_pool`] for work that checks a cancellation flag: the
    /// flag is raised when this future is dropped before the work is done (its
    /// request timed out or its client left), and work that stops for it is
    /// counted in `apprentice_cancelled_steps_total`.
    async fn cancellable_on_blocking_pool<T: Send + 'static>(
        &self,
        what: &str,
        work: impl FnOnce(&Cancel) -> Result<T, Cancelled> + Send + 'static,
    ) -> ServiceResult<T> {
        let cancel = Cancel::new();
        let mut raise_on_drop = RaiseOnDrop(Some(cancel.clone()));
        let metrics = self.metrics.clone();
        let joined = tokio::task::spawn_blocking(move || {
            let outcome = work(&cancel);
            if outcome.is_err() {
                metrics.record_cancelled_step();
            }
            outcome
        })
        .await;
        raise_on_drop.0 = None;
        match joined {
            Ok(Ok(value)) => Ok(value),
            Ok(Err(Cancelled)) => Err(ServiceError::Internal(format!("{what} was cancelled"))),
            Err(e) => {
                if e.is_panic() {
                    self.metrics.record_panic(PanicSite::BlockingWork);
                }
                Err(ServiceError::Internal(format!("{what} panicked: {e}")))
            }
        }
    }
}

/// Where an injected fault panics (`--fault-injection`, for tests).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum FaultSite {
    /// In the request handler itself.
    Handler,
    /// In work on the blocking pool.
    BlockingWork,
}

impl App {
    /// Panics at `site`, as a bug there would (fault injection for tests).
    pub async fn injected_panic(&self, site: FaultSite) -> ServiceResult<()> {
        match site {
            FaultSite::Handler => panic!("injected fault in a handler"),
            FaultSite::BlockingWork => {
                self.on_blocking_pool::<()>("an injected fault", || {
                    panic!("injected fault in blocking work")
                })
                .await
            }
        }
    }

    /// Blocking work that runs until its request is gone (at most a minute),
    /// checking the cancellation flag as long updates do (fault injection for
    /// tests of request timeouts).
    pub async fn injected_stall(&self) -> ServiceResult<()> {
        self.cancellable_on_blocking_pool("an injected stall", |cancel| {
            let deadline = std::time::Instant::now() + std::time::Duration::from_secs(60);
            while std::time::Instant::now() < deadline {
                cancel.check()?;
                std::thread::sleep(std::time::Duration::from_millis(1));
            }
            Ok(())
        })
        .await
    }
}

/// Raises its flag when dropped while it still holds one: the future that
/// waited for the work was dropped before the work was done.
struct RaiseOnDrop(Option<Cancel>);

impl Drop for RaiseOnDrop {
    fn drop(&mut self) {
        if let Some(cancel) = self.0.take() {
            cancel.cancel();
        }
    }
}

/// Checks `?limit=` and `?after=` and returns (after, limit).
pub fn page_bounds(limit: Option<i64>, after: Option<i64>) -> ServiceResult<(i64, i64)> {
    let mut errors = FieldErrors::default();
    let limit = limit.unwrap_or(100);
    if !(1..=1000).contains(&limit) {
        errors.push("limit", "must be between 1 and 1000");
    }
    let after = after.unwrap_or(0);
    if after < 0 {
        errors.push("after", "must be a non-negative id");
    }
    errors.into_result()?;
    Ok((after, limit))
}

/// Builds a page from up to `limit + 1` fetched items.
fn page<T>(mut items: Vec<T>, limit: i64, id: impl Fn(&T) -> i64) -> crate::api::Page<T> {
    let next_after = if items.len() as i64 > limit {
        items.truncate(limit as usize);
        items.last().map(&id)
    } else {
        None
    };
    crate::api::Page { items, next_after }
}
