//! A grasp probe says what a grasp asked at that step ends in, and leaves the env as it was:
//! an episode probed at every step goes on bit for bit as one never probed.

use hcg_core::env::GraspProbe;
use hcg_core::pool::{EnvPool, PoolConfig};
use hcg_core::scripted::TopDownGrasp;
use hcg_core::{CoreError, EnvConfig};

fn pool(seed: u64) -> EnvPool {
    let cfg = PoolConfig {
        num_envs: 2,
        threads: 1,
        seed,
        auto_reset: false,
        env: EnvConfig {
            max_obstacles: 2,
            num_points: 1024,
            max_target_points: 256,
            // Only asked grasps close the fingers, so the scripted approach runs to its end.
            grasp_trigger_points: 0,
            ..Default::default()
        },
    };
    EnvPool::new(cfg, &hcg_core::deps_dir()).expect("pool (did scripts/setup.sh run?)")
}

/// Bits of env `i`'s row: points, joints and info.
fn row(pool: &EnvPool, i: usize) -> (Vec<u32>, Vec<u32>, String) {
    let b = &pool.batch;
    (
        b.points_of(i).iter().map(|v| v.to_bits()).collect(),
        b.joints_of(i).iter().map(|v| v.to_bits()).collect(),
        format!("{:?}", b.infos[i]),
    )
}

/// Runs the scripted top-down grasp on env 0 of a pool seeded `seed` (env 1 beside it, never
/// grasping), probing both envs at every step; checks each probe against a grasp asked on a
/// copy of env 0 and the probed pool against one never probed. The probes of env 0.
fn probed_episode(seed: u64) -> Vec<GraspProbe> {
    let (mut probed, mut plain, mut asked) = (pool(seed), pool(seed), pool(seed));
    for p in [&mut probed, &mut plain, &mut asked] {
        p.reset(&[], None).unwrap();
    }
    let mut policy = TopDownGrasp::new(0);
    let mut outcomes = Vec::new();
    for _ in 0..60 {
        let probe = probed.probe_grasps(&[0, 1]).unwrap();
        // What a grasp asked now ends in, on a copy of the env (restored from its state).
        let state = probed.save_states(&[0]).unwrap();
        asked.restore_states(&[0], &[&state[0]]).unwrap();
        let info = asked
            .step_envs(&[0], &[[0.0; 6]], Some(&[true]))
            .unwrap()
            .infos[0];
        assert_eq!(Some(probe[0].termination), info.termination);
        assert_eq!(
            (probe[0].lifted_m as f32).to_bits(),
            info.lifted_m.to_bits()
        );
        outcomes.push(probe[0]);

        let (action, grasp) = policy.act(probed.env(0).unwrap());
        for p in [&mut probed, &mut plain] {
            p.step_envs(&[0, 1], &[action, action], Some(&[grasp, false]))
                .unwrap();
        }
        assert_eq!(
            row(&probed, 0),
            row(&plain, 0),
            "probed env 0 went on alike"
        );
        assert_eq!(
            row(&probed, 1),
            row(&plain, 1),
            "probed env 1 went on alike"
        );
        if probed.batch.infos[0].done || probed.batch.infos[1].done {
            break;
        }
    }
    outcomes
}

#[test]
fn probes_match_asked_grasps_and_leave_the_episode_unchanged() {
    // Scenes until one whose approach has states where closing fails and ones where it holds.
    let mut seen = Vec::new();
    for seed in 1..=8 {
        let outcomes = probed_episode(seed);
        let successes = outcomes.iter().filter(|o| o.success()).count();
        if successes > 0 && successes < outcomes.len() {
            return;
        }
        seen.push((seed, outcomes.len(), successes));
    }
    panic!("no scene with both outcomes (seed, probes, successes): {seen:?}");
}

#[test]
fn an_ended_episode_and_a_repeated_env_are_refused() {
    let mut p = pool(3);
    p.reset(&[], None).unwrap();
    assert!(matches!(
        p.probe_grasps(&[1, 1]),
        Err(CoreError::DuplicateEnv { env: 1 })
    ));
    p.step_envs(&[0], &[[0.0; 6]], Some(&[true])).unwrap();
    assert!(matches!(
        p.probe_grasps(&[0]),
        Err(CoreError::EpisodeOver { env: 0 })
    ));
}
