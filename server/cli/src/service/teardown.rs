//! Pools alive in memory, whoever drops them last (a ClosePool teardown job, a step still in
//! flight, a rollout thread): shutdown waits until every one is freed, because freeing a pool's
//! OSMesa contexts while the process runs its exit handlers crashes it. Each freed pool also
//! gives the memory it used back to the OS.

use std::ops::{Deref, DerefMut};
use std::sync::{Arc, Condvar, Mutex};
use std::time::{Duration, Instant};

use hcg_core::AsyncPool;

/// The count of live pools.
#[derive(Default)]
pub struct LivePools {
    alive: Mutex<usize>,
    freed: Condvar,
}

impl LivePools {
    /// Counts `pool` until it is dropped.
    pub fn track(self: &Arc<Self>, pool: AsyncPool) -> LivePool {
        *self.alive.lock().unwrap() += 1;
        LivePool {
            pool,
            _alive: Alive(self.clone()),
        }
    }

    /// Blocks until no pool is alive or `timeout` has passed; returns the pools still alive.
    pub fn wait_all_freed(&self, timeout: Duration) -> usize {
        let deadline = Instant::now() + timeout;
        let mut alive = self.alive.lock().unwrap();
        while *alive > 0 {
            let left = deadline.saturating_duration_since(Instant::now());
            if left.is_zero() {
                break;
            }
            alive = self.freed.wait_timeout(alive, left).unwrap().0;
        }
        *alive
    }
}

/// A pool (an `EnvPool` stepped synchronously or through its `AsyncPool`) counted by
/// `LivePools`. Fields drop in order: the pool first (after its envs in flight), then the count.
pub struct LivePool {
    pool: AsyncPool,
    _alive: Alive,
}

impl Deref for LivePool {
    type Target = AsyncPool;
    fn deref(&self) -> &AsyncPool {
        &self.pool
    }
}

impl DerefMut for LivePool {
    fn deref_mut(&mut self) -> &mut AsyncPool {
        &mut self.pool
    }
}

struct Alive(Arc<LivePools>);

impl Drop for Alive {
    fn drop(&mut self) {
        return_memory_to_os();
        let mut alive = self.0.alive.lock().unwrap();
        *alive -= 1;
        self.0.freed.notify_all();
    }
}

/// Makes every allocation of 256 KiB or more (images, point buffers, replies) a mapping of its
/// own, returned to the OS when freed. glibc otherwise raises that threshold as large buffers
/// are freed, moving them onto its heaps, where they stay: an idle server kept 643 MB after
/// three fill/close cycles, 134 MB with malloc_trim alone, and 88 MB with this too (a fresh
/// one has 57). Call before other threads start.
pub fn map_large_allocations() {
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    // SAFETY: mallopt only sets an allocator parameter.
    unsafe {
        libc::mallopt(libc::M_MMAP_THRESHOLD, 256 << 10);
    }
}

/// glibc keeps freed memory in its arenas (one per thread that allocated it); a closed pool
/// left gigabytes there. malloc_trim(0) returns the free pages of every arena.
fn return_memory_to_os() {
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    // SAFETY: malloc_trim only walks the allocator's own free lists.
    unsafe {
        libc::malloc_trim(0);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn waiting_ends_when_the_last_pool_is_freed() {
        let live = Arc::new(LivePools::default());
        assert_eq!(live.wait_all_freed(Duration::ZERO), 0);
        *live.alive.lock().unwrap() += 1;
        let alive = Alive(live.clone());
        assert_eq!(live.wait_all_freed(Duration::from_millis(10)), 1);
        let t = std::thread::spawn(move || {
            std::thread::sleep(Duration::from_millis(50));
            drop(alive);
        });
        assert_eq!(live.wait_all_freed(Duration::from_secs(30)), 0);
        t.join().unwrap();
    }
}
