//! HCG's simulation core: Franka Panda clutter-grasping episodes in MuJoCo, the wrist camera
//! rendered headless through OSMesa, aggregated point-cloud observations, and a pool of envs
//! stepped in parallel on rayon. Depends on no async runtime, gRPC or protobuf crate.
//!
//! Frames: `world` is the robot base (z up, x forward); `ee` is the Panda hand (z toward the
//! fingers, y along finger motion); `camera` follows OpenCV (z forward, x right, y down).
//!
//! Where things live: `env` (one episode) over `robot` (joints, IK), `hand` (the Panda hand's
//! geometry, the one home of its numbers), `mjcf` and `scene` (building a scene), `camera`
//! (intrinsics and poses), `render` (drawing frames), `cloud` and `fps` (the observation),
//! `grouping` (PointNet++ centres and balls of it), `env_state` (an env's saved state as a
//! versioned blob); `pool` steps many envs, `async_pool` steps
//! them asynchronously (send/recv); `expert` plans above them. `tests/module_cycles.rs` keeps the
//! modules free of cycles.

// Joint loops index several parallel arrays (addresses, targets, limits) by joint number.
#![allow(clippy::needless_range_loop)]

pub mod async_pool;
pub mod camera;
pub mod cloud;
pub mod config;
pub mod contact;
pub mod env;
pub mod env_state;
pub mod episode;
pub mod error;
pub mod expert;
pub mod fps;
pub mod grouping;
pub mod hand;
pub mod mjcf;
pub mod objects;
pub mod pool;
pub mod render;
pub mod rng;
pub mod robot;
pub mod scene;
pub mod scripted;

pub use async_pool::{AsyncError, AsyncPool};
pub use config::EnvConfig;
pub use env::Env;
pub use episode::{StepInfo, Termination};
pub use error::CoreError;
pub use pool::{EnvPool, PoolConfig};

/// Where scripts/setup.sh unpacked the pinned registry assets: `HCG_DEPS_DIR` at run time,
/// else the checkout's `.deps` as known at build time.
pub fn deps_dir() -> std::path::PathBuf {
    std::env::var_os("HCG_DEPS_DIR")
        .map(Into::into)
        .unwrap_or_else(|| std::path::PathBuf::from(env!("HCG_DEPS_DIR")))
}
