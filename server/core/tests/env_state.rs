//! A saved env state restored into the same env, or into an env of another pool stepped on
//! another number of threads, continues bit for bit as the original for the same actions,
//! through the grasp's close and lift; blobs that are damaged or from other options are
//! refused and change nothing.

use hcg_core::env_state::{EnvState, StateError};
use hcg_core::pool::{EnvPool, PoolConfig};
use hcg_core::scripted::TopDownGrasp;
use hcg_core::{CoreError, EnvConfig};

fn env_cfg() -> EnvConfig {
    EnvConfig {
        max_obstacles: 3,
        num_points: 1024,
        max_target_points: 256,
        ..Default::default()
    }
}

fn pool(num_envs: usize, threads: usize, seed: u64, env: EnvConfig) -> EnvPool {
    let cfg = PoolConfig {
        num_envs,
        threads,
        seed,
        auto_reset: true,
        env,
    };
    EnvPool::new(cfg, &hcg_core::deps_dir()).expect("pool (did scripts/setup.sh run?)")
}

/// One env's row after a call: points, joints, info, steps left, and its depth frame, as bits.
#[derive(Debug, PartialEq)]
struct Row {
    points: Vec<u32>,
    joints: Vec<u32>,
    info: String,
    remaining: u32,
    depth: Vec<u32>,
    labels: Vec<u8>,
}

fn row(pool: &EnvPool, i: usize) -> Row {
    let b = &pool.batch;
    let frame = pool.env(i).unwrap().frame();
    Row {
        points: b.points_of(i).iter().map(|v| v.to_bits()).collect(),
        joints: b.joints_of(i).iter().map(|v| v.to_bits()).collect(),
        info: format!("{:?}", b.infos[i]),
        remaining: b.remaining[i],
        depth: frame.depth_m.iter().map(|v| v.to_bits()).collect(),
        labels: frame.labels.clone(),
    }
}

/// Steps env `i` of `pool` alone with the scripted policy until its episode ends or `max`
/// steps, asking for the grasp at the last step; the actions and rows.
fn continue_scripted(
    pool: &mut EnvPool,
    i: usize,
    max: usize,
) -> (Vec<([f32; 6], bool)>, Vec<Row>) {
    let mut policy = TopDownGrasp::new(0);
    let (mut actions, mut rows) = (Vec::new(), Vec::new());
    for k in 0..max {
        let (a, g) = policy.act(pool.env(i).unwrap());
        let g = g || k + 1 == max;
        pool.step_envs(&[i], &[a], Some(&[g])).unwrap();
        actions.push((a, g));
        rows.push(row(pool, i));
        if pool.batch.infos[i].done {
            break;
        }
    }
    (actions, rows)
}

fn replay(pool: &mut EnvPool, i: usize, actions: &[([f32; 6], bool)]) -> Vec<Row> {
    actions
        .iter()
        .map(|&(a, g)| {
            pool.step_envs(&[i], &[a], Some(&[g])).unwrap();
            row(pool, i)
        })
        .collect()
}

#[test]
fn a_restored_env_continues_bit_for_bit_in_the_same_env_and_across_pools_and_threads() {
    let mut a = pool(2, 1, 5, env_cfg());
    a.reset(&[], None).unwrap();
    // A prefix of scripted steps, env 1 kept a step behind so the two envs differ.
    let mut policies = [TopDownGrasp::new(0), TopDownGrasp::new(0)];
    for k in 0..4 {
        let ids: Vec<usize> = if k == 0 { vec![0] } else { vec![0, 1] };
        let acts: Vec<[f32; 6]> = ids
            .iter()
            .map(|&i| policies[i].act(a.env(i).unwrap()).0)
            .collect();
        a.step_envs(&ids, &acts, None).unwrap();
    }
    let saved_row = row(&a, 0);
    let blobs = a.save_states(&[0, 1]).unwrap();
    assert!(!a.batch.infos[0].done, "{:?}", a.batch.infos[0]);
    let (actions, original) = continue_scripted(&mut a, 0, 30);
    let last = original.last().unwrap();
    assert!(
        last.info.contains("grasp_attempted: true"),
        "the continuation ends in a grasp: {}",
        last.info
    );

    // The same env.
    a.restore_states(&[0], &[&blobs[0]]).unwrap();
    assert_eq!(row(&a, 0), saved_row, "the restored observation");
    assert_eq!(replay(&mut a, 0, &actions), original, "same env");

    // An env of another pool (other seed, other size, two threads), whose scene differs.
    let mut b = pool(3, 2, 99, env_cfg());
    b.reset(&[], None).unwrap();
    b.restore_states(&[2, 0], &[&blobs[0], &blobs[1]]).unwrap();
    assert_eq!(
        row(&b, 2),
        saved_row,
        "the restored observation in another pool"
    );
    assert!(!b.batch.was_reset[2]);
    assert_eq!(
        replay(&mut b, 2, &actions),
        original,
        "another pool, two threads"
    );
    // Restoring again into an env already on that scene skips the rebuild, and still matches.
    b.restore_states(&[2], &[&blobs[0]]).unwrap();
    assert_eq!(replay(&mut b, 2, &actions), original, "again, scene kept");
}

#[test]
fn damaged_foreign_and_incompatible_states_are_refused_and_change_nothing() {
    let mut a = pool(1, 1, 3, env_cfg());
    a.reset(&[], None).unwrap();
    a.step(&[[0.0, 0.0, 0.01, 0.0, 0.0, 0.0]], None).unwrap();
    let blob = a.save_states(&[0]).unwrap().remove(0);
    let before = row(&a, 0);
    let refused = |pool: &mut EnvPool, bad: &[u8]| match pool.restore_states(&[0], &[bad]) {
        Err(CoreError::State { env: 0, source }) => source,
        other => panic!("expected a refusal, got {:?}", other.map(|_| ())),
    };
    let mut flipped = blob.clone();
    let mid = blob.len() / 2;
    flipped[mid] ^= 1;
    assert_eq!(refused(&mut a, &flipped), StateError::Corrupted);
    assert!(matches!(
        refused(&mut a, &blob[..blob.len() - 1]),
        StateError::Truncated { .. }
    ));
    let mut foreign = blob.clone();
    foreign[8] = 9;
    assert_eq!(
        refused(&mut a, &foreign),
        StateError::Version {
            found: 9,
            reads: hcg_core::env_state::FORMAT_VERSION
        }
    );
    assert_eq!(refused(&mut a, b"not a state"), StateError::BadMagic);
    assert_eq!(row(&a, 0), before, "a refused restore changed the env");

    let mut other = pool(
        1,
        1,
        3,
        EnvConfig {
            num_points: 512,
            ..env_cfg()
        },
    );
    other.reset(&[], None).unwrap();
    assert!(matches!(
        refused(&mut other, &blob),
        StateError::Incompatible(_)
    ));
    // An env never reset has no state to save.
    let mut fresh = pool(1, 1, 3, env_cfg());
    assert!(matches!(
        fresh.save_states(&[0]),
        Err(CoreError::NoEpisode { env: 0 })
    ));
    // ... but takes one.
    fresh.restore_states(&[0], &[&blob]).unwrap();
    assert_eq!(row(&fresh, 0), before);
    assert_eq!(EnvState::decode(&blob).unwrap().info, fresh.batch.infos[0]);
}
