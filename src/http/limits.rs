//! Request limits beyond body sizes: a per-client token-bucket rate limit and a
//! request timeout, both answering problem+json.

use std::collections::HashMap;
use std::net::IpAddr;
use std::sync::Mutex;
use std::time::{Duration, Instant};

use axum::extract::{Request, State};
use axum::http::{header, HeaderValue, StatusCode};
use axum::middleware::Next;
use axum::response::{IntoResponse, Response};

use super::Problem;

/// A token-bucket rate limit: `per_second` requests on average, bursts of `burst`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RateLimit {
    /// Refill rate in requests per second (positive and finite).
    pub per_second: f64,
    /// Bucket size: requests allowed at once after a quiet period (at least 1).
    pub burst: u32,
}

/// Whose bucket a request takes from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Client {
    /// The holder of a valid token (by token id, one-to-one with its hash).
    Token(i64),
    /// A client without a valid token, by its IP address.
    Address(IpAddr),
}

#[derive(Debug, Clone, Copy)]
struct Bucket {
    level: f64,
    at: Instant,
}

/// Token buckets per [`Client`], created full on a client's first request.
#[derive(Debug)]
pub struct RateLimiter {
    limit: RateLimit,
    buckets: Mutex<HashMap<Client, Bucket>>,
}

/// Above this many buckets, full ones (clients quiet long enough) are dropped.
const PRUNE_ABOVE: usize = 10_000;

impl RateLimiter {
    /// A limiter with every bucket following `limit`.
    pub fn new(limit: RateLimit) -> RateLimiter {
        RateLimiter {
            limit,
            buckets: Mutex::new(HashMap::new()),
        }
    }

    /// The limit it enforces.
    pub fn limit(&self) -> RateLimit {
        self.limit
    }

    /// Takes one request from `client`'s bucket at time `now`; when the bucket is
    /// empty, `Err` holds the whole seconds until it holds a request again.
    pub fn take(&self, client: Client, now: Instant) -> Result<(), u64> {
        let RateLimit { per_second, burst } = self.limit;
        let burst = f64::from(burst.max(1));
        let mut buckets = self.buckets.lock().unwrap_or_else(|e| e.into_inner());
        if buckets.len() > PRUNE_ABOVE {
            buckets.retain(|_, b| {
                b.level + now.saturating_duration_since(b.at).as_secs_f64() * per_second < burst
            });
        }
        let bucket = buckets.entry(client).or_insert(Bucket {
            level: burst,
            at: now,
        });
        let refill = now.saturating_duration_since(bucket.at).as_secs_f64() * per_second;
        bucket.level = (bucket.level + refill).min(burst);
        bucket.at = now;
        if bucket.level >= 1.0 {
            bucket.level -= 1.0;
            Ok(())
        } else {
            Err((((1.0 - bucket.level) / per_second).ceil() as u64).max(1))
        }
    }
}

/// The 429 answer, with `Retry-After` in seconds.
pub fn too_many_requests(limit: RateLimit, retry_after: u64) -> Response {
    let mut response = Problem::new(
        StatusCode::TOO_MANY_REQUESTS,
        "rate-limited",
        format!(
            "over the rate limit of {} requests per second (bursts of {}); retry after {retry_after} s",
            limit.per_second, limit.burst
        ),
    )
    .into_response();
    response
        .headers_mut()
        .insert(header::RETRY_AFTER, HeaderValue::from(retry_after));
    response
}

/// Middleware: answers 503 problem+json with `Retry-After: 1` when the request,
/// body upload included, is not answered within the timeout. The abandoned
/// handler is dropped, so a transaction it had not committed rolls back.
pub async fn timeout(State(limit): State<Duration>, request: Request, next: Next) -> Response {
    match tokio::time::timeout(limit, next.run(request)).await {
        Ok(response) => response,
        Err(_) => {
            tracing::warn!(ms = limit.as_millis() as u64, "request timed out");
            let mut response = Problem::new(
                StatusCode::SERVICE_UNAVAILABLE,
                "timeout",
                format!(
                    "the request was not answered within {} ms; it may or may not have taken effect, repeat it (tells are idempotent)",
                    limit.as_millis()
                ),
            )
            .into_response();
            response
                .headers_mut()
                .insert(header::RETRY_AFTER, HeaderValue::from_static("1"));
            response
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_bucket_empties_after_its_burst_and_refills_at_its_rate() {
        let limiter = RateLimiter::new(RateLimit {
            per_second: 2.0,
            burst: 3,
        });
        let a = Client::Token(1);
        let b = Client::Address(IpAddr::from([127, 0, 0, 1]));
        let t0 = Instant::now();
        for _ in 0..3 {
            assert_eq!(limiter.take(a, t0), Ok(()));
        }
        assert_eq!(limiter.take(a, t0), Err(1));
        // Another client has its own bucket.
        assert_eq!(limiter.take(b, t0), Ok(()));
        // Half a second refills one request at 2/s, and no more than the burst ever.
        assert_eq!(limiter.take(a, t0 + Duration::from_millis(500)), Ok(()));
        assert_eq!(limiter.take(a, t0 + Duration::from_millis(500)), Err(1));
        let later = t0 + Duration::from_secs(60);
        for _ in 0..3 {
            assert_eq!(limiter.take(a, later), Ok(()));
        }
        assert!(limiter.take(a, later).is_err());
    }

    #[test]
    fn retry_after_counts_whole_seconds_until_the_next_request() {
        let limiter = RateLimiter::new(RateLimit {
            per_second: 0.25,
            burst: 1,
        });
        let c = Client::Token(7);
        let t0 = Instant::now();
        assert_eq!(limiter.take(c, t0), Ok(()));
        assert_eq!(limiter.take(c, t0), Err(4));
        assert_eq!(limiter.take(c, t0 + Duration::from_secs(3)), Err(1));
        assert_eq!(limiter.take(c, t0 + Duration::from_secs(4)), Ok(()));
    }
}
