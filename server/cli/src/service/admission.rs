//! Admission: the one gate every request that builds a pool or holds memory goes through. It
//! describes what the request asks for, checks its largest reply against `--max-reply-mb`,
//! and reserves its envs and bytes against the server's totals, in that order, returning the
//! reservation that holds them while the work runs.

use std::sync::Arc;

use hcg_core::PoolConfig;

use super::budget::{self, describe_pool};
use super::error::ServiceError;
use super::proto::ImageKind;
use super::registry::{Registry, Reservation};

/// What a request asks the server to hold.
#[derive(Clone, Copy, Debug)]
pub enum Demand<'a> {
    /// A client's pool (CreatePool), whose Reset and Step replies carry `images`.
    Pool {
        cfg: &'a PoolConfig,
        images: &'a [ImageKind],
    },
    /// A Rollout's own pool, whose replies are episodes.
    Rollout { cfg: &'a PoolConfig },
    /// A SaveState reply of `envs` envs of an open pool, at most `state_bytes` each, while it
    /// is built and sent.
    SaveState { envs: usize, state_bytes: u64 },
    /// The states a RestoreState request brought (`request_bytes` in all), while they are
    /// decoded; its reply is rows of a Step reply, which the pool's admission counted.
    RestoreState { envs: usize, request_bytes: u64 },
    /// One ProbeGrasp reply of `envs` envs (a few numbers each).
    ProbeGrasp { envs: usize },
    /// One Render reply of `envs` envs of an open pool, while it is built and sent.
    Render {
        envs: usize,
        image_size: u32,
        kinds: &'a [ImageKind],
    },
}

/// A demand in numbers, each with the words its refusal uses.
struct Terms {
    /// The largest reply, and what it is.
    reply_bytes: u64,
    reply: String,
    /// Envs and memory held, and what holds them.
    envs: usize,
    bytes: u64,
    what: String,
}

impl Terms {
    /// A demand that holds no envs, only its reply of `reply_bytes` (`what`) while it is built.
    fn reply_only(reply_bytes: u64, what: String) -> Self {
        Terms {
            reply_bytes,
            reply: what.clone(),
            envs: 0,
            bytes: budget::render_bytes(reply_bytes),
            what,
        }
    }
}

impl Demand<'_> {
    fn terms(&self) -> Terms {
        match *self {
            Demand::Pool { cfg, images } => {
                let what = describe_pool(cfg.num_envs, &cfg.env, images);
                Terms {
                    reply_bytes: budget::step_reply_bytes(cfg.num_envs, &cfg.env, images),
                    reply: format!("each Reset and Step reply of {what}"),
                    envs: cfg.num_envs,
                    bytes: budget::pool_bytes(cfg, images),
                    what,
                }
            }
            Demand::Rollout { cfg } => Terms {
                reply_bytes: budget::rollout_episode_bytes(&cfg.env),
                reply: format!(
                    "a Rollout episode (horizon = {}, num_points = {})",
                    cfg.env.horizon, cfg.env.num_points
                ),
                envs: cfg.num_envs,
                bytes: budget::rollout_bytes(cfg),
                what: format!(
                    "this Rollout's {}",
                    describe_pool(cfg.num_envs, &cfg.env, &[])
                ),
            },
            Demand::SaveState { envs, state_bytes } => Terms::reply_only(
                envs as u64 * state_bytes + 1024,
                format!("a SaveState reply of {envs} envs"),
            ),
            Demand::RestoreState {
                envs,
                request_bytes,
            } => Terms {
                reply_bytes: 0,
                reply: "a RestoreState reply".into(),
                envs: 0,
                // The decoded states beside the request's blobs.
                bytes: request_bytes,
                what: format!("the {envs} states of a RestoreState request"),
            },
            Demand::ProbeGrasp { envs } => Terms::reply_only(
                envs as u64 * 32 + 1024,
                format!("a ProbeGrasp reply of {envs} envs"),
            ),
            Demand::Render {
                envs,
                image_size,
                kinds,
            } => Terms::reply_only(
                budget::render_reply_bytes(envs, image_size, kinds),
                format!(
                    "a Render reply of {envs} envs with kinds {} at {image_size} px",
                    budget::kind_names(kinds),
                ),
            ),
        }
    }
}

/// Admits `demand` or says why not: its reply must fit `--max-reply-mb`, its envs and memory
/// the server's totals. The reservation holds them until it drops (or its pool is registered).
pub fn admit(registry: &Arc<Registry>, demand: Demand<'_>) -> Result<Reservation, ServiceError> {
    let t = demand.terms();
    budget::check_reply(t.reply_bytes, &registry.limits.bytes, &t.reply)?;
    registry.reserve(t.envs, t.bytes, &t.what)
}

#[cfg(test)]
mod tests {
    use super::super::budget::{ByteLimits, MB};
    use super::super::options::Limits;
    use super::*;

    fn registry(max_reply_mb: u64, max_memory_mb: u64) -> Arc<Registry> {
        Arc::new(Registry::new(Limits {
            max_envs_total: 16,
            bytes: ByteLimits {
                max_reply_bytes: max_reply_mb * MB,
                max_memory_bytes: max_memory_mb * MB,
            },
            ..Limits::default()
        }))
    }

    #[test]
    fn a_demand_is_checked_then_reserved_and_released_on_drop() {
        let r = registry(64, 4096);
        let cfg = PoolConfig {
            num_envs: 4,
            ..PoolConfig::default()
        };
        let held = admit(
            &r,
            Demand::Pool {
                cfg: &cfg,
                images: &[],
            },
        )
        .unwrap();
        assert_eq!(r.usage().envs, 4);
        assert_eq!(r.usage().bytes, budget::pool_bytes(&cfg, &[]));
        let rollout = admit(&r, Demand::Rollout { cfg: &cfg }).unwrap();
        assert_eq!(r.usage().envs, 8);
        drop((held, rollout));
        assert_eq!((r.usage().envs, r.usage().bytes), (0, 0));
    }

    #[test]
    fn a_reply_past_the_limit_is_refused_before_anything_is_reserved() {
        let r = registry(1, 4096);
        let kinds = [ImageKind::Rgb, ImageKind::Depth];
        let render = Demand::Render {
            envs: 8,
            image_size: 512,
            kinds: &kinds,
        };
        let e = admit(&r, render).err().expect("past --max-reply-mb");
        let m = e.to_string();
        assert!(
            m.contains("a Render reply of 8 envs with kinds [RGB, DEPTH] at 512 px")
                && m.contains("--max-reply-mb"),
            "{m}"
        );
        assert_eq!((r.usage().envs, r.usage().bytes), (0, 0));
    }
}
