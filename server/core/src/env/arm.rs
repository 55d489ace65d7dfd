//! Arm control within a step: the action's hand goal through IK to joint targets, ramped over
//! the control step's physics substeps with contact checks after each. Owns no rendering and
//! no grasp.

use crate::config::EnvConfig;
use crate::episode::{StepInfo, Termination};
use crate::robot::{ARM_JOINTS, apply_delta, body_pose};

use super::Env;
use super::sim::Sim;

/// Share of a control step over which the joint targets ramp to the IK solution; the rest lets
/// the arm settle, so a step lands close to the pose it asked for.
const RAMP_FRACTION: f64 = 0.5;

pub(super) struct Moved {
    pub collision: bool,
    pub unstable: bool,
}

impl Env {
    /// Moves the hand by `delta` (clipped, `ee` frame) over one control step and ends the
    /// episode in `info` if the physics diverged, the arm collided or the target fell.
    pub(super) fn step_arm(&mut self, delta: &[f64; 6], info: &mut StepInfo) {
        let sim = self.sim.as_mut().expect("env has a scene");
        let goal = apply_delta(&body_pose(&sim.data, sim.ids.hand_body), delta);
        let t_ik = std::time::Instant::now();
        let (q_now, ik) = sim.ik_from_here(&goal);
        let t_physics = std::time::Instant::now();
        let moved = move_arm(sim, &self.cfg, &q_now, &ik.q, true);
        self.timings.ik_s += (t_physics - t_ik).as_secs_f64();
        self.timings.physics_s += t_physics.elapsed().as_secs_f64();
        if moved.unstable {
            info.end(Termination::Unstable);
        } else if moved.collision {
            info.end(Termination::Collision);
        } else if sim.target_dropped() {
            info.end(Termination::Dropped);
        }
    }
}

/// Moves the arm's position targets from `q_from` to `q_to` over one control step (smoothly
/// over the first `RAMP_FRACTION` of it, then holding), checking contacts after every substep
/// if `check_collision`.
pub(super) fn move_arm(
    sim: &mut Sim,
    cfg: &EnvConfig,
    q_from: &[f64; ARM_JOINTS],
    q_to: &[f64; ARM_JOINTS],
    check_collision: bool,
) -> Moved {
    let n = cfg.substeps();
    let ramp = ((n as f64) * RAMP_FRACTION).max(1.0);
    let mut moved = Moved {
        collision: false,
        unstable: false,
    };
    for k in 0..n {
        let s = ((k + 1) as f64 / ramp).min(1.0);
        let s = s * s * (3.0 - 2.0 * s);
        let q: [f64; ARM_JOINTS] = std::array::from_fn(|j| q_from[j] + s * (q_to[j] - q_from[j]));
        sim.ids.set_arm_ctrl(&mut sim.data, &q);
        if physics_substep(sim) {
            moved.unstable = true;
            return moved;
        }
        if check_collision && sim.robot_in_contact() {
            moved.collision = true;
            return moved;
        }
    }
    moved
}

/// One physics step; true when the physics diverged.
pub(super) fn physics_substep(sim: &mut Sim) -> bool {
    let before: i32 = sim.data.ffi().warning.iter().map(|w| w.number).sum();
    sim.record_forward_state();
    sim.data.step();
    let after: i32 = sim.data.ffi().warning.iter().map(|w| w.number).sum();
    after > before || !sim.data.qpos().iter().all(|v| v.is_finite())
}
