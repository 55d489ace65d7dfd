//! A scripted top-down grasp that reads the true object poses: the demo policy of the main job
//! and the driver of the physics tests. Not a baseline for learning (it sees privileged state).

use nalgebra::{Isometry3, Translation3, UnitQuaternion, Vector3};

use crate::env::Env;
use crate::hand::TCP_IN_HAND_M;
use crate::robot::delta_between;

/// Where the scripted hand goes.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Phase {
    /// Above the object, fingers aligned with its narrow side.
    PreGrasp,
    /// Down to the grasp height.
    Descend,
    /// Ask for the grasp.
    Grasp,
}

/// Top-down approach to object `object` (0 is the target) of an env's scene.
#[derive(Clone, Debug)]
pub struct TopDownGrasp {
    pub object: usize,
    pub phase: Phase,
    /// TCP height above the grasp point in the pre-grasp pose.
    pub approach_height_m: f64,
    /// How far below the object's top the TCP goes (drive it far below to hit the object).
    pub depth_below_top_m: f64,
}

impl TopDownGrasp {
    pub fn new(object: usize) -> Self {
        Self {
            object,
            phase: Phase::PreGrasp,
            approach_height_m: 0.12,
            depth_below_top_m: 0.025,
        }
    }

    /// The hand pose this phase aims at.
    pub fn goal(&self, env: &Env) -> Option<Isometry3<f64>> {
        let objects = env.objects();
        let obj = objects.get(self.object)?;
        let pose = obj.world_from_object;
        let hi = obj.model.bounds_m.1;
        // Top of the object in the world (upright objects: body z is world z).
        let top_z = pose.translation.vector.z + hi[2];
        let tcp_z = (top_z - self.depth_below_top_m).max(0.018);
        let yaw_obj = pose.rotation.euler_angles().2 + obj.model.grasp_axis_yaw();
        // Hand y (finger motion) along the object's narrow axis, z down. A parallel gripper is
        // symmetric under a half turn, so take whichever of the two yaws is nearer the hand's
        // (the other may be past joint 7's limit).
        let candidate = |yaw: f64| {
            UnitQuaternion::from_axis_angle(&Vector3::z_axis(), yaw - std::f64::consts::FRAC_PI_2)
                * UnitQuaternion::from_axis_angle(&Vector3::x_axis(), std::f64::consts::PI)
        };
        let (a, b) = (
            candidate(yaw_obj),
            candidate(yaw_obj + std::f64::consts::PI),
        );
        let hand_rot = match (env.world_from_ee(), env.arm_q()) {
            (Some(h), Some(q)) => {
                // Joint 7 turns the hand about its own z: the twist a yaw needs must stay
                // inside joint 7's range (+-2.897 rad), else the nearer yaw is unreachable.
                let cost = |c: &UnitQuaternion<f64>| {
                    let twist = (h.rotation.inverse() * c).scaled_axis().z;
                    let j7 = q[6] + twist;
                    h.rotation.angle_to(c) + if j7.abs() > 2.75 { 10.0 } else { 0.0 }
                };
                if cost(&b) < cost(&a) { b } else { a }
            }
            _ => a,
        };
        let lift = if self.phase == Phase::PreGrasp {
            self.approach_height_m
        } else {
            0.0
        };
        let tcp = Vector3::new(
            pose.translation.vector.x,
            pose.translation.vector.y,
            tcp_z + lift,
        );
        let hand_origin = tcp - hand_rot * Vector3::from(TCP_IN_HAND_M);
        Some(Isometry3::from_parts(
            Translation3::from(hand_origin),
            hand_rot,
        ))
    }

    /// The next action and whether to ask for the grasp.
    pub fn act(&mut self, env: &Env) -> ([f32; 6], bool) {
        let (Some(goal), Some(hand)) = (self.goal(env), env.world_from_ee()) else {
            return ([0.0; 6], false);
        };
        let d = delta_between(&hand, &goal);
        let pos_err = (d[0] * d[0] + d[1] * d[1] + d[2] * d[2]).sqrt();
        let rot_err = (d[3] * d[3] + d[4] * d[4] + d[5] * d[5]).sqrt();
        match self.phase {
            Phase::PreGrasp if pos_err < 0.01 && rot_err < 0.05 => self.phase = Phase::Descend,
            Phase::Descend if pos_err < 0.006 => self.phase = Phase::Grasp,
            _ => {}
        }
        if self.phase == Phase::Grasp {
            return ([0.0; 6], true);
        }
        let goal = self.goal(env).expect("object exists");
        let d = delta_between(&hand, &goal);
        // Move at most 6 cm and 0.3 rad a step so the IK and the controller keep up.
        let t = Vector3::new(d[0], d[1], d[2]);
        let r = Vector3::new(d[3], d[4], d[5]);
        let t = if t.norm() > 0.06 {
            t * (0.06 / t.norm())
        } else {
            t
        };
        let r = if r.norm() > 0.3 {
            r * (0.3 / r.norm())
        } else {
            r
        };
        (
            [
                t.x as f32, t.y as f32, t.z as f32, r.x as f32, r.y as f32, r.z as f32,
            ],
            false,
        )
    }
}
