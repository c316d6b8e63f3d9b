//! Configuration: command-line flags with `APPRENTICE_*` environment fallbacks.

use std::path::PathBuf;

use clap::{Args, ValueEnum};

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
    /// SQLite database file (created and migrated if needed).
    #[arg(long, env = "APPRENTICE_DB", default_value = "apprentice.db")]
    pub db: PathBuf,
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
    /// How often the reaper expires lapsed leases, in milliseconds.
    #[arg(long, env = "APPRENTICE_REAPER_INTERVAL_MS", default_value_t = 1000)]
    pub reaper_interval_ms: u64,
    /// Default trial lease in seconds, for runs that do not set `lease_seconds`.
    #[arg(long, env = "APPRENTICE_LEASE_SECONDS", default_value_t = 300)]
    pub lease_seconds: u32,
    /// Latent-model fits that may run at once (each takes one core); later ones wait `queued`.
    #[arg(long, env = "APPRENTICE_CONCURRENT_FITS", default_value_t = 1)]
    pub concurrent_fits: usize,
    /// Body limit of every route but demonstration uploads, in bytes.
    #[arg(long, env = "APPRENTICE_BODY_LIMIT", default_value_t = 1 << 20)]
    pub body_limit: usize,
    /// Body limit of demonstration uploads, in bytes.
    #[arg(long, env = "APPRENTICE_DEMONSTRATION_BODY_LIMIT", default_value_t = 64 << 20)]
    pub demonstration_body_limit: usize,
}
