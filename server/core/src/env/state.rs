//! What tools and the expert read of an env's scene: the objects where they are, poses of the
//! hand and camera, contact checks of arm paths, and `SceneState`, the borrowed view a planner
//! works on. Reads the simulation; never steps it.

use std::sync::Arc;

use mujoco_rs::prelude::*;
use nalgebra::Isometry3;

use crate::camera::world_from_camera;
use crate::contact::first_contact;
use crate::episode::BodyClass;
use crate::objects::ObjectModel;
use crate::robot::{ARM_JOINTS, RobotIds, body_pose, pose_arm};

use super::Env;

/// An object of the current scene where it is now.
#[derive(Clone, Debug)]
pub struct ObjectState {
    pub name: String,
    pub is_target: bool,
    pub world_from_object: Isometry3<f64>,
    pub model: ObjectModel,
}

/// A scene's state as a planner reads it, borrowed from an env: the simulation's state, the
/// robot's and bodies' indices, the objects, and a scratch MjData of the same model that the
/// planner may change freely (the simulation's own data is not lent out).
pub struct SceneState<'a> {
    pub scratch: &'a mut MjData<Arc<MjModel>>,
    /// The simulation's positions now (copy them into `scratch` before using it).
    pub qpos: &'a [f64],
    pub ids: &'a RobotIds,
    /// Model body id -> contact class.
    pub body_class: &'a [BodyClass],
    /// Object 0 is the target.
    pub objects: Vec<ObjectState>,
}

impl Env {
    /// The objects of the scene where they are now (object 0 is the target).
    pub fn objects(&self) -> Vec<ObjectState> {
        let Some(sim) = self.sim.as_ref() else {
            return Vec::new();
        };
        sim.layout
            .iter()
            .zip(&sim.object_bodies)
            .enumerate()
            .map(|(i, (o, &b))| ObjectState {
                name: o.model.name.clone(),
                is_target: i == 0,
                world_from_object: body_pose(&sim.data, b),
                model: o.model.clone(),
            })
            .collect()
    }

    /// The scene's state for a planner; `None` before the first reset.
    pub fn scene_state(&mut self) -> Option<SceneState<'_>> {
        let objects = self.objects();
        let sim = self.sim.as_mut()?;
        Some(SceneState {
            scratch: &mut sim.scratch,
            qpos: sim.data.qpos(),
            ids: &sim.ids,
            body_class: &sim.body_class,
            objects,
        })
    }

    /// World pose of the hand (`ee` frame).
    pub fn world_from_ee(&self) -> Option<Isometry3<f64>> {
        self.sim
            .as_ref()
            .map(|s| body_pose(&s.data, s.ids.hand_body))
    }

    /// World pose of the camera (OpenCV convention).
    pub fn world_from_camera(&self) -> Option<Isometry3<f64>> {
        self.sim
            .as_ref()
            .map(|s| world_from_camera(&s.data, s.ids.camera))
    }

    /// The first configuration of a joint path (fingers open, objects where they are now) at
    /// which a robot link touches an obstacle or the table, under MuJoCo's own contacts; the
    /// target counts too unless `allow_target`.
    pub fn first_robot_contact(
        &mut self,
        path: &[[f64; ARM_JOINTS]],
        allow_target: bool,
    ) -> Option<usize> {
        let sim = self.sim.as_mut()?;
        sim.scratch.qpos_mut().copy_from_slice(sim.data.qpos());
        first_contact(
            &mut sim.scratch,
            &sim.ids,
            &sim.body_class,
            path,
            allow_target,
        )
    }

    /// The hand pose (world) at arm configuration `q`, by forward kinematics on scratch data.
    pub fn hand_pose_at(&mut self, q: &[f64; ARM_JOINTS]) -> Option<Isometry3<f64>> {
        let sim = self.sim.as_mut()?;
        pose_arm(&mut sim.scratch, &sim.ids, q);
        Some(body_pose(&sim.scratch, sim.ids.hand_body))
    }

    /// Direct access to the simulation, for tests and tools (not for policies).
    pub fn sim_data_mut(&mut self) -> Option<&mut MjData<Arc<MjModel>>> {
        self.sim.as_mut().map(|s| &mut s.data)
    }

    /// The MJCF text of the current scene (compiled as is by `reset`); `None` before it.
    pub fn scene_xml(&self) -> Option<&str> {
        self.sim.as_ref().map(|s| s.xml.as_str())
    }

    /// Joint angles of the arm now.
    pub fn arm_q(&self) -> Option<[f64; ARM_JOINTS]> {
        self.sim.as_ref().map(|s| s.ids.arm_q(&s.data))
    }
}
