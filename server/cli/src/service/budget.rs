//! Byte budgets: the size of a reply and the memory of a pool, estimated from the request's
//! options before any work starts, and the server's limits in bytes. The per-env figures are
//! measured (`benchmarks/pool_memory.py`); estimates err on the large side.

use hcg_core::{EnvConfig, PoolConfig};

use super::error::ServiceError;
use super::proto::ImageKind;

/// Flags count in MB of 2^20 bytes.
pub const MB: u64 = 1 << 20;

/// Protobuf cannot encode a message of 2 GiB or more.
pub const MAX_REPLY_CEILING_MB: u64 = 2047;

/// Resident memory of one env past its image buffers (MuJoCo model and data, the aggregated
/// cloud, GL state): measured 11.5 MB per env at 224 px, 17.6 at 512 and 42.2 at 1024, which
/// this and `BYTES_PER_PIXEL` cover with a small margin.
const ENV_BASE_BYTES: u64 = 10 * MB + MB / 2;
/// Per pixel of the wrist camera: OSMesa's buffer, MuJoCo's off-screen framebuffers and the
/// frame's depth, labels and scratch copies.
const BYTES_PER_PIXEL: u64 = 33;
/// Replies being built and encoded, and their render scratch: the measured peak of a step with
/// every image kind was 1.6 times the images' bytes (2.5 before large buffers were mapped on
/// their own).
const REPLY_COPIES: u64 = 3;
/// Plan poses per rollout step counted for `ee_from_plan` (plans resample into steps of at
/// least 2 cm, so a plan across the workspace has far fewer).
const MAX_PLAN_POSES: u64 = 100;
/// Rollout episodes queued for the client, being built and being encoded.
const ROLLOUT_EPISODES_IN_FLIGHT: u64 = 6;

/// The server's limits in bytes.
#[derive(Clone, Debug)]
pub struct ByteLimits {
    pub max_reply_bytes: u64,
    /// Pools (and the replies in flight on them) over all clients.
    pub max_memory_bytes: u64,
}

impl ByteLimits {
    /// Three quarters of this machine's memory (or of the cgroup's limit, when lower) for the
    /// pools, and an eighth of that, at most 512 MB, per reply.
    pub fn for_this_machine() -> Self {
        let memory = machine_memory_bytes().unwrap_or(8 << 30);
        let max_memory_bytes = memory / 4 * 3;
        Self {
            max_memory_bytes,
            max_reply_bytes: (max_memory_bytes / 8).min(512 * MB),
        }
    }
}

/// MemTotal, or the cgroup v2 memory limit when one is set and lower.
fn machine_memory_bytes() -> Option<u64> {
    let meminfo = std::fs::read_to_string("/proc/meminfo").ok()?;
    let total_kb: u64 = meminfo
        .lines()
        .find_map(|l| l.strip_prefix("MemTotal:"))?
        .split_whitespace()
        .next()?
        .parse()
        .ok()?;
    let total = total_kb * 1024;
    let cgroup = std::fs::read_to_string("/sys/fs/cgroup/memory.max")
        .ok()
        .and_then(|s| s.trim().parse::<u64>().ok());
    Some(cgroup.map_or(total, |c| c.min(total)))
}

pub fn mb(bytes: u64) -> f64 {
    bytes as f64 / MB as f64
}

/// One image of `kind` at `size` x `size` pixels.
pub fn image_bytes(kind: ImageKind, size: u32) -> u64 {
    let per_pixel = match kind {
        ImageKind::Rgb | ImageKind::Overview => 3,
        ImageKind::Depth => 4,
        ImageKind::Labels => 1,
        ImageKind::Unspecified => 0,
    };
    per_pixel * u64::from(size) * u64::from(size)
}

/// Observation and info of one env in a Reset or Step reply: the points (P x 4 float32), the
/// joints, the grouping indices (uint16, with `EnvConfig::grouping`) and the info fields (170
/// bytes, the hand pose's 128 among them), plus framing.
fn observation_bytes(env: &EnvConfig) -> u64 {
    env.num_points as u64 * 16 + groups_bytes(env) + 36 + 4 + 170 + 64
}

/// One env's grouping indices (`EnvConfig::grouping`), 0 without them.
fn groups_bytes(env: &EnvConfig) -> u64 {
    env.grouping
        .as_ref()
        .map_or(0, |g| 2 * g.indices_per_env() as u64)
}

/// A Reset or Step reply of a pool: every env's observation and the pool's step images.
pub fn step_reply_bytes(num_envs: usize, env: &EnvConfig, images: &[ImageKind]) -> u64 {
    let images: u64 = images.iter().map(|&k| image_bytes(k, env.image_size)).sum();
    num_envs as u64 * (observation_bytes(env) + images) + 4096
}

/// A Render reply: every listed kind for `envs` envs.
pub fn render_reply_bytes(envs: usize, image_size: u32, kinds: &[ImageKind]) -> u64 {
    let per_env: u64 = kinds.iter().map(|&k| image_bytes(k, image_size)).sum();
    envs as u64 * per_env + 1024
}

/// One rollout episode: per step the points, the plan poses (float32 4 x 4 each) and the
/// labels.
pub fn rollout_episode_bytes(env: &EnvConfig) -> u64 {
    let per_step = env.num_points as u64 * 16 + MAX_PLAN_POSES * 64 + 36 + 4 + 4 * 24 + 64;
    u64::from(env.horizon) * per_step + 4096
}

/// Resident memory of a pool while it runs: its envs, and the replies of a step in flight.
pub fn pool_bytes(cfg: &PoolConfig, images: &[ImageKind]) -> u64 {
    let e = &cfg.env;
    let pixels = u64::from(e.image_size) * u64::from(e.image_size);
    // The env's and the batch's copies of the points, and the batch's grouping indices.
    let points = 2 * e.num_points as u64 * 16 + groups_bytes(e);
    let per_env = ENV_BASE_BYTES + BYTES_PER_PIXEL * pixels + points;
    cfg.num_envs as u64 * per_env + REPLY_COPIES * step_reply_bytes(cfg.num_envs, e, images)
}

/// A rollout's pool and the episodes it has in flight.
pub fn rollout_bytes(cfg: &PoolConfig) -> u64 {
    pool_bytes(cfg, &[]) + ROLLOUT_EPISODES_IN_FLIGHT * rollout_episode_bytes(&cfg.env)
}

/// Memory a Render needs while its reply is built and encoded.
pub fn render_bytes(reply_bytes: u64) -> u64 {
    REPLY_COPIES * reply_bytes
}

/// Refuses a reply past `--max-reply-mb`; `what` names the reply and the options that size it.
pub fn check_reply(bytes: u64, limits: &ByteLimits, what: &str) -> Result<(), ServiceError> {
    if bytes <= limits.max_reply_bytes {
        return Ok(());
    }
    Err(ServiceError::Exhausted(format!(
        "{what} would be about {:.1} MB, past this server's limit of {:.0} MB per reply \
         (--max-reply-mb); ask for fewer envs, fewer image kinds or smaller images",
        mb(bytes),
        mb(limits.max_reply_bytes)
    )))
}

/// "[RGB, DEPTH]" for messages.
pub fn kind_names(kinds: &[ImageKind]) -> String {
    let names: Vec<&str> = kinds
        .iter()
        .map(|k| k.as_str_name().trim_start_matches("IMAGE_KIND_"))
        .collect();
    format!("[{}]", names.join(", "))
}

/// "a pool of 8 envs at image_size = 224 and num_points = 1024 with options.images [DEPTH]",
/// for messages.
pub fn describe_pool(num_envs: usize, env: &EnvConfig, images: &[ImageKind]) -> String {
    format!(
        "a pool of {num_envs} envs at image_size = {} and num_points = {} with options.images {}",
        env.image_size,
        env.num_points,
        kind_names(images)
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    fn cfg(num_envs: usize, image_size: u32) -> PoolConfig {
        PoolConfig {
            num_envs,
            env: EnvConfig {
                image_size,
                ..EnvConfig::default()
            },
            ..PoolConfig::default()
        }
    }

    const ALL: [ImageKind; 4] = [
        ImageKind::Rgb,
        ImageKind::Depth,
        ImageKind::Labels,
        ImageKind::Overview,
    ];

    #[test]
    fn estimates_cover_the_measured_memory() {
        // benchmarks/pool_memory.py: MB per env (resident; peak with every image kind).
        for (size, images, measured_mb) in [
            (224, &[][..], 11.5),
            (512, &[][..], 17.6),
            (1024, &[][..], 42.2),
            (224, &ALL[..], 13.1),
            (1024, &ALL[..], 59.5),
        ] {
            let per_env = mb(pool_bytes(&cfg(4, size), images)) / 4.0;
            assert!(
                per_env >= measured_mb && per_env < measured_mb * 1.35,
                "{size} px {images:?}: estimated {per_env:.1} MB per env, measured {measured_mb}"
            );
        }
    }

    #[test]
    fn a_step_reply_counts_points_and_every_image() {
        let c = cfg(2, 100);
        let bare = step_reply_bytes(2, &c.env, &[]);
        assert!(bare >= 2 * 4096 * 16, "{bare}");
        let with = step_reply_bytes(2, &c.env, &[ImageKind::Rgb, ImageKind::Depth]);
        assert_eq!(with - bare, 2 * 100 * 100 * 7);
    }

    #[test]
    fn a_step_reply_and_a_pool_count_the_grouping_indices() {
        let mut c = cfg(3, 100);
        let (bare_reply, bare_pool) = (step_reply_bytes(3, &c.env, &[]), pool_bytes(&c, &[]));
        c.env.grouping = Some(hcg_core::grouping::GroupingSpec {
            levels: vec![hcg_core::grouping::GroupLevel {
                npoint: 512,
                radius_m: 0.1,
                nsample: 64,
            }],
        });
        // 512 x 65 uint16 per env.
        assert_eq!(
            step_reply_bytes(3, &c.env, &[]) - bare_reply,
            3 * 512 * 65 * 2
        );
        assert!(pool_bytes(&c, &[]) - bare_pool >= 4 * 3 * 512 * 65 * 2);
    }

    #[test]
    fn replies_past_the_limit_are_refused_naming_flag_and_sizes() {
        let limits = ByteLimits {
            max_reply_bytes: 10 * MB,
            max_memory_bytes: 100 * MB,
        };
        assert!(check_reply(10 * MB, &limits, "a Render reply").is_ok());
        let e = check_reply(300 * MB, &limits, "a Render reply (kinds [DEPTH])").unwrap_err();
        let m = e.to_string();
        assert!(
            m.contains("300.0 MB") && m.contains("10 MB") && m.contains("--max-reply-mb"),
            "{m}"
        );
        assert!(matches!(e, ServiceError::Exhausted(_)));
    }

    #[test]
    fn the_machine_default_leaves_memory_to_the_system() {
        let l = ByteLimits::for_this_machine();
        let total = machine_memory_bytes().unwrap();
        assert!(l.max_memory_bytes < total && l.max_memory_bytes > total / 2);
        assert!(l.max_reply_bytes <= 512 * MB && l.max_reply_bytes < l.max_memory_bytes);
        assert_eq!(kind_names(&ALL[..2]), "[RGB, DEPTH]");
    }
}
