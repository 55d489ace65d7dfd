//! The camera against MuJoCo's own ray casts, and clouds against the scene's geometry.

mod common;

use common::env_with;
use hcg_core::EnvConfig;
use hcg_core::render::Label;
use nalgebra::{Point3, Vector3};

#[test]
fn rendered_depth_agrees_with_mj_ray() {
    let mut env = env_with(EnvConfig {
        min_obstacles: 5,
        max_obstacles: 5,
        ..Default::default()
    });
    env.reset(7).unwrap();
    let k = *env.intrinsics();
    let world_from_cam = env.world_from_camera().unwrap();
    let frame = env.frame().clone();
    let data = env.sim_data_mut().unwrap();
    let mut groups = [0u8; 6];
    groups[1] = 1;
    groups[2] = 1;
    let mut errors = Vec::new();
    for v in (3..k.height).step_by(7) {
        for u in (5..k.width).step_by(7) {
            let z = frame.depth_m[(v * k.width + u) as usize];
            if z <= 0.0 {
                continue;
            }
            let dir_cam = k.back_project(u as f64, v as f64, 1.0);
            let dir = world_from_cam.rotation * dir_cam.normalize();
            let origin = world_from_cam.translation.vector;
            let (hit, dist) =
                data.ray(&origin.into(), &dir.into(), Some(&groups), true, None, None);
            if hit.is_none() {
                continue;
            }
            let rendered = z as f64 * dir_cam.norm();
            errors.push((rendered - dist).abs());
        }
    }
    assert!(errors.len() > 500, "only {} pixels compared", errors.len());
    errors.sort_by(f64::total_cmp);
    let median = errors[errors.len() / 2];
    let p90 = errors[errors.len() * 9 / 10];
    assert!(median < 1e-3, "median depth error {median} m");
    assert!(p90 < 5e-3, "90th percentile depth error {p90} m");
}

#[test]
fn target_points_in_the_ee_cloud_lie_on_the_target() {
    let mut env = env_with(EnvConfig {
        min_obstacles: 3,
        max_obstacles: 6,
        ..Default::default()
    });
    for seed in [2, 9] {
        env.reset(seed).unwrap();
        let world_from_ee = env.world_from_ee().unwrap();
        let target = &env.objects()[0];
        let object_from_world = target.world_from_object.inverse();
        let (lo, hi) = target.model.bounds_m;
        let tol = 0.004;
        let mut n = 0;
        for p in env
            .points()
            .chunks(4)
            .filter(|p| p[3] == Label::Target as u8 as f32)
        {
            let world = world_from_ee * Point3::new(p[0] as f64, p[1] as f64, p[2] as f64);
            let q = object_from_world * world;
            for k in 0..3 {
                assert!(
                    q[k] >= lo[k] - tol && q[k] <= hi[k] + tol,
                    "seed {seed}: point {q:?} outside {lo:?}..{hi:?}"
                );
            }
            n += 1;
        }
        assert!(n > 50, "seed {seed}: {n} target points");
        // And a known world point comes out where the transform says: the target's centre.
        let centre_ee =
            world_from_ee.inverse() * Point3::from(target.world_from_object.translation.vector);
        let mean: Vector3<f64> = env
            .points()
            .chunks(4)
            .filter(|p| p[3] == 0.0)
            .map(|p| Vector3::new(p[0] as f64, p[1] as f64, p[2] as f64))
            .sum::<Vector3<f64>>()
            / n as f64;
        assert!(
            (mean - centre_ee.coords).norm() < target.model.footprint_radius_m() + 0.05,
            "seed {seed}: cloud centre {mean:?} vs {centre_ee:?}"
        );
    }
}

#[test]
fn observation_has_the_documented_shape_and_masks() {
    let cfg = EnvConfig {
        num_points: 1024,
        max_target_points: 256,
        ..Default::default()
    };
    let mut env = env_with(cfg);
    env.reset(4).unwrap();
    assert_eq!(env.points().len(), 4 * 1024);
    let targets = env.points().chunks(4).filter(|p| p[3] == 0.0).count();
    assert!(targets > 0 && targets <= 256, "{targets} target rows");
    assert!(env.points().chunks(4).all(|p| p[3] == 0.0 || p[3] == 1.0));
    assert!(env.points().iter().all(|v| v.is_finite()));
    assert_eq!(env.remaining(), 50);
    assert!(env.info.fresh_target_points > 0 && env.info.target_pixels >= 40);
}
