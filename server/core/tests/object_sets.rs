//! Every object of every set compiles, settles and stays on the table.

use std::sync::Arc;

use hcg_core::objects::{ObjectSet, Split, catalogue};
use hcg_core::{Env, EnvConfig};

fn check_set(set: ObjectSet) {
    let deps = hcg_core::deps_dir();
    let objects = catalogue(set, Split::All, &deps).unwrap();
    assert!(!objects.is_empty());
    let cfg = EnvConfig {
        object_set: set,
        min_obstacles: 0,
        max_obstacles: 0,
        num_points: 256,
        max_target_points: 256,
        ..Default::default()
    };
    for obj in objects {
        let mut env =
            Env::with_catalogue(0, cfg.clone(), &deps, Arc::new(vec![obj.clone()]), 0).unwrap();
        env.reset(17)
            .unwrap_or_else(|e| panic!("{}: {e}", obj.name));
        let rest = env.objects()[0].world_from_object;
        for _ in 0..4 {
            env.step(&[0.0; 6], false).unwrap();
        }
        let now = env.objects()[0].world_from_object;
        let moved = (now.translation.vector - rest.translation.vector).norm();
        assert!(
            moved < 0.005,
            "{} moved {moved} m while nothing touched it",
            obj.name
        );
        assert!(
            now.translation.vector.z > 0.0,
            "{} fell through the table",
            obj.name
        );
        let tilt = (now.rotation * nalgebra::Vector3::z()).z;
        assert!(tilt > 0.95, "{} tipped over (up axis z = {tilt})", obj.name);
    }
}

#[test]
fn procedural_objects_settle_and_stay() {
    check_set(ObjectSet::Procedural);
}

#[test]
fn household_objects_settle_and_stay() {
    check_set(ObjectSet::Household);
}
