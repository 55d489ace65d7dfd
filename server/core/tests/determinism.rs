//! Same seed, same actions: bit-identical scenes and observations, whatever the thread count.

use std::sync::Arc;

use hcg_core::EnvConfig;
use hcg_core::pool::{EnvPool, PoolConfig};
use hcg_core::scripted::TopDownGrasp;

/// A rollout's observations and infos. With `hold`, every step's batch buffers stay shared
/// (as with a reply still being sent), so the pool must write each step into a copy; without,
/// it writes in place.
fn rollout(threads: usize, hold: bool) -> (Vec<Vec<f32>>, Vec<Vec<f32>>, Vec<String>) {
    let cfg = PoolConfig {
        num_envs: 3,
        threads,
        seed: 42,
        auto_reset: true,
        env: EnvConfig {
            num_points: 1024,
            max_target_points: 256,
            ..Default::default()
        },
    };
    let mut pool = EnvPool::new(cfg, &hcg_core::deps_dir()).unwrap();
    pool.reset(&[], None).unwrap();
    let mut policies: Vec<TopDownGrasp> = (0..3).map(|_| TopDownGrasp::new(0)).collect();
    let (mut points, mut joints, mut infos) = (
        vec![pool.batch.points.to_vec()],
        vec![pool.batch.joints.to_vec()],
        Vec::new(),
    );
    let mut held: Vec<Arc<Vec<f32>>> = Vec::new();
    for _ in 0..14 {
        let mut actions = vec![[0.0f32; 6]; 3];
        let mut grasp = vec![false; 3];
        for i in 0..3 {
            if pool.env(i).unwrap().is_done() {
                policies[i] = TopDownGrasp::new(0);
            }
            (actions[i], grasp[i]) = policies[i].act(pool.env(i).unwrap());
        }
        let batch = pool.step(&actions, Some(&grasp)).unwrap();
        points.push(batch.points.to_vec());
        joints.push(batch.joints.to_vec());
        infos.push(format!("{:?}", batch.infos));
        if hold {
            held.push(batch.points.clone());
            held.push(batch.joints.clone());
        }
    }
    if hold {
        // What was held was never written over.
        for (k, a) in held.chunks(2).enumerate() {
            assert_eq!(*a[0], points[k + 1], "held points of step {k} changed");
            assert_eq!(*a[1], joints[k + 1], "held joints of step {k} changed");
        }
    }
    (points, joints, infos)
}

#[test]
fn one_and_two_threads_give_bit_identical_rollouts() {
    let a = rollout(1, false);
    let b = rollout(2, true);
    assert_eq!(a.2, b.2, "infos differ");
    for (t, (x, y)) in a.0.iter().zip(&b.0).enumerate() {
        assert!(
            x.iter().zip(y).all(|(p, q)| p.to_bits() == q.to_bits()),
            "points differ at step {t}"
        );
    }
    for (x, y) in a.1.iter().zip(&b.1) {
        assert!(
            x.iter().zip(y).all(|(p, q)| p.to_bits() == q.to_bits()),
            "joints differ"
        );
    }
}

#[test]
fn scenes_are_a_function_of_the_seed() {
    let deps = hcg_core::deps_dir();
    let mut a = hcg_core::Env::new(0, EnvConfig::default(), &deps).unwrap();
    let mut b = hcg_core::Env::new(5, EnvConfig::default(), &deps).unwrap();
    a.reset(1234).unwrap();
    b.reset(99).unwrap();
    b.reset(1234).unwrap();
    let (oa, ob) = (a.objects(), b.objects());
    assert_eq!(oa.len(), ob.len());
    for (x, y) in oa.iter().zip(&ob) {
        assert_eq!(x.name, y.name);
        assert_eq!(x.world_from_object, y.world_from_object);
    }
    assert_eq!(a.arm_q(), b.arm_q());
    assert!(
        a.points()
            .iter()
            .zip(b.points())
            .all(|(p, q)| p.to_bits() == q.to_bits())
    );
}
