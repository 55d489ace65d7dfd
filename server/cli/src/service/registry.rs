//! The open pools of all clients: ids, owners, limits in envs and bytes, and the rules that free
//! a pool (closed by its client, its owner gone: the connection closed or the session expired,
//! or idle past the timeout). A pool is only visible to its owner: the session it was created
//! under (`session`), else the connection that created it.

use std::collections::HashMap;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::{Arc, Mutex};
use std::time::Instant;

use hcg_core::expert::planner::ExpertCache;

use super::budget::mb;
use super::connection::{ConnectionId, Hold};
use super::error::{ServiceError, log_prefix};
use super::options::Limits;
use super::proto::ImageKind;
use super::session::{Caller, Owner, SessionId};
use super::teardown::LivePool;

/// Random bytes in a pool id: ids cannot be guessed from other ids.
const ID_RANDOM_BYTES: usize = 16;

/// A new pool id: "pool-" and 32 hex digits from the OS's random source.
fn new_pool_id() -> Result<String, ServiceError> {
    let mut bytes = [0u8; ID_RANDOM_BYTES];
    getrandom::fill(&mut bytes)
        .map_err(|e| ServiceError::Internal(format!("the OS random source failed: {e}")))?;
    let hex: String = bytes.iter().map(|b| format!("{b:02x}")).collect();
    Ok(format!("pool-{hex}"))
}

/// One open pool. The async mutex serialises requests on the pool; the guard is moved into the
/// rayon job that does the work, so no async thread ever waits on the simulation.
pub struct PoolEntry {
    pub id: String,
    pub num_envs: usize,
    pub image_size: u32,
    /// The memory the pool is counted for (`budget::pool_bytes`).
    pub bytes: u64,
    /// The largest saved state of one of its envs (`hcg_core::env_state::max_blob_bytes`).
    pub state_bytes: u64,
    owner: Option<Owner>,
    /// Keeps the owner's connection from idling out while the pool is open (none for a
    /// session's pool).
    _owner_hold: Option<Hold>,
    /// Images sent with every Reset and Step reply of this pool.
    pub step_images: Vec<ImageKind>,
    pub pool: Arc<tokio::sync::Mutex<LivePool>>,
    /// The expert's grasp sets and shapes, kept across this pool's Plan calls.
    pub expert: Arc<ExpertCache>,
    /// Woken each time an env sent asynchronously finishes (RecvStep waits on it).
    pub finished: Arc<tokio::sync::Notify>,
    last_used: Mutex<Instant>,
    in_flight: AtomicUsize,
}

impl PoolEntry {
    /// The start of the id, for logs.
    pub fn log_id(&self) -> &str {
        log_prefix(&self.id)
    }

    /// Marks the pool busy until the guard drops, so the idle reaper leaves it alone.
    pub fn begin_use(self: &Arc<Self>) -> UseGuard {
        self.in_flight.fetch_add(1, Ordering::SeqCst);
        *self.last_used.lock().unwrap() = Instant::now();
        UseGuard(self.clone())
    }

    fn idle_since(&self) -> Option<Instant> {
        (self.in_flight.load(Ordering::SeqCst) == 0).then(|| *self.last_used.lock().unwrap())
    }
}

pub struct UseGuard(Arc<PoolEntry>);

impl Drop for UseGuard {
    fn drop(&mut self) {
        *self.0.last_used.lock().unwrap() = Instant::now();
        self.0.in_flight.fetch_sub(1, Ordering::SeqCst);
    }
}

#[derive(Default)]
struct State {
    pools: HashMap<String, Arc<PoolEntry>>,
    /// Envs and bytes of pools being built (and of rollouts and renders running), counted
    /// against the limits before they exist.
    reserved_envs: usize,
    reserved_bytes: u64,
}

impl State {
    fn envs(&self) -> usize {
        self.pools.values().map(|p| p.num_envs).sum::<usize>() + self.reserved_envs
    }

    fn bytes(&self) -> u64 {
        self.pools.values().map(|p| p.bytes).sum::<u64>() + self.reserved_bytes
    }
}

pub struct Registry {
    state: Mutex<State>,
    pub limits: Limits,
}

/// Envs and bytes counted against the limits while their pool is built (or, for a rollout or
/// a render, while it runs); released on drop unless the pool was inserted.
pub struct Reservation {
    registry: Arc<Registry>,
    envs: usize,
    bytes: u64,
}

impl Drop for Reservation {
    fn drop(&mut self) {
        let mut s = self.registry.state.lock().unwrap();
        s.reserved_envs -= self.envs;
        s.reserved_bytes -= self.bytes;
    }
}

/// The usage of all clients together (no client sees another's pools).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Usage {
    pub pools: usize,
    pub envs: usize,
    pub bytes: u64,
}

impl Registry {
    pub fn new(limits: Limits) -> Self {
        Self {
            state: Mutex::default(),
            limits,
        }
    }

    /// Counts `envs` and `bytes` against the server's totals before the work starts; `what`
    /// says what needs them, for the message.
    pub fn reserve(
        self: &Arc<Self>,
        envs: usize,
        bytes: u64,
        what: &str,
    ) -> Result<Reservation, ServiceError> {
        let mut s = self.state.lock().unwrap();
        let in_use = s.envs();
        if in_use + envs > self.limits.max_envs_total {
            return Err(ServiceError::Exhausted(format!(
                "num_envs = {envs} would bring this server to {} envs, past its limit of {} \
                 (--max-envs-total); close pools you no longer use",
                in_use + envs,
                self.limits.max_envs_total
            )));
        }
        let max = self.limits.bytes.max_memory_bytes;
        let used = s.bytes();
        if used + bytes > max {
            return Err(ServiceError::Exhausted(format!(
                "{what} needs about {:.0} MB, and the server's pools already use {:.0} MB of \
                 its {:.0} MB (--max-memory-mb); use fewer envs, smaller images or fewer image \
                 kinds, or close pools",
                mb(bytes),
                mb(used),
                mb(max)
            )));
        }
        s.reserved_envs += envs;
        s.reserved_bytes += bytes;
        Ok(Reservation {
            registry: self.clone(),
            envs,
            bytes,
        })
    }

    /// Registers a built pool under a new id, owned by `owner` (its session, else its
    /// connection; refused if that has gone meanwhile: nobody could use or close the pool).
    pub fn insert(
        &self,
        mut reservation: Reservation,
        pool: LivePool,
        owner: &Caller,
        step_images: Vec<ImageKind>,
    ) -> Result<Arc<PoolEntry>, ServiceError> {
        let id = new_pool_id()?;
        let finished = Arc::new(tokio::sync::Notify::new());
        let wake = finished.clone();
        pool.set_on_finish(move || wake.notify_waiters());
        let mut s = self.state.lock().unwrap();
        // Checked under the lock that `remove_owned_by` takes after the close (or expiry) is
        // announced: either this sees the close, or the removal sees this pool.
        if let Some(why) = owner.owner_gone() {
            return Err(ServiceError::Precondition(why.into()));
        }
        let entry = Arc::new(PoolEntry {
            id: id.clone(),
            num_envs: pool.len(),
            image_size: pool.config().env.image_size,
            bytes: reservation.bytes,
            state_bytes: hcg_core::env_state::max_blob_bytes(&pool.config().env) as u64,
            owner: owner.owner(),
            _owner_hold: owner.pool_hold(),
            step_images,
            pool: Arc::new(tokio::sync::Mutex::new(pool)),
            expert: Arc::new(ExpertCache::default()),
            finished,
            last_used: Mutex::new(Instant::now()),
            in_flight: AtomicUsize::new(0),
        });
        s.pools.insert(id, entry.clone());
        // The envs and bytes are now counted by the pool itself (the emptied reservation drops
        // after the lock is released).
        s.reserved_envs -= reservation.envs;
        s.reserved_bytes -= reservation.bytes;
        reservation.envs = 0;
        reservation.bytes = 0;
        Ok(entry)
    }

    /// Pool `id` if `caller` owns it; anyone else gets the same answer as for an unknown id.
    pub fn get(&self, id: &str, caller: Option<Owner>) -> Result<Arc<PoolEntry>, ServiceError> {
        self.state
            .lock()
            .unwrap()
            .pools
            .get(id)
            .filter(|p| p.owner == caller)
            .cloned()
            .ok_or_else(|| ServiceError::unknown_pool(id))
    }

    /// Removes pool `id` if `caller` owns it.
    pub fn remove(&self, id: &str, caller: Option<Owner>) -> Result<Arc<PoolEntry>, ServiceError> {
        let mut s = self.state.lock().unwrap();
        match s.pools.get(id) {
            Some(p) if p.owner == caller => Ok(s.pools.remove(id).expect("present")),
            _ => Err(ServiceError::unknown_pool(id)),
        }
    }

    /// Removes a pool the server itself closes (its simulation panicked).
    pub fn discard(&self, id: &str) {
        self.state.lock().unwrap().pools.remove(id);
    }

    /// Removes the pools a closed connection created.
    pub fn remove_owned_by(&self, conn: ConnectionId) -> Vec<Arc<PoolEntry>> {
        self.remove_where(|p| p.owner == Some(Owner::Connection(conn)))
    }

    /// Removes the pools of a session that expired or was closed.
    pub fn remove_session(&self, session: SessionId) -> Vec<Arc<PoolEntry>> {
        self.remove_where(|p| p.owner == Some(Owner::Session(session)))
    }

    /// The pools `owner` has open.
    pub fn count_owned(&self, owner: Owner) -> usize {
        let s = self.state.lock().unwrap();
        s.pools.values().filter(|p| p.owner == Some(owner)).count()
    }

    /// Removes the pools nobody used for longer than the idle timeout.
    pub fn remove_idle(&self, now: Instant) -> Vec<Arc<PoolEntry>> {
        let timeout = self.limits.idle_timeout;
        self.remove_where(|p| {
            p.idle_since()
                .is_some_and(|t| now.duration_since(t) > timeout)
        })
    }

    /// Removes every pool (shutdown).
    pub fn remove_all(&self) -> Vec<Arc<PoolEntry>> {
        self.remove_where(|_| true)
    }

    fn remove_where(&self, pred: impl Fn(&PoolEntry) -> bool) -> Vec<Arc<PoolEntry>> {
        let mut s = self.state.lock().unwrap();
        let ids: Vec<String> = s
            .pools
            .values()
            .filter(|p| pred(p))
            .map(|p| p.id.clone())
            .collect();
        ids.iter().filter_map(|id| s.pools.remove(id)).collect()
    }

    /// Pools open, envs and bytes in use or being built, over all clients.
    pub fn usage(&self) -> Usage {
        let s = self.state.lock().unwrap();
        Usage {
            pools: s.pools.len(),
            envs: s.envs(),
            bytes: s.bytes(),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::super::budget::{ByteLimits, MB};
    use super::super::connection::{Activity, ConnectionInfo};
    use super::super::session::Sessions;
    use super::super::teardown::LivePools;
    use super::*;

    fn registry(total: usize, max_memory_mb: u64) -> Arc<Registry> {
        Arc::new(Registry::new(Limits {
            max_envs_total: total,
            bytes: ByteLimits {
                max_reply_bytes: MB,
                max_memory_bytes: max_memory_mb * MB,
            },
            ..Limits::default()
        }))
    }

    fn connection(id: u64) -> ConnectionInfo {
        ConnectionInfo {
            id: ConnectionId(id),
            peer: None,
            activity: Activity::new(),
        }
    }

    fn one_env_pool() -> LivePool {
        let cfg = hcg_core::PoolConfig {
            num_envs: 1,
            threads: 1,
            ..Default::default()
        };
        let pool = hcg_core::EnvPool::new(cfg, &hcg_core::deps_dir()).expect("a pool");
        let pool = hcg_core::AsyncPool::new(pool, 1).expect("a batch of one");
        Arc::new(LivePools::default()).track(pool)
    }

    #[test]
    fn reservations_count_against_the_totals_until_dropped() {
        let r = registry(10, 100);
        let a = r.reserve(6, 10 * MB, "a").unwrap();
        let e = r.reserve(5, 0, "b").err().expect("past the env limit");
        assert!(
            matches!(e, ServiceError::Exhausted(ref m) if m.contains("limit of 10")),
            "{e}"
        );
        let e = r
            .reserve(1, 91 * MB, "this pool")
            .err()
            .expect("past the byte limit");
        let m = e.to_string();
        assert!(
            m.contains("this pool needs about 91 MB") && m.contains("10 MB of its 100 MB"),
            "{m}"
        );
        assert_eq!(
            r.usage(),
            Usage {
                pools: 0,
                envs: 6,
                bytes: 10 * MB
            }
        );
        drop(a); // a pool that failed to build gives its envs and bytes back
        assert_eq!(r.usage().envs + r.usage().bytes as usize, 0);
        let _b = r.reserve(10, 100 * MB, "c").unwrap();
    }

    /// Who a request on `conn` acts for, with the session `secret` if given.
    fn caller(sessions: &Sessions, conn: &ConnectionInfo, secret: Option<&str>) -> Caller {
        Caller::of(sessions, Some(conn.clone()), secret.map(Some)).unwrap()
    }

    #[test]
    fn a_pool_is_invisible_to_other_connections() {
        let r = registry(4, 1000);
        let sessions = Sessions::new(Default::default());
        let (owner, other) = (connection(1), connection(2));
        let by = |c: &ConnectionInfo| Some(Owner::Connection(c.id));
        let reservation = r.reserve(1, MB, "a pool").unwrap();
        let entry = r
            .insert(
                reservation,
                one_env_pool(),
                &caller(&sessions, &owner, None),
                Vec::new(),
            )
            .unwrap();
        assert_eq!(r.usage().bytes, MB);
        assert!(
            owner.activity.hold_count() == 1,
            "the pool holds its connection"
        );
        let theirs = r.get(&entry.id, by(&other)).err().unwrap();
        let unknown = r.get("pool-00", by(&other)).err().unwrap();
        // The same answer as for an id that does not exist, so ids are not an oracle.
        assert_eq!(
            theirs.to_string().replace(&entry.id, "ID"),
            unknown.to_string().replace("pool-00", "ID")
        );
        assert!(r.remove(&entry.id, by(&other)).is_err());
        assert!(r.remove(&entry.id, None).is_err());
        assert!(r.get(&entry.id, by(&owner)).is_ok());
        let removed = r.remove(&entry.id, by(&owner)).unwrap();
        drop((entry, removed));
        assert_eq!(owner.activity.hold_count(), 0);
        // A pool finished after its connection closed has nobody to use it: refused.
        owner.activity.mark_closed();
        let reservation = r.reserve(1, MB, "a pool").unwrap();
        let e = r.insert(
            reservation,
            one_env_pool(),
            &caller(&sessions, &owner, None),
            Vec::new(),
        );
        assert!(matches!(e, Err(ServiceError::Precondition(_))));
        assert_eq!(r.usage().pools + r.usage().envs, 0);
    }

    #[test]
    fn a_sessions_pool_is_its_own_from_any_connection_and_outlives_them() {
        let r = registry(4, 1000);
        let sessions = Sessions::new(Default::default());
        let (first, second) = (connection(1), connection(2));
        let s = sessions.open(std::time::Duration::from_secs(60)).unwrap();
        let reservation = r.reserve(1, MB, "a pool").unwrap();
        let under = caller(&sessions, &first, Some(s.secret()));
        let entry = r
            .insert(reservation, one_env_pool(), &under, Vec::new())
            .unwrap();
        assert_eq!(
            first.activity.hold_count(),
            0,
            "a session's pool holds no connection"
        );
        // Another connection with the secret reaches it; the creating connection without it
        // does not, and its close leaves the pool alone.
        let again = caller(&sessions, &second, Some(s.secret()));
        assert!(r.get(&entry.id, again.owner()).is_ok());
        let plain = caller(&sessions, &first, None);
        assert!(r.get(&entry.id, plain.owner()).is_err());
        let other = sessions.open(std::time::Duration::from_secs(60)).unwrap();
        let theirs = caller(&sessions, &second, Some(other.secret()));
        assert!(r.get(&entry.id, theirs.owner()).is_err());
        assert!(r.remove_owned_by(first.id).is_empty());
        assert_eq!(r.count_owned(Owner::Session(s.id)), 1);
        // The session ends: its pools go, and one still being built is refused.
        sessions.close(s.secret());
        assert_eq!(r.remove_session(s.id).len(), 1);
        let reservation = r.reserve(1, MB, "a pool").unwrap();
        let e = r.insert(reservation, one_env_pool(), &under, Vec::new());
        assert!(matches!(e, Err(ServiceError::Precondition(ref m)) if m.contains("session")));
        drop(entry);
        assert_eq!(r.usage().pools + r.usage().envs, 0);
    }

    #[test]
    fn ids_are_random_and_logs_show_a_prefix() {
        let ids: Vec<String> = (0..1000).map(|_| new_pool_id().unwrap()).collect();
        assert!(
            ids.iter()
                .all(|id| id.len() == 5 + 32 && id.starts_with("pool-"))
        );
        // 64 random bits: a repeat among 1000 ids has odds of 3e-14.
        let prefixes: std::collections::HashSet<&str> = ids.iter().map(|id| &id[..21]).collect();
        assert_eq!(prefixes.len(), 1000);
    }
}
