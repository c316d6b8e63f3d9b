//! `apprentice serve`: open the store, start the reaper, serve HTTP until a
//! signal, then finish in-flight requests, checkpoint the WAL and exit.

use std::future::Future;
use std::io::Write;
use std::net::SocketAddr;
use std::sync::Arc;
use std::time::Duration;

use tokio::net::TcpListener;
use tokio::sync::watch;

use crate::config::{DurabilityFlag, ServeConfig};
use crate::http::auth::Guard;
use crate::http::limits::{RateLimit, RateLimiter};
use crate::http::{self, BodyLimits};
use crate::service::auth::Authenticator;
use crate::service::{App, Limits, Metrics};
use crate::store::{Durability, Store};

/// Runs the server with `config` until SIGINT or SIGTERM.
pub async fn serve(config: ServeConfig) -> anyhow::Result<()> {
    serve_until(config, shutdown_signal(), |address| {
        // A machine-readable line for scripts and tests that bind port 0.
        println!("apprentice listening on http://{address}");
        std::io::stdout().flush()?;
        Ok(())
    })
    .await
}

/// Runs the server with `config`, calls `on_listening` with the bound address
/// once it accepts connections, and shuts down gracefully when `shutdown`
/// resolves: in-flight requests finish, the lease reaper stops, the WAL is
/// checkpointed.
pub async fn serve_until(
    config: ServeConfig,
    shutdown: impl Future<Output = ()> + Send + 'static,
    on_listening: impl FnOnce(SocketAddr) -> anyhow::Result<()>,
) -> anyhow::Result<()> {
    let durability = match config.durability {
        DurabilityFlag::Full => Durability::Full,
        DurabilityFlag::Normal => Durability::Normal,
    };
    let store = Store::open(&config.db, config.read_connections, durability).await?;
    let app = App::new(
        store.clone(),
        Arc::new(Metrics::default()),
        Limits {
            default_lease_seconds: config.lease_seconds,
            concurrent_fits: config.concurrent_fits,
            fit_lease_seconds: config.fit_lease_seconds,
            budget: config.budget(),
        },
    );
    app.recover_fits().await?;
    let fit_worker = tokio::spawn(app.clone().run_fit_worker());
    let listener = TcpListener::bind(&config.bind).await?;
    let address = listener.local_addr()?;
    tracing::info!(%address, db = %config.db, "apprentice listening");

    let (stop_tx, stop_rx) = watch::channel(false);
    let reaper = tokio::spawn(reap_leases(
        app.clone(),
        Duration::from_millis(config.reaper_interval_ms.max(10)),
        stop_rx.clone(),
    ));
    let authenticator = Arc::new(Authenticator::new(
        store.clone(),
        Duration::from_millis(config.auth_cache_ms),
    ));
    // Reads the tokens table once now, which logs whether authentication is on.
    authenticator.active_tokens().await?;
    let rate_limiter = config.rate_limit_per_second.map(|per_second| {
        let limit = RateLimit {
            per_second,
            burst: config
                .rate_limit_burst
                .unwrap_or(per_second.ceil().min(f64::from(u32::MAX)) as u32)
                .max(1),
        };
        tracing::info!(per_second, burst = limit.burst, "rate limit on");
        Arc::new(RateLimiter::new(limit))
    });
    let fits = app.clone();
    let router = http::router(
        app,
        BodyLimits {
            default: config.body_limit,
            demonstrations: config.demonstration_body_limit,
        },
        Guard {
            authenticator,
            rate_limiter,
        },
        (config.request_timeout_ms > 0).then_some(Duration::from_millis(config.request_timeout_ms)),
        config.fault_injection,
    );
    on_listening(address)?;
    // Graceful shutdown stops accepting, lets every in-flight request run to
    // its response (so its transaction commits), then returns.
    axum::serve(
        listener,
        router.into_make_service_with_connect_info::<SocketAddr>(),
    )
    .with_graceful_shutdown(shutdown)
    .await?;
    tracing::info!("shutting down: in-flight requests finished");
    fits.stop_fits().await;
    fit_worker.await?;
    tracing::info!("fits stopped: the ones in flight went back to the queue");
    stop_tx.send_replace(true);
    reaper.await?;
    store.close().await;
    tracing::info!("database closed");
    Ok(())
}

/// Expires lapsed leases, and refreshes the trials table's planner statistics
/// when due (PostgreSQL), every `interval` until told to stop.
async fn reap_leases(app: App, interval: Duration, mut stop: watch::Receiver<bool>) {
    let mut ticker = tokio::time::interval(interval);
    ticker.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
    loop {
        tokio::select! {
            _ = ticker.tick() => {
                if let Err(error) = app.expire_lapsed_leases().await {
                    tracing::warn!(%error, "lease reaper failed; retrying next tick");
                }
                if let Err(error) = app.refresh_statistics().await {
                    tracing::warn!(%error, "statistics refresh failed; retrying next tick");
                }
            }
            _ = stop.changed() => return,
        }
    }
}

/// Resolves on SIGINT (Ctrl-C) or SIGTERM.
async fn shutdown_signal() {
    let interrupt = async {
        if let Err(error) = tokio::signal::ctrl_c().await {
            tracing::warn!(%error, "cannot listen for Ctrl-C");
            std::future::pending::<()>().await;
        }
    };
    #[cfg(unix)]
    let terminate = async {
        match tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate()) {
            Ok(mut signal) => {
                signal.recv().await;
            }
            Err(error) => {
                tracing::warn!(%error, "cannot listen for SIGTERM");
                std::future::pending::<()>().await;
            }
        }
    };
    #[cfg(not(unix))]
    let terminate = std::future::pending::<()>();
    tokio::select! {
        _ = interrupt => tracing::info!("SIGINT received"),
        _ = terminate => tracing::info!("SIGTERM received"),
    }
}
