//! The open pools of all clients: ids, owners, limits, and the rules that free a pool (closed by
//! its client, its client's connection gone, or idle past the timeout).

use std::collections::HashMap;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::{Arc, Mutex};
use std::time::Instant;

use hcg_core::EnvPool;

use super::connection::ConnectionId;
use super::error::ServiceError;
use super::options::Limits;
use super::proto::ImageKind;

/// One open pool. The async mutex serialises requests on the pool; the guard is moved into the
/// rayon job that does the work, so no async thread ever waits on the simulation.
pub struct PoolEntry {
    pub id: String,
    pub num_envs: usize,
    pub owner: Option<ConnectionId>,
    /// Images sent with every Reset and Step reply of this pool.
    pub step_images: Vec<ImageKind>,
    pub pool: Arc<tokio::sync::Mutex<EnvPool>>,
    last_used: Mutex<Instant>,
    in_flight: AtomicUsize,
}

impl PoolEntry {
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
    /// Envs of pools being built, counted against the total limit before they exist.
    reserved_envs: usize,
    created: u64,
}

impl State {
    fn envs(&self) -> usize {
        self.pools.values().map(|p| p.num_envs).sum::<usize>() + self.reserved_envs
    }
}

pub struct Registry {
    state: Mutex<State>,
    pub limits: Limits,
    /// Makes pool ids of different server runs differ.
    salt: u64,
}

/// Envs counted against the limit while their pool is built (or, for a rollout, while it
/// runs); released on drop unless the pool was inserted.
pub struct Reservation {
    registry: Arc<Registry>,
    envs: usize,
}

impl Drop for Reservation {
    fn drop(&mut self) {
        self.registry.state.lock().unwrap().reserved_envs -= self.envs;
    }
}

impl Registry {
    pub fn new(limits: Limits) -> Self {
        let salt = std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map(|d| d.as_nanos() as u64)
            .unwrap_or(0)
            ^ std::process::id() as u64;
        Self {
            state: Mutex::default(),
            limits,
            salt: hcg_core::rng::mix_seed(&[salt]),
        }
    }

    /// Counts `envs` against the server's total before the pool is built.
    pub fn reserve(self: &Arc<Self>, envs: usize) -> Result<Reservation, ServiceError> {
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
        s.reserved_envs += envs;
        Ok(Reservation {
            registry: self.clone(),
            envs,
        })
    }

    /// Registers a built pool under a new id.
    pub fn insert(
        &self,
        mut reservation: Reservation,
        pool: EnvPool,
        owner: Option<ConnectionId>,
        step_images: Vec<ImageKind>,
    ) -> Arc<PoolEntry> {
        let mut s = self.state.lock().unwrap();
        s.created += 1;
        let id = format!(
            "pool-{}-{:08x}",
            s.created,
            hcg_core::rng::mix_seed(&[self.salt, s.created]) as u32
        );
        let entry = Arc::new(PoolEntry {
            id: id.clone(),
            num_envs: pool.len(),
            owner,
            step_images,
            pool: Arc::new(tokio::sync::Mutex::new(pool)),
            last_used: Mutex::new(Instant::now()),
            in_flight: AtomicUsize::new(0),
        });
        s.pools.insert(id, entry.clone());
        // The envs are now counted by the pool itself (the emptied reservation drops after the
        // lock is released).
        s.reserved_envs -= reservation.envs;
        reservation.envs = 0;
        entry
    }

    pub fn get(&self, id: &str) -> Result<Arc<PoolEntry>, ServiceError> {
        self.state
            .lock()
            .unwrap()
            .pools
            .get(id)
            .cloned()
            .ok_or_else(|| ServiceError::UnknownPool {
                pool: id.to_string(),
            })
    }

    pub fn remove(&self, id: &str) -> Option<Arc<PoolEntry>> {
        self.state.lock().unwrap().pools.remove(id)
    }

    /// Removes the pools a closed connection created.
    pub fn remove_owned_by(&self, conn: ConnectionId) -> Vec<Arc<PoolEntry>> {
        self.remove_where(|p| p.owner == Some(conn))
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

    /// (pools open, envs in use or being built).
    pub fn usage(&self) -> (usize, usize) {
        let s = self.state.lock().unwrap();
        (s.pools.len(), s.envs())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn registry(total: usize) -> Arc<Registry> {
        Arc::new(Registry::new(Limits {
            max_envs_total: total,
            ..Limits::default()
        }))
    }

    #[test]
    fn reservations_count_against_the_total_until_dropped() {
        let r = registry(10);
        let a = r.reserve(6).unwrap();
        let e = r.reserve(5).err().expect("past the limit");
        assert!(
            matches!(e, ServiceError::Exhausted(ref m) if m.contains("limit of 10")),
            "{e}"
        );
        assert_eq!(r.usage(), (0, 6));
        drop(a); // a pool that failed to build gives its envs back
        assert_eq!(r.usage(), (0, 0));
        let _b = r.reserve(10).unwrap();
    }

    #[test]
    fn unknown_pools_are_named() {
        let r = registry(4);
        let e = r.get("pool-7-deadbeef").err().unwrap();
        assert!(e.to_string().contains("pool-7-deadbeef"));
        assert!(r.remove("pool-7-deadbeef").is_none());
    }
}
