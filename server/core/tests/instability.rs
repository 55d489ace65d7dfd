//! A diverging simulation ends that env's episode as `unstable`; the pool and its other envs
//! step on, and an auto-reset brings the broken env back.

use hcg_core::pool::{EnvPool, PoolConfig};
use hcg_core::{EnvConfig, Termination};

#[test]
fn a_nan_state_in_one_env_ends_only_its_episode() {
    let cfg = PoolConfig {
        num_envs: 2,
        threads: 2,
        seed: 8,
        auto_reset: true,
        env: EnvConfig {
            max_obstacles: 2,
            num_points: 512,
            max_target_points: 128,
            ..Default::default()
        },
    };
    let mut pool = EnvPool::new(cfg, &hcg_core::deps_dir()).unwrap();
    pool.reset(&[], None).unwrap();
    // Corrupt env 1's state the way a blown-up solve would.
    let data = pool.env_mut(1).unwrap().sim_data_mut().unwrap();
    data.qvel_mut()[2] = f64::NAN;
    let batch = pool.step(&[[0.0; 6]; 2], None).unwrap();
    let (ok, broken) = (batch.infos[0], batch.infos[1]);
    assert!(!ok.done && ok.step == 1, "{ok:?}");
    assert!(
        broken.done && broken.termination == Some(Termination::Unstable),
        "{broken:?}"
    );
    assert_eq!(broken.reward, 0.0);
    assert!(batch.points.iter().all(|v| v.is_finite()));
    // Next step: env 1 auto-resets to a fresh scene, env 0 carries on.
    let batch = pool.step(&[[0.0; 6]; 2], None).unwrap();
    assert_eq!(batch.was_reset, vec![false, true]);
    assert_eq!((batch.infos[0].step, batch.infos[1].step), (2, 0));
    assert_eq!(batch.infos[1].episode, 2);
    let batch = pool.step(&[[0.0; 6]; 2], None).unwrap();
    assert!(batch.infos.iter().all(|i| !i.done));
    // MuJoCo's warning about the NaN went to the log, not to a file in the working directory.
    assert!(
        !std::path::Path::new("MUJOCO_LOG.TXT").exists(),
        "MuJoCo wrote MUJOCO_LOG.TXT into {:?}",
        std::env::current_dir().unwrap()
    );
}
