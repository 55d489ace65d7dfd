//! The policy's observation: render the wrist camera's depth and labels, add the frame to the
//! aggregated cloud, and write points (`ee` frame) and joints into the slot the env was given
//! (a pool's batch, or a standalone env's own buffers). The only place a step renders.

use crate::camera::world_from_camera;
use crate::episode::StepInfo;
use crate::error::CoreError;
use crate::render::Label;
use crate::robot::{ARM_JOINTS, body_pose};

use super::{Env, ObsSlot};

impl Env {
    /// `observe_into` on the env's own info.
    pub(super) fn observe(&mut self, out: &mut ObsSlot<'_>) -> Result<(), CoreError> {
        let mut info = self.info;
        self.observe_into(&mut info, out)?;
        self.info = info;
        Ok(())
    }

    /// Renders the wrist camera, adds the frame to the cloud, writes the observation buffers
    /// and the observation's part of `info` (target pixels, fresh points, lift).
    pub(super) fn observe_into(
        &mut self,
        info: &mut StepInfo,
        out: &mut ObsSlot<'_>,
    ) -> Result<(), CoreError> {
        let t_render = std::time::Instant::now();
        self.render_frame()?;
        let t_cloud = std::time::Instant::now();
        let sim = self.sim.as_ref().expect("env has a scene");
        let world_from_cam = world_from_camera(&sim.data, sim.ids.camera);
        info.fresh_target_points = self.cloud.add_frame(
            &self.cloud_cfg,
            &self.frame,
            &self.intrinsics,
            &world_from_cam,
            &mut self.obs_rng,
        ) as u32;
        info.target_pixels = self.cloud.last_target_pixels() as u32;
        debug_assert_eq!(info.target_pixels as usize, self.frame.count(Label::Target));
        self.write_observation(out);
        self.timings.render_s += (t_cloud - t_render).as_secs_f64();
        self.timings.cloud_s += t_cloud.elapsed().as_secs_f64();
        info.lifted_m = self.sim.as_ref().expect("env has a scene").target_lift() as f32;
        Ok(())
    }

    /// The observation of a restored env (`snapshot`): the frame drawn again and the points
    /// drawn again from the cloud as it is, adding nothing to it; `info` is left as restored.
    pub(super) fn observe_again(&mut self, out: &mut ObsSlot<'_>) -> Result<(), CoreError> {
        self.render_frame()?;
        self.write_observation(out);
        Ok(())
    }

    /// The wrist camera's depth and labels into `self.frame`.
    fn render_frame(&mut self) -> Result<(), CoreError> {
        let sim = self.sim.as_mut().expect("env has a scene");
        self.renderer.depth_and_labels(
            &mut sim.data,
            sim.ids.camera,
            &sim.geom_labels,
            self.cfg.frame_pass(),
            &mut self.frame,
        )
    }

    /// The points drawn from the cloud in the hand frame (the generator's state kept first, for
    /// a saved state) and the joints, into `out`.
    fn write_observation(&mut self, out: &mut ObsSlot<'_>) {
        let sim = self.sim.as_ref().expect("env has a scene");
        let world_from_ee = body_pose(&sim.data, sim.ids.hand_body);
        self.obs_rng_before_observe.clone_from(&self.obs_rng);
        self.cloud.observe(
            &self.cloud_cfg,
            &world_from_ee,
            &mut self.obs_rng,
            out.points,
        );
        let q = sim.ids.arm_q(&sim.data);
        let f = sim.ids.finger_q(&sim.data);
        for j in 0..ARM_JOINTS {
            out.joints[j] = q[j] as f32;
        }
        out.joints[7] = f[0] as f32;
        out.joints[8] = f[1] as f32;
    }
}
