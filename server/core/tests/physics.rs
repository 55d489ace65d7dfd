//! Grasping and collisions on real scenes: the physics and the episode rules together.

mod common;

use common::{env_with, run_scripted};
use hcg_core::scripted::TopDownGrasp;
use hcg_core::{EnvConfig, Termination};

#[test]
fn scripted_top_down_grasp_lifts_an_isolated_object() {
    let mut env = env_with(EnvConfig {
        min_obstacles: 0,
        max_obstacles: 0,
        ..Default::default()
    });
    for seed in [1, 2, 3, 4, 5] {
        env.reset(seed).unwrap();
        let info = run_scripted(&mut env, &mut TopDownGrasp::new(0));
        assert_eq!(
            info.termination,
            Some(Termination::Success),
            "seed {seed}: {info:?}"
        );
        assert_eq!(info.reward, 1.0);
        assert!(
            info.lifted_m > 0.04,
            "seed {seed}: lifted only {} m",
            info.lifted_m
        );
        // The object really is in the hand: above the table and between the fingers.
        let target = env.objects()[0].world_from_object.translation.vector;
        let hand = env.world_from_ee().unwrap().translation.vector;
        assert!(target.z > 0.05, "seed {seed}: target at z {}", target.z);
        assert!(
            (target.xy() - hand.xy()).norm() < 0.06,
            "seed {seed}: target not under the hand"
        );
    }
    // The benchmark's accounting: five grasps timed as grasps, the resets' first frames left
    // out, so the parts are within the whole step (the timers nest inside it).
    let t = env.timings;
    assert!(t.grasp_s > 0.0 && t.physics_s > 0.0 && t.render_s > 0.0);
    let parts = t.physics_s + t.ik_s + t.grasp_s + t.render_s + t.cloud_s;
    assert!(parts <= t.total_s, "{t:?}");
}

#[test]
fn driving_the_hand_into_an_obstacle_is_a_collision() {
    // No automatic grasp, so the hand keeps pushing down onto the obstacle.
    let cfg = EnvConfig {
        min_obstacles: 3,
        max_obstacles: 3,
        grasp_trigger_points: usize::MAX,
        ..Default::default()
    };
    let mut env = env_with(cfg);
    env.reset(11).unwrap();
    let mut policy = TopDownGrasp::new(1);
    policy.depth_below_top_m = 0.15;
    let info = run_scripted(&mut env, &mut policy);
    assert_eq!(info.termination, Some(Termination::Collision), "{info:?}");
    assert_eq!(info.reward, -1.0);
    assert!(info.collision && !info.success);
}

#[test]
fn driving_the_hand_into_the_table_is_a_collision() {
    let cfg = EnvConfig {
        min_obstacles: 0,
        max_obstacles: 0,
        grasp_trigger_points: usize::MAX,
        ..Default::default()
    };
    let mut env = env_with(cfg);
    env.reset(5).unwrap();
    let mut info = None;
    for _ in 0..50 {
        // Straight along the hand's z axis, which looks at the target and so down at the table.
        let i = *env.step(&[0.0, 0.0, 0.1, 0.0, 0.0, 0.0], false).unwrap();
        if i.done {
            info = Some(i);
            break;
        }
    }
    let info = info.expect("episode ended");
    assert_eq!(info.termination, Some(Termination::Collision), "{info:?}");
    assert_eq!(info.reward, -1.0);
}

#[test]
fn explicit_grasp_in_the_air_fails_cleanly_and_timeout_ends_episodes() {
    let mut env = env_with(EnvConfig {
        min_obstacles: 0,
        max_obstacles: 2,
        ..Default::default()
    });
    env.reset(21).unwrap();
    let info = *env.step(&[0.0; 6], true).unwrap();
    assert!(info.grasp_attempted);
    assert_eq!(info.termination, Some(Termination::FailedGrasp));
    assert_eq!(info.reward, 0.0);
    assert!(
        env.step(&[0.0; 6], false).is_err(),
        "stepping a finished episode must be refused"
    );

    let mut env = env_with(EnvConfig {
        horizon: 3,
        ..Default::default()
    });
    env.reset(22).unwrap();
    let infos: Vec<_> = (0..3)
        .map(|_| *env.step(&[0.0; 6], false).unwrap())
        .collect();
    assert!(!infos[1].done);
    assert_eq!(infos[2].termination, Some(Termination::Timeout));
    assert_eq!(env.remaining(), 0);
}

#[test]
fn non_finite_actions_are_refused_and_change_nothing() {
    let mut env = env_with(EnvConfig::default());
    env.reset(3).unwrap();
    let before = env.arm_q().unwrap();
    let err = env
        .step(&[0.0, f32::NAN, 0.0, 0.0, 0.0, 0.0], false)
        .unwrap_err();
    assert!(err.to_string().contains("action[1]"), "{err}");
    assert_eq!(env.arm_q().unwrap(), before);
    assert_eq!(env.steps_taken(), 0);
    env.step(&[0.0; 6], false).unwrap();
}

#[test]
fn joint_ranges_are_the_compiled_robots_and_hold_the_start_pose() {
    use hcg_core::hand::FINGER_OPEN_M;
    use hcg_core::robot::{HOME_Q, robot_joint_ranges};

    let cfg = EnvConfig::default();
    let ranges = robot_joint_ranges(&cfg, &hcg_core::deps_dir()).expect("robot compiles");
    // assets/mjcf/panda.xml: joint 4's range is all negative, the fingers travel 0..open.
    assert_eq!(ranges[3], [-3.0718, -0.0698]);
    assert_eq!(ranges[7], [0.0, FINGER_OPEN_M]);
    assert_eq!(ranges[8], [0.0, FINGER_OPEN_M]);
    for (j, &[lo, hi]) in ranges.iter().enumerate() {
        assert!(
            lo.is_finite() && hi.is_finite() && lo < hi,
            "joint {j}: {lo}..{hi}"
        );
    }
    for j in 0..7 {
        assert!(
            (ranges[j][0]..=ranges[j][1]).contains(&HOME_Q[j]),
            "home of joint {j}"
        );
    }
    // A reset's observation (the start pose, fingers open) lies within them.
    let mut env = env_with(cfg);
    for seed in [1, 2, 3] {
        env.reset(seed).unwrap();
        for (j, &q) in env.joints().iter().enumerate() {
            let [lo, hi] = ranges[j];
            assert!(
                (lo as f32..=hi as f32).contains(&q),
                "seed {seed}, joint {j}: {q} outside {lo}..{hi}"
            );
        }
    }
}
