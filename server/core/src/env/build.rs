//! Scene building: draw a layout from the seed, compile it in MuJoCo, let the objects settle,
//! and find a start pose from which the target is in reach and in view; redraw what fails.
//! Runs once per reset; owns no episode rules.

use std::sync::Arc;

use mujoco_rs::prelude::*;
use nalgebra::Vector3;

use crate::episode::BodyClass;
use crate::error::CoreError;
use crate::hand::FINGER_OPEN_M;
use crate::mjcf::{object_body_name, scene_xml};
use crate::render::Label;
use crate::rng::Rng;
use crate::robot::{HOME_Q, IkParams, RobotIds, solve_ik};
use crate::scene::{sample_layout, sample_start_pose};

use super::Env;
use super::sim::Sim;

const MAX_SCENE_ATTEMPTS: usize = 40;
const START_POSE_ATTEMPTS: usize = 8;
const SETTLE_S: f64 = 0.4;
/// An object that moves more than this while settling was not placed stably.
const SETTLE_TOLERANCE_M: f64 = 0.015;
/// ... and one that moves more than this in the last 0.1 s of settling is still rolling.
const SETTLED_DRIFT_M: f64 = 0.002;
/// Start pose sanity check: TCP distance to the target.
const START_DISTANCE_M: (f64, f64) = (0.2, 0.65);

/// Why a drawn scene was not used: draw another, or give up.
enum Reject {
    Retry(String),
    Fatal(CoreError),
}

impl From<CoreError> for Reject {
    fn from(e: CoreError) -> Self {
        Reject::Fatal(e)
    }
}

impl Env {
    /// The first scene drawn from `seed` that compiles, settles and has a good start pose,
    /// with the renderer bound to its model.
    pub(super) fn build_scene(&mut self, seed: u64) -> Result<Sim, CoreError> {
        let mut rng = Rng::new(seed);
        let mut last = String::from("none");
        for _ in 0..MAX_SCENE_ATTEMPTS {
            match self.try_scene(seed, &mut rng) {
                Ok(sim) => return Ok(sim),
                Err(Reject::Retry(why)) => last = why,
                Err(Reject::Fatal(e)) => return Err(e),
            }
        }
        Err(CoreError::SceneRejected {
            seed,
            attempts: MAX_SCENE_ATTEMPTS,
            last,
        })
    }

    fn try_scene(&mut self, seed: u64, rng: &mut Rng) -> Result<Sim, Reject> {
        let Some(layout) = sample_layout(&self.cfg, &self.catalogue, rng) else {
            return Err(Reject::Retry(
                "the drawn obstacles do not fit on the table".into(),
            ));
        };
        let xml = scene_xml(&self.cfg, &self.deps_dir, &layout);
        let model = Arc::new(
            MjModel::from_xml_string(&xml).map_err(|e| CoreError::Compile {
                seed,
                message: e.to_string(),
            })?,
        );
        let mut data = MjData::new(model.clone());
        let scratch = MjData::new(model.clone());
        let ids = RobotIds::find(&model)?;
        let object_bodies: Vec<usize> = (0..layout.len())
            .map(|i| {
                model
                    .name_to_id(MjtObjBase::mjOBJ_BODY, &object_body_name(i))
                    .expect("object body")
            })
            .collect();
        let nbody = model.ffi().nbody as usize;
        let body_class: Vec<BodyClass> = (0..nbody)
            .map(|b| {
                if ids.is_robot_body(b) {
                    BodyClass::Robot
                } else if b == object_bodies[0] {
                    BodyClass::Target
                } else if object_bodies.contains(&b) {
                    BodyClass::Obstacle
                } else {
                    BodyClass::Static
                }
            })
            .collect();
        let geom_labels: Vec<u8> = model
            .geom_bodyid()
            .iter()
            .map(|&b| match body_class[b as usize] {
                BodyClass::Robot => Label::Robot as u8,
                BodyClass::Target => Label::Target as u8,
                BodyClass::Obstacle => Label::Obstacle as u8,
                BodyClass::Static => Label::Background as u8,
            })
            .collect();
        ids.set_configuration(&mut data, &HOME_Q, FINGER_OPEN_M);
        data.forward();
        if data.ffi().ncon > 0 {
            return Err(Reject::Retry("objects touch at placement".into()));
        }
        // Let the objects settle with the arm held at home; unstable placements are resampled.
        let placed: Vec<[f64; 3]> = object_bodies.iter().map(|&b| data.xpos()[b]).collect();
        let settle_steps = (SETTLE_S / self.cfg.timestep_s) as usize;
        let late_steps = (0.1 / self.cfg.timestep_s) as usize;
        let mut late: Vec<[f64; 3]> = Vec::new();
        for k in 0..settle_steps {
            if k + late_steps == settle_steps {
                late = object_bodies.iter().map(|&b| data.xpos()[b]).collect();
            }
            data.step();
        }
        let distance =
            |a: [f64; 3], b: [f64; 3]| Vector3::from(a).metric_distance(&Vector3::from(b));
        for (i, &b) in object_bodies.iter().enumerate() {
            let p = data.xpos()[b];
            let moved = distance(p, placed[i]);
            if !moved.is_finite() || moved > SETTLE_TOLERANCE_M {
                return Err(Reject::Retry(format!(
                    "object {i} ({}) moved {moved:.3} m while settling",
                    layout[i].model.name
                )));
            }
            if distance(p, late[i]) >= SETTLED_DRIFT_M {
                return Err(Reject::Retry(format!(
                    "object {i} ({}) still moving after settling",
                    layout[i].model.name
                )));
            }
        }
        let mut sim = Sim {
            target_rest_z_m: data.xpos()[object_bodies[0]][2],
            data,
            scratch,
            ids,
            geom_labels,
            body_class,
            layout,
            object_bodies,
            xml,
            forward_state: Vec::new(),
        };
        self.renderer.bind(&model)?;
        let target = Vector3::from(sim.data.xpos()[sim.object_bodies[0]]);
        let mut last = String::new();
        for _ in 0..START_POSE_ATTEMPTS {
            let hand_goal = sample_start_pose(&target, rng);
            let ik = solve_ik(
                &mut sim.scratch,
                &sim.ids,
                &HOME_Q,
                &hand_goal,
                &IkParams {
                    max_iterations: 200,
                    ..Default::default()
                },
            );
            if !ik.converged(&IkParams::default()) {
                last = format!("start pose out of reach ({:.3} m off)", ik.position_error_m);
                continue;
            }
            sim.ids
                .set_configuration(&mut sim.data, &ik.q, FINGER_OPEN_M);
            sim.data.forward();
            if sim.robot_in_contact() {
                last = "arm touches the scene at the start pose".into();
                continue;
            }
            let tcp = sim.tcp_position();
            let distance = (tcp - target).norm();
            if !(START_DISTANCE_M.0..=START_DISTANCE_M.1).contains(&distance) {
                last = format!("gripper {distance:.2} m from the target");
                continue;
            }
            self.renderer.depth_and_labels(
                &mut sim.data,
                sim.ids.camera,
                &sim.geom_labels,
                self.cfg.frame_pass(),
                &mut self.frame,
            )?;
            let visible = self.frame.count(Label::Target);
            if visible < self.cfg.min_target_pixels_scaled() {
                last = format!("target barely visible ({visible} pixels)");
                continue;
            }
            sim.record_forward_state();
            return Ok(sim);
        }
        Err(Reject::Retry(last))
    }
}
