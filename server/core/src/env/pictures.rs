//! RGB pictures for people (the wrist camera, the fixed overview camera) and what is needed to
//! draw on them. Never part of the policy's observation.

use mujoco_rs::prelude::*;
use nalgebra::Isometry3;

use crate::camera::{Intrinsics, world_from_camera};
use crate::error::CoreError;
use crate::render::{Frame, FramePass};

use super::Env;

impl Env {
    /// An RGB picture of the wrist camera (rows top-down).
    pub fn render_rgb(&mut self, out: &mut Vec<u8>) -> Result<(), CoreError> {
        let sim = self
            .sim
            .as_mut()
            .ok_or(CoreError::EpisodeOver { env: self.id })?;
        self.renderer
            .rgb(&mut sim.data, sim.ids.camera, self.cfg.visual_meshes, out)
    }

    /// The wrist camera's depth + labels with every pixel as drawn (`FramePass::Whole`): the
    /// observation's own frame when the env draws whole frames, else the current state drawn
    /// again whole (a cloud-only frame left the table and floor out).
    pub fn whole_frame(&mut self) -> Result<Frame, CoreError> {
        if self.cfg.frame_pass() == FramePass::Whole {
            return Ok(self.frame.clone());
        }
        let sim = self
            .sim
            .as_mut()
            .ok_or(CoreError::EpisodeOver { env: self.id })?;
        let mut frame = Frame::new(self.cfg.image_size);
        self.renderer
            .depth_and_labels(
                &mut sim.data,
                sim.ids.camera,
                &sim.geom_labels,
                FramePass::Whole,
                &mut frame,
            )
            .map(|_| frame)
    }

    /// An RGB picture from the fixed overview camera that looks at the table from the side.
    pub fn render_overview(&mut self, out: &mut Vec<u8>) -> Result<(), CoreError> {
        let sim = self
            .sim
            .as_mut()
            .ok_or(CoreError::EpisodeOver { env: self.id })?;
        let cam = sim
            .data
            .model()
            .name_to_id(MjtObjBase::mjOBJ_CAMERA, "overview")
            .expect("overview camera");
        self.renderer
            .rgb(&mut sim.data, cam, self.cfg.visual_meshes, out)
    }

    /// The fixed overview camera: its pose (OpenCV convention) and intrinsics, for drawing on
    /// `render_overview` pictures.
    pub fn overview_camera(&self) -> Option<(Isometry3<f64>, Intrinsics)> {
        let sim = self.sim.as_ref()?;
        let cam = sim
            .data
            .model()
            .name_to_id(MjtObjBase::mjOBJ_CAMERA, "overview")?;
        let fovy = sim.data.model().cam_fovy()[cam];
        Some((
            world_from_camera(&sim.data, cam),
            Intrinsics::from_fov(self.cfg.image_size, fovy),
        ))
    }
}
