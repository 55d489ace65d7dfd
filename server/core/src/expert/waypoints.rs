//! From joint paths to env steps: the straight approach legs by IK, denser joint waypoints for
//! contact checks, hand poses spaced as far apart as one env step may move, and the actions
//! between them.

use std::sync::Arc;

use mujoco_rs::prelude::*;
use nalgebra::{Isometry3, Translation3, Vector3};

use super::chomp::Q;
use super::goal_set::Goal;
use super::params::PlannerParams;
use crate::robot::{ARM_JOINTS, IkParams, RobotIds, body_pose, delta_between, pose_arm, solve_ik};

/// The env actions that take the hand from `hand_now` through `poses`, one per pose.
pub(super) fn actions_along(hand_now: &Isometry3<f64>, poses: &[Isometry3<f64>]) -> Vec<[f64; 6]> {
    let mut from = *hand_now;
    poses
        .iter()
        .map(|to| {
            let a = delta_between(&from, to);
            from = *to;
            a
        })
        .collect()
}

/// The rest of the grasp's approach from a hand on its corridor: poses on the approach axis in
/// the grasp's orientation, from one step ahead of the hand's depth along it to the grasp, at
/// most `approach_step_m` apart (the first step also takes the hand back onto the axis, so it
/// arrives as a full approach would); the joint path by IK at every pose from `q_now`, and the
/// poses. None when the IK loses the line.
pub(super) fn straight_on(
    scratch: &mut MjData<Arc<MjModel>>,
    ids: &RobotIds,
    q_now: &Q,
    hand_now: &Isometry3<f64>,
    grasp: &Isometry3<f64>,
    ik: &IkParams,
    params: &PlannerParams,
) -> Option<(Vec<Q>, Vec<Isometry3<f64>>)> {
    let axis = grasp.rotation * Vector3::z();
    let behind = (grasp.translation.vector - hand_now.translation.vector)
        .dot(&axis)
        .max(0.0);
    let steps = ((behind / params.approach_step_m).ceil() as usize).max(1);
    let mut path = vec![*q_now];
    let mut poses = Vec::with_capacity(steps);
    let mut q = *q_now;
    for k in 1..=steps {
        let left = behind * (steps - k) as f64 / steps as f64;
        let pose = Isometry3::from_parts(
            Translation3::from(grasp.translation.vector - axis * left),
            grasp.rotation,
        );
        let sol = solve_ik(scratch, ids, &q, &pose, ik);
        if !sol.converged(ik) {
            return None;
        }
        q = sol.q;
        path.push(q);
        poses.push(pose);
    }
    Some((path, poses))
}

/// The straight approach from the standoff to the grasp, by IK at a few points along it.
pub(super) fn approach_path(
    scratch: &mut MjData<Arc<MjModel>>,
    ids: &RobotIds,
    goal: &Goal,
    ik: &IkParams,
) -> Option<Vec<Q>> {
    let mut path = vec![goal.q_standoff];
    let mut q = goal.q_standoff;
    for k in 1..=4 {
        let s = k as f64 / 4.0;
        let pose = Isometry3::from_parts(
            Translation3::from(
                goal.standoff
                    .translation
                    .vector
                    .lerp(&goal.grasp.translation.vector, s),
            ),
            goal.grasp.rotation,
        );
        let sol = solve_ik(scratch, ids, &q, &pose, ik);
        if !sol.converged(ik) {
            return None;
        }
        q = sol.q;
        path.push(q);
    }
    let last = path.last_mut().expect("four points");
    *last = goal.q_grasp;
    Some(path)
}

/// Joint waypoints no further apart than `max_rad` in any joint.
pub fn densify(path: &[Q], max_rad: f64) -> Vec<Q> {
    let mut out = vec![path[0]];
    for pair in path.windows(2) {
        let gap = (0..ARM_JOINTS)
            .map(|j| (pair[1][j] - pair[0][j]).abs())
            .fold(0.0, f64::max);
        let k = ((gap / max_rad).ceil() as usize).max(1);
        for i in 1..=k {
            let s = i as f64 / k as f64;
            out.push(std::array::from_fn(|j| {
                pair[0][j] + s * (pair[1][j] - pair[0][j])
            }));
        }
    }
    out
}

/// Hand poses for the env's steps: along `to_standoff` at most `step_m` / `step_rad` apart,
/// the standoff itself, then along `approach` at most `approach_step_m` apart; the last is the
/// grasp.
pub(super) fn env_steps(
    scratch: &mut MjData<Arc<MjModel>>,
    ids: &RobotIds,
    to_standoff: &[Q],
    approach: &[Q],
    hand_now: &Isometry3<f64>,
    goal: &Goal,
    params: &PlannerParams,
) -> Vec<Isometry3<f64>> {
    let mut hand_poses = |path: &[Q]| -> Vec<Isometry3<f64>> {
        densify(path, 0.01)
            .iter()
            .map(|q| {
                pose_arm(scratch, ids, q);
                body_pose(scratch, ids.hand_body)
            })
            .collect()
    };
    let main = hand_poses(to_standoff);
    let last_leg = hand_poses(approach);
    let mut out = Vec::new();
    let mut last = *hand_now;
    spaced(&main, &mut last, params.step_m, params.step_rad, &mut out);
    if let Some(end) = out.last_mut() {
        *end = goal.standoff;
    } else {
        out.push(goal.standoff);
    }
    last = goal.standoff;
    spaced(
        &last_leg,
        &mut last,
        params.approach_step_m,
        params.step_rad,
        &mut out,
    );
    match out.last_mut() {
        Some(end) if (end.translation.vector - goal.standoff.translation.vector).norm() > 1e-6 => {
            *end = goal.grasp
        }
        _ => out.push(goal.grasp),
    }
    out
}

/// Appends poses of `dense` so that consecutive ones are at most `step_m` / `step_rad` apart
/// (the last of `dense` always included).
fn spaced(
    dense: &[Isometry3<f64>],
    last: &mut Isometry3<f64>,
    step_m: f64,
    step_rad: f64,
    out: &mut Vec<Isometry3<f64>>,
) {
    let far = |a: &Isometry3<f64>, b: &Isometry3<f64>| {
        (a.translation.vector - b.translation.vector).norm() > step_m
            || a.rotation.angle_to(&b.rotation) > step_rad
    };
    for (i, pose) in dense.iter().enumerate() {
        let is_last = i + 1 == dense.len();
        let next_too_far = dense.get(i + 1).is_none_or(|n| far(last, n));
        let moved = (pose.translation.vector - last.translation.vector).norm() > 1e-4
            || last.rotation.angle_to(&pose.rotation) > 1e-3;
        if moved && (next_too_far || is_last) {
            out.push(*pose);
            *last = *pose;
        }
    }
}
