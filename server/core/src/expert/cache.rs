//! What plans need that does not change between scenes: grasp sets and shapes per object, and
//! the arm's spheres; computed on first use and shared by every plan that holds the cache.

use std::collections::HashMap;
use std::sync::{Mutex, OnceLock};

use mujoco_rs::prelude::*;

use super::arm_model::{ArmSphere, arm_spheres};
use super::geometry::{ObjectShape, PlacedShape, SceneGeometry, to_pose};
use super::grasps::{GraspCache, GraspParams};
use crate::env::ObjectState;
use crate::error::CoreError;
use crate::objects::ObjectModel;
use crate::robot::RobotIds;

/// What plans need that does not change between scenes: grasp sets and shapes per object,
/// and the arm's spheres. Shared by all envs of a pool.
#[derive(Default)]
pub struct ExpertCache {
    pub grasps: GraspCache,
    shapes: Mutex<HashMap<String, ObjectShape>>,
    spheres: OnceLock<Vec<ArmSphere>>,
}

impl ExpertCache {
    pub fn new(grasp_params: GraspParams) -> Self {
        Self {
            grasps: GraspCache::new(grasp_params),
            ..Default::default()
        }
    }

    pub fn shape(&self, model: &ObjectModel) -> Result<ObjectShape, CoreError> {
        if let Some(s) = self.shapes.lock().unwrap().get(&model.name) {
            return Ok(s.clone());
        }
        let s = ObjectShape::new(model)?;
        self.shapes
            .lock()
            .unwrap()
            .insert(model.name.clone(), s.clone());
        Ok(s)
    }

    pub fn geometry(&self, objects: &[ObjectState]) -> Result<SceneGeometry, CoreError> {
        let objects = objects
            .iter()
            .map(|o| {
                let s = self.shape(&o.model)?;
                Ok(PlacedShape {
                    name: o.name.clone(),
                    is_target: o.is_target,
                    shape: s.shape,
                    pose: to_pose(&(o.world_from_object * s.body_from_shape)),
                    world_from_object: o.world_from_object,
                })
            })
            .collect::<Result<Vec<_>, CoreError>>()?;
        Ok(SceneGeometry { objects })
    }

    /// The arm's collision spheres (the same for every scene: the robot does not change).
    pub fn spheres(&self, model: &MjModel, ids: &RobotIds) -> &[ArmSphere] {
        self.spheres.get_or_init(|| arm_spheres(model, ids))
    }
}
