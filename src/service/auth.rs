//! Bearer tokens: creation, listing and revocation (the `apprentice token`
//! commands) and the [`Authenticator`] that identifies the token of a request.
//!
//! A token is `apt_` followed by 32 random bytes from the operating system in
//! hex. Only its SHA-256 is stored. While at least one token is not revoked,
//! every `/v1` request must carry one; with none, the API is open.
//!
//! The authenticator keeps the active tokens in memory and reloads them from the
//! database when its copy is older than the cache lifetime (`--auth-cache-ms`),
//! so tokens created or revoked by another process take effect within that time.
//! A presented token is hashed and compared with every active hash in constant
//! time, without stopping at a match.

use std::sync::{Arc, RwLock};
use std::time::{Duration, Instant};

use sha2::{Digest, Sha256};
use subtle::{ConditionallySelectable, ConstantTimeEq};

use super::{ServiceError, ServiceResult};
use crate::store::tokens::{self, NewTokenRecord, TokenRecord};
use crate::store::{runs, Store, Timestamp};

/// What a token may do.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Role {
    /// Everything, including creating tasks, demonstrations, models and runs.
    Admin,
    /// Reads, and ask/tell/heartbeat/fail.
    Worker,
}

impl Role {
    /// The stored form, `admin` or `worker`.
    pub fn as_str(self) -> &'static str {
        match self {
            Role::Admin => "admin",
            Role::Worker => "worker",
        }
    }

    fn parse(text: &str) -> Option<Role> {
        match text {
            "admin" => Some(Role::Admin),
            "worker" => Some(Role::Worker),
            _ => None,
        }
    }
}

/// The run a worker token is limited to.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct RunScope {
    /// The run.
    pub run_id: i64,
    /// The run's task (`None` only if the run vanished since the tokens were read).
    pub task_id: Option<i64>,
}

/// The holder of a valid token.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Principal {
    /// Token id.
    pub token_id: i64,
    /// What the token may do.
    pub role: Role,
    /// The run the token is limited to, if any.
    pub scope: Option<RunScope>,
}

/// Who sent a request, as far as tokens tell.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Identity {
    /// No token is active: authentication is off.
    Open,
    /// Tokens are active and the request carried none.
    Missing,
    /// Tokens are active and the request's token is none of them.
    Unknown,
    /// A valid token.
    Token(Principal),
}

#[derive(Debug)]
struct Entry {
    hash: [u8; 32],
    principal: Principal,
}

#[derive(Debug)]
struct Snapshot {
    loaded_at: Instant,
    entries: Vec<Entry>,
}

/// Identifies the token of a request against the active tokens of the database.
#[derive(Debug)]
pub struct Authenticator {
    store: Store,
    cache_for: Duration,
    snapshot: RwLock<Option<Arc<Snapshot>>>,
    reload: tokio::sync::Mutex<()>,
}

impl Authenticator {
    /// An authenticator that re-reads the tokens table when its copy is older
    /// than `cache_for` (zero: on every request).
    pub fn new(store: Store, cache_for: Duration) -> Authenticator {
        Authenticator {
            store,
            cache_for,
            snapshot: RwLock::new(None),
            reload: tokio::sync::Mutex::new(()),
        }
    }

    /// The number of active tokens (reading the table if the cached copy is stale).
    pub async fn active_tokens(&self) -> ServiceResult<usize> {
        Ok(self.current().await?.entries.len())
    }

    /// Who presents `bearer` (the token of the `Authorization` header, if any).
    pub async fn identify(&self, bearer: Option<&str>) -> ServiceResult<Identity> {
        let snapshot = self.current().await?;
        if snapshot.entries.is_empty() {
            return Ok(Identity::Open);
        }
        let Some(token) = bearer else {
            return Ok(Identity::Missing);
        };
        let presented = hash(token);
        // Every entry is compared, in constant time, and the match selected
        // without a branch: the time does not depend on which entry matches.
        let mut found = u64::MAX;
        for (index, entry) in snapshot.entries.iter().enumerate() {
            found.conditional_assign(&(index as u64), entry.hash[..].ct_eq(&presented[..]));
        }
        Ok(match snapshot.entries.get(found as usize) {
            Some(entry) => Identity::Token(entry.principal),
            None => Identity::Unknown,
        })
    }

    /// The principal of the active token `token_id` (`None` once it is revoked):
    /// how a dashboard session, which remembers the token's id and not the
    /// token, stays valid exactly as long as its token.
    pub async fn active_principal(&self, token_id: i64) -> ServiceResult<Option<Principal>> {
        Ok(self
            .current()
            .await?
            .entries
            .iter()
            .find(|e| e.principal.token_id == token_id)
            .map(|e| e.principal))
    }

    /// The cached tokens, reloaded first when older than the cache lifetime.
    async fn current(&self) -> ServiceResult<Arc<Snapshot>> {
        if let Some(snapshot) = self.fresh() {
            return Ok(snapshot);
        }
        // One reload at a time; requests that waited for it use its result.
        let _reloading = self.reload.lock().await;
        if let Some(snapshot) = self.fresh() {
            return Ok(snapshot);
        }
        let snapshot = Arc::new(self.load().await?);
        let previous = self
            .snapshot
            .write()
            .unwrap_or_else(|e| e.into_inner())
            .replace(snapshot.clone());
        let before = previous.map(|p| p.entries.len());
        if before != Some(snapshot.entries.len()) {
            tracing::info!(
                active = snapshot.entries.len(),
                "tokens loaded: authentication {}",
                if snapshot.entries.is_empty() {
                    "off (no active token)"
                } else {
                    "on"
                }
            );
        }
        Ok(snapshot)
    }

    fn fresh(&self) -> Option<Arc<Snapshot>> {
        self.snapshot
            .read()
            .unwrap_or_else(|e| e.into_inner())
            .as_ref()
            .filter(|s| s.loaded_at.elapsed() < self.cache_for)
            .cloned()
    }

    async fn load(&self) -> ServiceResult<Snapshot> {
        let loaded_at = Instant::now();
        let rows = tokens::active(&mut *self.store.read().await?).await?;
        let entries = rows
            .into_iter()
            .map(|row| {
                let role = Role::parse(&row.role).ok_or_else(|| {
                    ServiceError::Internal(format!("token {} has role {:?}", row.id, row.role))
                })?;
                let hash = parse_hash(&row.hash).ok_or_else(|| {
                    ServiceError::Internal(format!("token {} has a malformed hash", row.id))
                })?;
                Ok(Entry {
                    hash,
                    principal: Principal {
                        token_id: row.id,
                        role,
                        scope: row.run_id.map(|run_id| RunScope {
                            run_id,
                            task_id: row.task_id,
                        }),
                    },
                })
            })
            .collect::<ServiceResult<Vec<_>>>()?;
        Ok(Snapshot { loaded_at, entries })
    }
}

/// A token just created: shown once, never stored.
#[derive(Debug, Clone)]
pub struct CreatedToken {
    /// Its id, for `apprentice token revoke`.
    pub id: i64,
    /// The bearer token itself.
    pub token: String,
}

/// Creates a token with `role`, optionally limited to run `run_id` (workers only)
/// and labelled `name`; stores its hash and returns the token.
pub async fn create_token(
    store: &Store,
    role: Role,
    run_id: Option<i64>,
    name: Option<&str>,
) -> ServiceResult<CreatedToken> {
    let mut errors = super::FieldErrors::default();
    if run_id.is_some() && role == Role::Admin {
        errors.push("run", "only worker tokens can be limited to a run");
    }
    if name.is_some_and(|n| n.is_empty() || n.chars().count() > 200) {
        errors.push("name", "must be 1 to 200 characters");
    }
    errors.into_result()?;
    let token = generate()?;
    let hash = hex(&hash(&token));
    let mut tx = store.begin_write().await?;
    if let Some(run_id) = run_id {
        if runs::get(&mut tx, run_id).await?.is_none() {
            return Err(ServiceError::NotFound(format!("no run {run_id}")));
        }
    }
    let record = NewTokenRecord {
        hash: &hash,
        role: role.as_str(),
        run_id,
        name,
    };
    let id = tokens::insert(&mut tx, &record, Timestamp::now()).await?;
    tx.commit().await?;
    Ok(CreatedToken { id, token })
}

/// Every token, revoked ones included (without hashes).
pub async fn list_tokens(store: &Store) -> ServiceResult<Vec<TokenRecord>> {
    Ok(tokens::list(&mut *store.read().await?).await?)
}

/// Revokes token `id`; false when it was revoked already (404 when there is none).
pub async fn revoke_token(store: &Store, id: i64) -> ServiceResult<bool> {
    let mut tx = store.begin_write().await?;
    let revoked = tokens::revoke(&mut tx, id, Timestamp::now())
        .await?
        .ok_or_else(|| ServiceError::NotFound(format!("no token {id}")))?;
    tx.commit().await?;
    Ok(revoked)
}

/// A new token: `apt_` and 32 bytes from the operating system's generator in hex.
fn generate() -> ServiceResult<String> {
    let mut bytes = [0u8; 32];
    getrandom::fill(&mut bytes)
        .map_err(|e| ServiceError::Internal(format!("no randomness from the OS: {e}")))?;
    Ok(format!("apt_{}", hex(&bytes)))
}

/// SHA-256 of a token.
fn hash(token: &str) -> [u8; 32] {
    Sha256::digest(token.as_bytes()).into()
}

fn hex(bytes: &[u8]) -> String {
    bytes.iter().map(|b| format!("{b:02x}")).collect()
}

fn parse_hash(text: &str) -> Option<[u8; 32]> {
    if text.len() != 64 || !text.is_ascii() {
        return None;
    }
    let mut hash = [0u8; 32];
    for (i, byte) in hash.iter_mut().enumerate() {
        *byte = u8::from_str_radix(&text[2 * i..2 * i + 2], 16).ok()?;
    }
    Some(hash)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::store::test_support::fresh_store;

    #[test]
    fn tokens_are_random_and_hashes_round_trip() {
        let a = generate().unwrap();
        let b = generate().unwrap();
        assert_ne!(a, b);
        assert!(a.starts_with("apt_") && a.len() == 4 + 64, "{a}");
        let h = hash(&a);
        assert_eq!(parse_hash(&hex(&h)), Some(h));
        assert_eq!(parse_hash("zz"), None);
    }

    #[tokio::test]
    async fn identify_finds_the_token_and_sees_revocations() {
        let (store, _dir) = fresh_store().await;
        let auth = Authenticator::new(store.clone(), Duration::ZERO);
        assert_eq!(auth.identify(None).await.unwrap(), Identity::Open);
        let admin = create_token(&store, Role::Admin, None, Some("ops"))
            .await
            .unwrap();
        let worker = create_token(&store, Role::Worker, None, None)
            .await
            .unwrap();
        assert_eq!(auth.identify(None).await.unwrap(), Identity::Missing);
        assert_eq!(
            auth.identify(Some("apt_nope")).await.unwrap(),
            Identity::Unknown
        );
        let Identity::Token(p) = auth.identify(Some(&worker.token)).await.unwrap() else {
            panic!("worker token not found");
        };
        assert_eq!(
            (p.token_id, p.role, p.scope),
            (worker.id, Role::Worker, None)
        );
        assert!(revoke_token(&store, worker.id).await.unwrap());
        assert!(!revoke_token(&store, worker.id).await.unwrap());
        assert_eq!(
            auth.identify(Some(&worker.token)).await.unwrap(),
            Identity::Unknown
        );
        let Identity::Token(p) = auth.identify(Some(&admin.token)).await.unwrap() else {
            panic!("admin token not found");
        };
        assert_eq!(p.role, Role::Admin);
        assert!(matches!(
            revoke_token(&store, 99).await,
            Err(ServiceError::NotFound(_))
        ));
    }

    #[tokio::test]
    async fn run_scopes_need_a_worker_and_an_existing_run() {
        let (store, _dir) = fresh_store().await;
        assert!(matches!(
            create_token(&store, Role::Admin, Some(1), None).await,
            Err(ServiceError::Validation(_))
        ));
        assert!(matches!(
            create_token(&store, Role::Worker, Some(1), None).await,
            Err(ServiceError::NotFound(_))
        ));
        assert!(matches!(
            create_token(&store, Role::Worker, None, Some("")).await,
            Err(ServiceError::Validation(_))
        ));
        assert!(list_tokens(&store).await.unwrap().is_empty());
    }

    #[tokio::test]
    async fn a_cached_copy_lives_for_its_lifetime() {
        let (store, _dir) = fresh_store().await;
        let auth = Authenticator::new(store.clone(), Duration::from_secs(3600));
        assert_eq!(auth.active_tokens().await.unwrap(), 0);
        create_token(&store, Role::Worker, None, None)
            .await
            .unwrap();
        // Still the cached copy: the table is not read on every request.
        assert_eq!(auth.identify(None).await.unwrap(), Identity::Open);
    }
}
