//! Pool options from the wire to the core's `PoolConfig` and back, and the server's limits.
//! Unset fields take the server's default `EnvConfig` (embedded, or the `--config` file).

use hcg_core::grouping::{GroupLevel, GroupingSpec};
use hcg_core::objects::{ObjectSet, Split};
use hcg_core::{EnvConfig, PoolConfig};

use super::budget::ByteLimits;
use super::error::ServiceError;
use super::proto;
use super::session::SessionLimits;

/// What one server allows.
#[derive(Clone, Debug)]
pub struct Limits {
    pub max_envs_per_pool: usize,
    pub max_envs_total: usize,
    /// A pool unused this long is closed.
    pub idle_timeout: std::time::Duration,
    pub bytes: ByteLimits,
    pub sessions: SessionLimits,
}

impl Default for Limits {
    fn default() -> Self {
        Self {
            max_envs_per_pool: 128,
            max_envs_total: 256,
            idle_timeout: std::time::Duration::from_secs(600),
            bytes: ByteLimits::for_this_machine(),
            sessions: SessionLimits::default(),
        }
    }
}

/// Builds a pool's config from a create request; every value is validated (the core's
/// `EnvConfig::validate` names the field).
pub fn pool_config(
    req: &proto::CreatePoolRequest,
    defaults: &EnvConfig,
    limits: &Limits,
) -> Result<PoolConfig, ServiceError> {
    let n = req.num_envs as usize;
    if n == 0 {
        return Err(ServiceError::invalid(
            "num_envs",
            "must be at least 1".into(),
        ));
    }
    if n > limits.max_envs_per_pool {
        return Err(ServiceError::Exhausted(format!(
            "num_envs = {n} is past this server's limit of {} envs per pool (--max-envs-per-pool)",
            limits.max_envs_per_pool
        )));
    }
    let o = req.options.clone().unwrap_or_default();
    let mut env = defaults.clone();
    match proto::ObjectSet::try_from(o.object_set) {
        Ok(proto::ObjectSet::Unspecified) => {}
        Ok(proto::ObjectSet::Procedural) => env.object_set = ObjectSet::Procedural,
        Ok(proto::ObjectSet::Household) => env.object_set = ObjectSet::Household,
        Err(_) => {
            return Err(ServiceError::invalid(
                "options.object_set",
                format!("unknown value {}", o.object_set),
            ));
        }
    }
    match proto::Split::try_from(o.split) {
        Ok(proto::Split::Unspecified) => {}
        Ok(proto::Split::Train) => env.split = Split::Train,
        Ok(proto::Split::Test) => env.split = Split::Test,
        Ok(proto::Split::All) => env.split = Split::All,
        Ok(proto::Split::Validation) => env.split = Split::Validation,
        Ok(proto::Split::Fit) => env.split = Split::Fit,
        Err(_) => {
            return Err(ServiceError::invalid(
                "options.split",
                format!("unknown value {}", o.split),
            ));
        }
    }
    if let Some(v) = o.min_obstacles {
        env.min_obstacles = v as usize;
    }
    if let Some(v) = o.max_obstacles {
        env.max_obstacles = v as usize;
    }
    if let Some(v) = o.num_points {
        env.num_points = v as usize;
        if o.max_target_points.is_none() {
            // Keep the default share of target points (1024 of 4096).
            env.max_target_points = (env.num_points / 4).max(1);
        }
    }
    if let Some(v) = o.max_target_points {
        env.max_target_points = v as usize;
    }
    if let Some(v) = o.horizon {
        env.horizon = v;
    }
    if let Some(v) = o.image_size {
        env.image_size = v;
    }
    if let Some(v) = o.visual_meshes {
        env.visual_meshes = v;
    }
    if let Some(v) = o.grasp_trigger_points {
        env.grasp_trigger_points = v as usize;
    }
    // Only a pool that asks gets groups (never the server's defaults); `validate` checks them.
    env.grouping = o.grouping.as_ref().map(grouping_spec);
    env.validate().map_err(|e| match e {
        hcg_core::CoreError::Config {
            field,
            value,
            reason,
        } => ServiceError::InvalidOption {
            field,
            value,
            reason,
        },
        other => other.into(),
    })?;
    // Depth and labels streamed with every step need whole frames; otherwise the frames only
    // feed the cloud, and the table and floor stay out of them (`EnvConfig::full_frames`).
    env.full_frames = o
        .images
        .iter()
        .any(|&k| k == proto::ImageKind::Depth as i32 || k == proto::ImageKind::Labels as i32);
    Ok(PoolConfig {
        num_envs: n,
        threads: 0,
        seed: req.seed,
        auto_reset: o.auto_reset.unwrap_or(true),
        env,
    })
}

/// The core's grouping spec of `PoolOptions.grouping`.
fn grouping_spec(g: &proto::GroupingSpec) -> GroupingSpec {
    GroupingSpec {
        levels: g
            .levels
            .iter()
            .map(|l| GroupLevel {
                npoint: l.npoint as usize,
                radius_m: l.radius_m,
                nsample: l.nsample as usize,
            })
            .collect(),
    }
}

/// The images a pool's replies carry, checked.
pub fn step_images(
    options: Option<&proto::PoolOptions>,
) -> Result<Vec<proto::ImageKind>, ServiceError> {
    match options {
        Some(o) => image_kinds("options.images", &o.images),
        None => Ok(Vec::new()),
    }
}

/// A list of image kinds, each known and listed once (so a list holds at most four).
pub fn image_kinds(
    field: &'static str,
    list: &[i32],
) -> Result<Vec<proto::ImageKind>, ServiceError> {
    let mut kinds: Vec<proto::ImageKind> = Vec::new();
    for &k in list {
        match proto::ImageKind::try_from(k) {
            Ok(proto::ImageKind::Unspecified) | Err(_) => {
                return Err(ServiceError::invalid(
                    field,
                    format!("unknown image kind {k}"),
                ));
            }
            Ok(kind) if kinds.contains(&kind) => {
                return Err(ServiceError::invalid(
                    field,
                    format!("{} is listed twice", kind.as_str_name()),
                ));
            }
            Ok(kind) => kinds.push(kind),
        }
    }
    Ok(kinds)
}

/// The options a pool really runs with (defaults filled in).
pub fn pool_options(cfg: &PoolConfig, images: &[proto::ImageKind]) -> proto::PoolOptions {
    let e = &cfg.env;
    proto::PoolOptions {
        object_set: match e.object_set {
            ObjectSet::Procedural => proto::ObjectSet::Procedural,
            ObjectSet::Household => proto::ObjectSet::Household,
        } as i32,
        split: match e.split {
            Split::Train => proto::Split::Train,
            Split::Test => proto::Split::Test,
            Split::All => proto::Split::All,
            Split::Validation => proto::Split::Validation,
            Split::Fit => proto::Split::Fit,
        } as i32,
        min_obstacles: Some(e.min_obstacles as u32),
        max_obstacles: Some(e.max_obstacles as u32),
        num_points: Some(e.num_points as u32),
        max_target_points: Some(e.max_target_points as u32),
        horizon: Some(e.horizon),
        auto_reset: Some(cfg.auto_reset),
        image_size: Some(e.image_size),
        visual_meshes: Some(e.visual_meshes),
        images: images.iter().map(|&k| k as i32).collect(),
        grasp_trigger_points: Some(e.grasp_trigger_points as u32),
        grouping: e.grouping.as_ref().map(|g| proto::GroupingSpec {
            levels: g
                .levels
                .iter()
                .map(|l| proto::GroupingLevel {
                    npoint: l.npoint as u32,
                    radius_m: l.radius_m,
                    nsample: l.nsample as u32,
                })
                .collect(),
        }),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn request(n: u32, options: proto::PoolOptions) -> proto::CreatePoolRequest {
        proto::CreatePoolRequest {
            num_envs: n,
            seed: 7,
            options: Some(options),
            batch_size: None,
        }
    }

    #[test]
    fn unset_options_keep_the_defaults_and_set_ones_apply() {
        let defaults = EnvConfig::default();
        let cfg = pool_config(
            &request(3, Default::default()),
            &defaults,
            &Limits::default(),
        )
        .unwrap();
        // A pool that streams no depth or labels images keeps cloud-only frames.
        let cloud_only = EnvConfig {
            full_frames: false,
            ..defaults.clone()
        };
        assert_eq!(cfg.env, cloud_only);
        assert!(cfg.auto_reset);
        for kind in [proto::ImageKind::Depth, proto::ImageKind::Labels] {
            let o = proto::PoolOptions {
                images: vec![kind as i32],
                ..Default::default()
            };
            let cfg = pool_config(&request(3, o), &defaults, &Limits::default()).unwrap();
            assert_eq!(cfg.env, defaults, "{kind:?} images need whole frames");
        }
        let o = proto::PoolOptions {
            split: proto::Split::Test as i32,
            num_points: Some(512),
            max_obstacles: Some(3),
            ..Default::default()
        };
        let cfg = pool_config(&request(3, o), &defaults, &Limits::default()).unwrap();
        assert_eq!(
            (cfg.env.split, cfg.env.num_points, cfg.env.max_target_points),
            (Split::Test, 512, 128)
        );
        assert_eq!(pool_options(&cfg, &[]).max_obstacles, Some(3));
    }

    #[test]
    fn the_validation_and_fit_splits_parse_echo_and_household_has_no_validation() {
        let (d, l) = (EnvConfig::default(), Limits::default());
        for (split, want) in [
            (proto::Split::Validation, Split::Validation),
            (proto::Split::Fit, Split::Fit),
        ] {
            let o = proto::PoolOptions {
                split: split as i32,
                ..Default::default()
            };
            let cfg = pool_config(&request(1, o), &d, &l).unwrap();
            assert_eq!(cfg.env.split, want);
            assert_eq!(pool_options(&cfg, &[]).split, split as i32);
        }
        let o = proto::PoolOptions {
            object_set: proto::ObjectSet::Household as i32,
            split: proto::Split::Validation as i32,
            ..Default::default()
        };
        let err = pool_config(&request(1, o), &d, &l).unwrap_err();
        assert_eq!(err.bad_field().as_deref(), Some("options.split"));
        assert!(err.to_string().contains("household"), "{err}");
        let status = tonic::Status::from(err);
        assert_eq!(status.code(), tonic::Code::InvalidArgument);
    }

    fn grouping(levels: &[(u32, f64, u32)]) -> proto::PoolOptions {
        proto::PoolOptions {
            num_points: Some(512),
            grouping: Some(proto::GroupingSpec {
                levels: levels
                    .iter()
                    .map(|&(npoint, radius_m, nsample)| proto::GroupingLevel {
                        npoint,
                        radius_m,
                        nsample,
                    })
                    .collect(),
            }),
            ..Default::default()
        }
    }

    #[test]
    fn a_grouping_spec_applies_and_echoes_and_bad_ones_are_refused_by_name() {
        let (d, l) = (EnvConfig::default(), Limits::default());
        let o = grouping(&[(64, 0.1, 16), (16, 0.25, 16)]);
        let cfg = pool_config(&request(2, o.clone()), &d, &l).unwrap();
        assert_eq!(
            cfg.env.grouping.as_ref().unwrap().indices_per_env(),
            64 * 17 + 16 * 17
        );
        assert_eq!(pool_options(&cfg, &[]).grouping, o.grouping);
        assert_eq!(
            pool_config(&request(2, Default::default()), &d, &l)
                .unwrap()
                .env
                .grouping,
            None
        );
        for (levels, field) in [
            (&[][..], "options.grouping.levels"),
            (&[(600, 0.1, 16)][..], "options.grouping.levels.npoint"),
            (
                &[(64, 0.1, 16), (65, 0.1, 16)][..],
                "options.grouping.levels.npoint",
            ),
            (&[(64, 0.1, 200)][..], "options.grouping.levels.nsample"),
            (
                &[(64, f64::NAN, 16)][..],
                "options.grouping.levels.radius_m",
            ),
        ] {
            let e = pool_config(&request(2, grouping(levels)), &d, &l).unwrap_err();
            assert!(
                matches!(e, ServiceError::InvalidOption { .. }) && e.to_string().starts_with(field),
                "{levels:?}: {e}"
            );
        }
    }

    #[test]
    fn out_of_range_options_and_limits_are_refused_by_name() {
        let d = EnvConfig::default();
        let l = Limits::default();
        let o = proto::PoolOptions {
            max_obstacles: Some(12),
            ..Default::default()
        };
        let e = pool_config(&request(2, o), &d, &l).unwrap_err();
        assert!(
            matches!(
                e,
                ServiceError::InvalidOption {
                    field: "max_obstacles",
                    ..
                }
            ),
            "{e}"
        );
        assert!(matches!(
            pool_config(&request(0, Default::default()), &d, &l),
            Err(ServiceError::InvalidArgument { .. })
        ));
        assert!(matches!(
            pool_config(&request(129, Default::default()), &d, &l),
            Err(ServiceError::Exhausted(_))
        ));
        let e = image_kinds("kinds", &[2, 3, 2]).unwrap_err().to_string();
        assert!(
            e.contains("kinds") && e.contains("IMAGE_KIND_DEPTH is listed twice"),
            "{e}"
        );
        assert!(image_kinds("kinds", &[0]).is_err() && image_kinds("kinds", &[9]).is_err());
        let o = proto::PoolOptions {
            object_set: 9,
            ..Default::default()
        };
        assert!(
            pool_config(&request(1, o), &d, &l)
                .unwrap_err()
                .to_string()
                .contains("object_set")
        );
    }
}
