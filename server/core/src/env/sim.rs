//! The compiled scene of one episode: MuJoCo's model and data, where the robot and the objects
//! live in them, and the few facts of the scene the episode rules read (target height, robot
//! contacts). Built by `build`; stepped by `arm` and `grasp`.

use std::sync::Arc;

use mujoco_rs::prelude::*;
use nalgebra::{Isometry3, Point3, Vector3};

use crate::contact::robot_touches;
use crate::episode::BodyClass;
use crate::hand::{FINGER_HALF_M, FINGER_OPEN_M, FINGER_ROOT_Z_M, FINGER_TIP_Z_M, TCP_IN_HAND_M};
use crate::mjcf::{PlacedObject, TABLE_TOP_Z_M};
use crate::robot::{ARM_JOINTS, IkParams, IkSolution, RobotIds, body_pose, solve_ik};

pub(super) struct Sim {
    pub data: MjData<Arc<MjModel>>,
    /// A second MjData of the same model for IK, so planning never disturbs the state.
    pub scratch: MjData<Arc<MjModel>>,
    pub ids: RobotIds,
    /// Model geom id -> camera label.
    pub geom_labels: Vec<u8>,
    /// Model body id -> contact class.
    pub body_class: Vec<BodyClass>,
    pub layout: Vec<PlacedObject>,
    pub object_bodies: Vec<usize>,
    pub target_rest_z_m: f64,
    /// The MJCF text the model was compiled from (for tools that rebuild the scene elsewhere).
    pub xml: String,
    /// MuJoCo's integration state (`STATE_SPEC`) at which `data`'s derived quantities (poses,
    /// contacts) were last computed: the state before the last `mj_step`, whose forward pass
    /// they come from, or the start pose's `mj_forward`. Saving an env needs it, since what a
    /// step reads of the hand's pose before its first substep is that pass's (`snapshot`).
    pub forward_state: Vec<f64>,
}

/// Farthest a point of the open finger pads lies from the TCP: the pads span x +-half width,
/// y out to the opening plus the pad's thickness, z from the finger roots to the tips.
fn finger_reach_m() -> f64 {
    let x = FINGER_HALF_M[0];
    let y = FINGER_OPEN_M + 2.0 * FINGER_HALF_M[1];
    let z = (TCP_IN_HAND_M[2] - FINGER_ROOT_Z_M).max(FINGER_TIP_Z_M - TCP_IN_HAND_M[2]);
    (x * x + y * y + z * z).sqrt()
}
/// Slack beyond the pads' reach before a probe is skipped (objects move a little as the
/// fingers close).
const REACH_MARGIN_M: f64 = 0.03;

/// The parts of MuJoCo's state an env saves: everything `mj_step` reads
/// (`mjSTATE_INTEGRATION`: time, positions, velocities, activations, history, warm start,
/// controls, applied forces, equality flags, mocap, user data, plugin state).
pub const STATE_SPEC: u32 = MjtState::mjSTATE_INTEGRATION as u32;

impl Sim {
    /// Records the state now as the one `data`'s derived quantities come from (after an
    /// `mj_forward`, or before an `mj_step`).
    pub fn record_forward_state(&mut self) {
        let n = self.data.model().state_size(STATE_SPEC);
        self.forward_state.resize(n, 0.0);
        self.data
            .read_state_into(STATE_SPEC, &mut self.forward_state);
    }

    /// IK (on the scratch data, default parameters) from the arm's current configuration to
    /// the hand pose `goal`: the current configuration and the solution.
    pub fn ik_from_here(&mut self, goal: &Isometry3<f64>) -> ([f64; ARM_JOINTS], IkSolution) {
        let q_now = self.ids.arm_q(&self.data);
        let ik = solve_ik(
            &mut self.scratch,
            &self.ids,
            &q_now,
            goal,
            &IkParams::default(),
        );
        (q_now, ik)
    }

    /// Does a robot link touch an obstacle or the table now (the target does not count)?
    pub fn robot_in_contact(&self) -> bool {
        robot_touches(&self.data, &self.body_class, false)
    }

    /// The grasp point between the finger pads, world frame.
    pub fn tcp_position(&self) -> Vector3<f64> {
        let hand = body_pose(&self.data, self.ids.hand_body);
        (hand * Point3::from(TCP_IN_HAND_M)).coords
    }

    /// Is the target beyond anything the fingers can close on: its centre farther from the
    /// grasp point than its own bounding radius plus the reach of the open finger pads (every
    /// point of the pads lies within `finger_reach_m` of the TCP) and a margin?
    pub fn target_out_of_reach(&self) -> bool {
        let (lo, hi) = self.layout[0].model.bounds_m;
        let radius = (0..3)
            .map(|k| lo[k].abs().max(hi[k].abs()).powi(2))
            .sum::<f64>()
            .sqrt();
        let centre = Vector3::from(self.data.xpos()[self.object_bodies[0]]);
        (centre - self.tcp_position()).norm() > radius + finger_reach_m() + REACH_MARGIN_M
    }

    /// Height the target rose above where it rested at the start of the episode.
    pub fn target_lift(&self) -> f64 {
        self.data.xpos()[self.object_bodies[0]][2] - self.target_rest_z_m
    }

    pub fn target_dropped(&self) -> bool {
        self.data.xpos()[self.object_bodies[0]][2] < TABLE_TOP_Z_M - 0.02
    }
}
