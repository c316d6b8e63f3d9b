//! Configuration: command-line flags with `APPRENTICE_*` environment fallbacks.

use std::path::PathBuf;

use clap::{Args, Parser, Subcommand, ValueEnum};

use crate::core::budget::Budget;
use crate::store::Location;

/// `--durability`: when a commit is acknowledged.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum DurabilityFlag {
    /// fsync every commit (survives power loss).
    Full,
    /// fsync at checkpoints only (survives process crashes, not power loss).
    Normal,
}

/// Settings of `apprentice serve`.
#[derive(Debug, Clone, Args)]
pub struct ServeConfig {
    /// Address to listen on (port 0 picks a free port; the bound address is printed).
    #[arg(long, env = "APPRENTICE_BIND", default_value = "127.0.0.1:8080")]
    pub bind: String,
    /// Database: a SQLite file (created and migrated if needed) or a
    /// `postgres://user:password@host/database` URL (migrated if needed).
    #[arg(long, env = "APPRENTICE_DB", default_value = "apprentice.db")]
    pub db: Location,
    /// `full` fsyncs every commit before acknowledging it; `normal` survives process
    /// crashes but may lose the last commits on power loss.
    #[arg(
        long,
        env = "APPRENTICE_DURABILITY",
        value_enum,
        default_value = "full"
    )]
    pub durability: DurabilityFlag,
    /// Read connections in the pool (writes use one dedicated connection).
    #[arg(long, env = "APPRENTICE_READ_CONNECTIONS", default_value_t = 4)]
    pub read_connections: u32,
    /// How often the reaper expires lapsed leases (and, on PostgreSQL, checks
    /// whether the trials table's planner statistics are due), in milliseconds.
    #[arg(long, env = "APPRENTICE_REAPER_INTERVAL_MS", default_value_t = 1000)]
    pub reaper_interval_ms: u64,
    /// Default trial lease in seconds, for runs that do not set `lease_seconds`.
    #[arg(long, env = "APPRENTICE_LEASE_SECONDS", default_value_t = 300)]
    pub lease_seconds: u32,
    /// Latent-model fits that may run at once (each takes one core); later ones wait `queued`.
    #[arg(long, env = "APPRENTICE_CONCURRENT_FITS", default_value_t = 1)]
    pub concurrent_fits: usize,
    /// The lease of a fit an instance claimed, in seconds: extended while it
    /// fits; once it lapses (its instance was killed) any instance retries the fit.
    #[arg(long, env = "APPRENTICE_FIT_LEASE_SECONDS", default_value_t = 30, value_parser = clap::value_parser!(u32).range(3..=86_400))]
    pub fit_lease_seconds: u32,
    /// Body limit of every route but demonstration uploads, in bytes.
    #[arg(long, env = "APPRENTICE_BODY_LIMIT", default_value_t = 1 << 20)]
    pub body_limit: usize,
    /// Body limit of demonstration uploads, in bytes.
    #[arg(long, env = "APPRENTICE_DEMONSTRATION_BODY_LIMIT", default_value_t = 64 << 20)]
    pub demonstration_body_limit: usize,
    /// Request timeout in milliseconds, body upload included (503 problem+json
    /// after it); 0 disables it.
    #[arg(long, env = "APPRENTICE_REQUEST_TIMEOUT_MS", default_value_t = 30_000)]
    pub request_timeout_ms: u64,
    /// Rate limit of `/v1` requests per token (per client IP for requests without
    /// a valid token), in requests per second; off when not set.
    #[arg(long, env = "APPRENTICE_RATE_LIMIT_PER_SECOND", value_parser = positive_number)]
    pub rate_limit_per_second: Option<f64>,
    /// Burst of the rate limit: requests allowed at once after a quiet period
    /// (default: the per-second rate rounded up).
    #[arg(
        long,
        env = "APPRENTICE_RATE_LIMIT_BURST",
        requires = "rate_limit_per_second",
        value_parser = clap::value_parser!(u32).range(1..)
    )]
    pub rate_limit_burst: Option<u32>,
    /// Working memory one step (a run's creation, ask or update, a latent fit, a
    /// decode) may need, in bytes; larger requests are refused with 422.
    #[arg(long, env = "APPRENTICE_MAX_MEMORY_BYTES", default_value_t = Budget::default().memory_bytes, value_parser = clap::value_parser!(u64).range(1..))]
    pub max_memory_bytes: u64,
    /// Stored size one optimiser state, latent model or decoded trajectory may
    /// take, in bytes (24 bytes per stored number); larger requests get 422.
    #[arg(long, env = "APPRENTICE_MAX_STATE_BYTES", default_value_t = Budget::default().state_bytes, value_parser = clap::value_parser!(u64).range(1..))]
    pub max_state_bytes: u64,
    /// Estimated time one request step may take, in seconds at the reference
    /// 1 GFLOP/s; larger requests get 422.
    #[arg(long, env = "APPRENTICE_MAX_STEP_SECONDS", default_value_t = Budget::default().step_seconds, value_parser = positive_number)]
    pub max_step_seconds: f64,
    /// Estimated time one whole latent fit or refit may take, in seconds at the
    /// reference 1 GFLOP/s; larger requests get 422.
    #[arg(long, env = "APPRENTICE_MAX_FIT_SECONDS", default_value_t = Budget::default().fit_seconds, value_parser = positive_number)]
    pub max_fit_seconds: f64,
    /// Mounts `POST /v1/faults/panic/{handler|blocking}`, which panic on purpose,
    /// and `POST /v1/faults/stall`, blocking work that runs until its request
    /// times out (for black-box tests; never in production).
    #[arg(long, env = "APPRENTICE_FAULT_INJECTION", hide = true)]
    pub fault_injection: bool,
    /// How long the active tokens are cached before the table is read again, in
    /// milliseconds (so a revocation takes effect within it); 0 reads it on every request.
    #[arg(long, env = "APPRENTICE_AUTH_CACHE_MS", default_value_t = 1000)]
    pub auth_cache_ms: u64,
}

impl ServeConfig {
    /// The resource budget of one step, from the `--max-*` flags.
    pub fn budget(&self) -> Budget {
        Budget {
            memory_bytes: self.max_memory_bytes,
            state_bytes: self.max_state_bytes,
            step_seconds: self.max_step_seconds,
            fit_seconds: self.max_fit_seconds,
        }
    }

    /// The defaults (with any `APPRENTICE_*` environment overrides) listening
    /// on `bind` with the database file `db`.
    pub fn for_database(bind: &str, db: &std::path::Path) -> anyhow::Result<ServeConfig> {
        /// `ServeConfig` as a whole command line, to apply clap's defaults.
        #[derive(Parser)]
        struct Serve {
            #[command(flatten)]
            config: ServeConfig,
        }
        let db = db
            .to_str()
            .ok_or_else(|| anyhow::anyhow!("database path {} is not UTF-8", db.display()))?;
        Ok(Serve::try_parse_from(["serve", "--bind", bind, "--db", db])?.config)
    }
}

fn positive_number(text: &str) -> Result<f64, String> {
    match text.parse::<f64>() {
        Ok(rate) if rate.is_finite() && rate > 0.0 => Ok(rate),
        _ => Err(format!("{text:?} is not a positive number")),
    }
}

/// `--role` of `apprentice token create`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum RoleFlag {
    /// Everything: also create tasks, demonstrations, models and runs.
    Admin,
    /// Read, and ask/tell/heartbeat/fail.
    Worker,
}

/// `apprentice token ...`: manage bearer tokens in a database file.
#[derive(Debug, Clone, Subcommand)]
pub enum TokenCommand {
    /// Create a token and print it (once: only its hash is stored).
    Create {
        /// What the token may do.
        #[arg(long, value_enum)]
        role: RoleFlag,
        /// Limit a worker token to this run.
        #[arg(long)]
        run: Option<i64>,
        /// A label, e.g. the machine the token is for.
        #[arg(long)]
        name: Option<String>,
        /// Database: a SQLite file (created and migrated if needed) or a `postgres://` URL.
        #[arg(long, env = "APPRENTICE_DB", default_value = "apprentice.db")]
        db: Location,
    },
    /// List the tokens (ids, roles, scopes, names; never the tokens).
    List {
        /// Database: a SQLite file or a `postgres://` URL.
        #[arg(long, env = "APPRENTICE_DB", default_value = "apprentice.db")]
        db: Location,
    },
    /// Revoke a token by id.
    Revoke {
        /// The token's id, as printed by `create` and `list`.
        id: i64,
        /// Database: a SQLite file or a `postgres://` URL.
        #[arg(long, env = "APPRENTICE_DB", default_value = "apprentice.db")]
        db: Location,
    },
}

/// Settings of `apprentice copy`.
#[derive(Debug, Clone, Args)]
pub struct CopyConfig {
    /// The database to copy: a SQLite file or a `postgres://` URL. It is only
    /// read (one consistent snapshot) and must have this binary's migrations.
    #[arg(long)]
    pub from: Location,
    /// The new database: a SQLite file (created if missing) or a `postgres://`
    /// URL (migrated if needed). It must hold no rows.
    #[arg(long)]
    pub to: Location,
}

/// Settings of `apprentice demo`.
#[derive(Debug, Clone, Args)]
pub struct DemoConfig {
    /// Simulated task (`apprentice-sim tasks` lists them).
    #[arg(default_value = "feeding")]
    pub task: String,
    /// Optimizer kind (default: `bo-ucb` on a c-GPLVM for feeding, shoe and
    /// reaching, `creps` for tetherball, `ccmaes` for the benchmark functions).
    #[arg(long)]
    pub optimizer: Option<String>,
    /// Latent model to fit and search in, `KIND:Q` (`none` for weight space).
    #[arg(long)]
    pub latent: Option<String>,
    /// Demonstrations to upload (default: per task).
    #[arg(long)]
    pub demos: Option<usize>,
    /// Episodes to run (default: 60 for `bo-ucb`, 400 otherwise).
    #[arg(long)]
    pub episodes: Option<usize>,
    /// Seed of the task, demonstrations, run and contexts.
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// Directory for the new database and the plots (must not hold a
    /// database yet; default: `apprentice-demo-TASK-UNIXTIME` here).
    #[arg(long)]
    pub dir: Option<PathBuf>,
    /// The `apprentice-sim` binary (default: beside `apprentice`, else on PATH).
    #[arg(long, env = "APPRENTICE_SIM")]
    pub sim: Option<PathBuf>,
    /// Keep serving (the dashboard and the API) after the experiment, until Ctrl-C.
    #[arg(long)]
    pub keep_serving: bool,
}
