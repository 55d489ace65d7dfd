//! Scenes hold what was asked: exactly the drawn number of obstacles, the same for the same
//! seed.

mod common;

use common::env_with;
use hcg_core::EnvConfig;

#[test]
fn scenes_hold_exactly_the_asked_obstacle_count() {
    for n in [5, 7] {
        let mut env = env_with(EnvConfig {
            min_obstacles: n,
            max_obstacles: n,
            num_points: 256,
            max_target_points: 64,
            ..Default::default()
        });
        for seed in 0..12 {
            env.reset(300 + seed).unwrap();
            let objects = env.objects();
            let names: Vec<String> = objects.iter().map(|o| o.name.clone()).collect();
            assert_eq!(
                objects.iter().filter(|o| !o.is_target).count(),
                n,
                "seed {seed}: {names:?}"
            );
            assert!(objects[0].is_target && objects.len() == n + 1);
            // Resampling after a layout that did not fit is seeded too.
            env.reset(300 + seed).unwrap();
            let again: Vec<String> = env.objects().iter().map(|o| o.name.clone()).collect();
            assert_eq!(names, again, "seed {seed}");
        }
    }
}
