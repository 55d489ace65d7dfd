//! The grasp: when the cloud says the target is between the fingers (the trigger), what a
//! grasp does (close, lift in small IK steps, judge the lift), and the probe that tries one
//! and puts the scene back (hindsight labels: would closing now succeed?). Owns no observation.

use nalgebra::Point3;

use crate::episode::{StepInfo, Termination};
use crate::error::CoreError;
use crate::robot::body_pose;

use super::Env;
use super::arm::{move_arm, physics_substep};

const GRASP_CLOSE_S: f64 = 0.45;
const LIFT_STEPS: usize = 5;
const LIFT_STEP_M: f64 = 0.03;
/// Region between the finger pads, hand frame: |x| <= half width, |y| <= opening, z range.
const BETWEEN_FINGERS_HALF_X_M: f32 = 0.012;
const BETWEEN_FINGERS_HALF_Y_M: f32 = 0.04;
const BETWEEN_FINGERS_Z_M: (f32, f32) = (0.085, 0.100);

impl Env {
    /// Closes the fingers where the hand is, lifts, and ends the episode in `info`: success
    /// if the target came up past the success height.
    pub(super) fn execute_grasp(&mut self, info: &mut StepInfo) {
        let started = std::time::Instant::now();
        info.grasp_attempted = true;
        let sim = self.sim.as_mut().expect("env has a scene");
        let q_hold = sim.ids.arm_q(&sim.data);
        sim.data.ctrl_mut()[sim.ids.finger_actuator] = 0.0;
        sim.ids.set_arm_ctrl(&mut sim.data, &q_hold);
        let mut unstable = false;
        for _ in 0..(GRASP_CLOSE_S / self.cfg.timestep_s) as usize {
            unstable |= physics_substep(sim);
        }
        for _ in 0..LIFT_STEPS {
            let mut goal = body_pose(&sim.data, sim.ids.hand_body);
            goal.translation.vector.z += LIFT_STEP_M;
            let (q_now, ik) = sim.ik_from_here(&goal);
            unstable |= move_arm(sim, &self.cfg, &q_now, &ik.q, false).unstable;
        }
        let lifted = sim.target_lift();
        self.timings.grasp_s += started.elapsed().as_secs_f64();
        if unstable {
            info.end(Termination::Unstable);
        } else if lifted > self.cfg.success_lift_m {
            info.end(Termination::Success);
        } else {
            info.end(Termination::FailedGrasp);
        }
    }

    /// What a grasp asked now would end in (`step` with `grasp`: close where the hand is,
    /// lift), found by trying it and putting the scene back: the env is left bit for bit as it
    /// was (its later steps are those it would have taken without the probe), its cloud,
    /// counters and step timings untouched.
    pub fn probe_grasp(&mut self) -> Result<GraspProbe, CoreError> {
        if self.done || self.sim.is_none() {
            return Err(CoreError::EpisodeOver { env: self.id });
        }
        let before = self.sim.as_ref().expect("a scene").checkpoint();
        let timings = self.timings;
        let mut info = StepInfo::default();
        self.execute_grasp(&mut info);
        let lifted_m = self.sim.as_ref().expect("a scene").target_lift();
        self.timings = timings;
        let sim = self.sim.as_mut().expect("a scene");
        sim.rewind_to(&before).map_err(|source| CoreError::State {
            env: self.id,
            source,
        })?;
        Ok(GraspProbe {
            termination: info.termination.unwrap_or(Termination::FailedGrasp),
            lifted_m,
        })
    }

    /// Are enough of the cloud's target points between the finger pads to grasp now?
    pub(super) fn grasp_triggered(&self) -> bool {
        // 0 turns the trigger off: the env grasps only on request.
        if self.cfg.grasp_trigger_points == 0 {
            return false;
        }
        let Some(sim) = self.sim.as_ref() else {
            return false;
        };
        let kept = self.cloud.target_world.len();
        if kept == 0 {
            return false;
        }
        let ee_from_world = body_pose(&sim.data, sim.ids.hand_body).inverse();
        let between = self
            .cloud
            .target_world
            .iter()
            .filter(|p| {
                let q = ee_from_world * Point3::new(p[0] as f64, p[1] as f64, p[2] as f64);
                let (x, y, z) = (q.x as f32, q.y as f32, q.z as f32);
                x.abs() <= BETWEEN_FINGERS_HALF_X_M
                    && y.abs() <= BETWEEN_FINGERS_HALF_Y_M
                    && (BETWEEN_FINGERS_Z_M.0..=BETWEEN_FINGERS_Z_M.1).contains(&z)
            })
            .count();
        // Memory holds every target point seen until its reservoir fills, a uniform subset of
        // them after: the count scales by seen / kept (exact before, unbiased after).
        between as u128 * self.cloud.target_seen() as u128
            >= self.cfg.grasp_trigger_points as u128 * kept as u128
    }
}

/// The outcome of a probed grasp (`Env::probe_grasp`).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct GraspProbe {
    /// Success, failed grasp or unstable: how the episode would have ended.
    pub termination: Termination,
    /// How far the target rose above its resting height at the end of the lift.
    pub lifted_m: f64,
}

impl GraspProbe {
    pub fn success(&self) -> bool {
        self.termination == Termination::Success
    }
}
