//! Which of MuJoCo's contacts count for the robot: the one filter both the env (a collision
//! ends the approach) and the expert (a plan must be free of them) apply. Reads contacts;
//! never steps the simulation.

use std::sync::Arc;

use mujoco_rs::mujoco_c::mj_collision;
use mujoco_rs::prelude::*;
use mujoco_rs::wrappers::mj_model::traits::ModelType;

use crate::episode::{BodyClass, is_collision};
use crate::robot::{ARM_JOINTS, RobotIds, pose_arm};

/// Does a robot link touch an obstacle or the table (or the target too, if `target_counts`)
/// in `data`'s current contacts? Contacts with a positive distance (within the margin only)
/// do not count.
pub fn robot_touches<M: ModelType>(
    data: &MjData<M>,
    body_class: &[BodyClass],
    target_counts: bool,
) -> bool {
    let geom_body = data.model().geom_bodyid();
    data.contact().iter().any(|c| {
        if c.geom1 < 0 || c.geom2 < 0 || c.dist > 0.0 {
            return false;
        }
        let a = body_class[geom_body[c.geom1 as usize] as usize];
        let b = body_class[geom_body[c.geom2 as usize] as usize];
        is_collision(a, b)
            || (target_counts
                && matches!(
                    (a, b),
                    (BodyClass::Robot, BodyClass::Target) | (BodyClass::Target, BodyClass::Robot)
                ))
    })
}

/// The first configuration of `path` (fingers open) at which a robot link touches an obstacle
/// or the table under MuJoCo's own collision detection; the target too unless `allow_target`.
/// The scratch data must hold the scene's current object poses.
pub fn first_contact(
    scratch: &mut MjData<Arc<MjModel>>,
    ids: &RobotIds,
    body_class: &[BodyClass],
    path: &[[f64; ARM_JOINTS]],
    allow_target: bool,
) -> Option<usize> {
    path.iter().position(|q| {
        pose_arm(scratch, ids, q);
        // SAFETY: model and data belong together; pose_arm ran the kinematics.
        unsafe {
            let m = scratch.model().ffi() as *const _;
            let d = scratch.ffi_mut() as *mut _;
            mj_collision(m, d);
        }
        robot_touches(scratch, body_class, !allow_target)
    })
}
