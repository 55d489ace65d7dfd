//! Plain configuration structs with documented defaults. Loaded by binaries only and passed
//! down by value; `EnvConfig::validate` is called by every constructor.

use serde::{Deserialize, Serialize};

use crate::error::CoreError;
use crate::grouping::GroupingSpec;
use crate::objects::{ObjectSet, Split, has_split, no_validation_split};
use crate::render::FramePass;

/// Everything that defines one env's task.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct EnvConfig {
    /// Object family the scenes draw from.
    pub object_set: ObjectSet,
    /// Which split of that family.
    pub split: Split,
    /// Fewest obstacles besides the target.
    pub min_obstacles: usize,
    /// Most obstacles besides the target (at most 8).
    pub max_obstacles: usize,
    /// Control steps per episode.
    pub horizon: u32,
    /// Simulated seconds per control step.
    pub control_dt_s: f64,
    /// Physics time step; `control_dt_s` must be a whole multiple of it.
    pub timestep_s: f64,
    /// Points in each observation.
    pub num_points: usize,
    /// Most of those on the target.
    pub max_target_points: usize,
    /// Points kept from the first frame (farthest-point sampled).
    pub first_frame_points: usize,
    /// Points kept from each later frame.
    pub frame_points: usize,
    /// Camera image side in pixels (square images).
    pub image_size: u32,
    /// Camera vertical field of view, degrees.
    pub fov_deg: f64,
    /// Near and far clipping planes of the camera, metres.
    pub near_m: f64,
    pub far_m: f64,
    /// Aggregated target points between the fingers that trigger the grasp (0: never; the
    /// env then grasps only on request).
    pub grasp_trigger_points: usize,
    /// Lift that counts as success, metres.
    pub success_lift_m: f64,
    /// Largest translation per axis per step, metres.
    pub max_translation_m: f64,
    /// Largest rotation-vector component per step, radians.
    pub max_rotation_rad: f64,
    /// Draw the robot's visual meshes in RGB images (slower; for pictures, not training).
    pub visual_meshes: bool,
    /// Smallest number of target pixels in the first view for a scene to be kept, for a
    /// 224 x 224 image; other sizes scale it with the image area (`min_target_pixels_scaled`).
    pub min_target_pixels: usize,
    /// Depth + labels frames hold every pixel as drawn (true: `FramePass::Whole`), or only the
    /// pixels the cloud reads exact (false: `FramePass::CloudOnly`, the table and floor left
    /// out of the pass, 0.1-0.3 ms of a frame's 1.4 ms here, and their pixels carry no depth; a
    /// frame where an object's pixel ties in depth with the table is drawn whole). False is for
    /// pools that stream no depth or labels images. (The name is the config files' and the
    /// CLI's `--full-frames`; in the code the mode is the cloud-only pass.)
    pub full_frames: bool,
    /// PointNet++ grouping indices computed with each observation (`grouping`), for clients
    /// whose encoder would otherwise sample them; None: no groups.
    pub grouping: Option<GroupingSpec>,
}

impl Default for EnvConfig {
    fn default() -> Self {
        Self {
            object_set: ObjectSet::Procedural,
            split: Split::Train,
            min_obstacles: 0,
            max_obstacles: 7,
            horizon: 50,
            control_dt_s: 0.15,
            timestep_s: 0.005,
            num_points: 4096,
            max_target_points: 1024,
            first_frame_points: 2048,
            frame_points: 512,
            image_size: 224,
            fov_deg: 90.0,
            near_m: 0.035,
            far_m: 2.0,
            grasp_trigger_points: 30,
            success_lift_m: 0.04,
            max_translation_m: 0.1,
            max_rotation_rad: std::f64::consts::FRAC_PI_6,
            visual_meshes: false,
            min_target_pixels: 40,
            full_frames: true,
            grouping: None,
        }
    }
}

impl EnvConfig {
    /// The pass every depth + labels frame of the env is drawn in (`full_frames`).
    pub fn frame_pass(&self) -> FramePass {
        if self.full_frames {
            FramePass::Whole
        } else {
            FramePass::CloudOnly
        }
    }

    /// `min_target_pixels` for this image size (at least 1).
    pub fn min_target_pixels_scaled(&self) -> usize {
        let area = (self.image_size as f64 / 224.0).powi(2);
        ((self.min_target_pixels as f64 * area).round() as usize).max(1)
    }

    /// Substeps of physics per control step.
    pub fn substeps(&self) -> usize {
        (self.control_dt_s / self.timestep_s).round() as usize
    }

    pub fn validate(&self) -> Result<(), CoreError> {
        let bad = |field: &'static str, value: String, reason: &str| {
            Err(CoreError::Config {
                field,
                value,
                reason: reason.to_string(),
            })
        };
        if self.max_obstacles > 8 {
            return bad(
                "max_obstacles",
                self.max_obstacles.to_string(),
                "at most 8 fit around the target",
            );
        }
        if self.min_obstacles > self.max_obstacles {
            return bad(
                "min_obstacles",
                self.min_obstacles.to_string(),
                "must not exceed max_obstacles",
            );
        }
        if self.horizon == 0 || self.horizon > 10_000 {
            return bad("horizon", self.horizon.to_string(), "must be in 1..=10000");
        }
        if !(self.timestep_s > 0.0005 && self.timestep_s <= 0.01) {
            return bad(
                "timestep_s",
                self.timestep_s.to_string(),
                "must be in (0.0005, 0.01]",
            );
        }
        let ratio = self.control_dt_s / self.timestep_s;
        if !(ratio >= 1.0 && (ratio - ratio.round()).abs() < 1e-6) {
            return bad(
                "control_dt_s",
                self.control_dt_s.to_string(),
                "must be a whole multiple of timestep_s",
            );
        }
        if self.num_points == 0 || self.num_points > 65_536 {
            return bad(
                "num_points",
                self.num_points.to_string(),
                "must be in 1..=65536",
            );
        }
        if self.max_target_points == 0 || self.max_target_points > self.num_points {
            return bad(
                "max_target_points",
                self.max_target_points.to_string(),
                "must be in 1..=num_points",
            );
        }
        if self.frame_points == 0 || self.first_frame_points == 0 {
            return bad(
                "frame_points",
                self.frame_points.to_string(),
                "must be positive",
            );
        }
        if !(16..=1024).contains(&self.image_size) {
            return bad(
                "image_size",
                self.image_size.to_string(),
                "must be in 16..=1024",
            );
        }
        if !(10.0..=150.0).contains(&self.fov_deg) {
            return bad("fov_deg", self.fov_deg.to_string(), "must be in 10..=150");
        }
        if !(self.near_m > 0.0 && self.far_m > self.near_m) {
            return bad("near_m", self.near_m.to_string(), "need 0 < near_m < far_m");
        }
        if !has_split(self.object_set, self.split) {
            return Err(no_validation_split(self.object_set));
        }
        if let Some(grouping) = &self.grouping {
            grouping.validate(self.num_points)?;
        }
        if !(self.max_translation_m > 0.0 && self.max_rotation_rad > 0.0) {
            return bad(
                "max_translation_m",
                self.max_translation_m.to_string(),
                "action bounds must be positive",
            );
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn defaults_are_valid_and_match_the_method() {
        let c = EnvConfig::default();
        c.validate().unwrap();
        assert_eq!(c.substeps(), 30);
        assert_eq!(c.horizon, 50);
    }

    #[test]
    fn bad_values_name_the_field() {
        let c = EnvConfig {
            min_obstacles: 5,
            max_obstacles: 3,
            ..Default::default()
        };
        assert!(
            c.validate()
                .unwrap_err()
                .to_string()
                .contains("min_obstacles")
        );
        let c = EnvConfig {
            control_dt_s: 0.1,
            timestep_s: 0.003,
            ..Default::default()
        };
        assert!(
            c.validate()
                .unwrap_err()
                .to_string()
                .contains("control_dt_s")
        );
    }

    #[test]
    fn unknown_fields_are_rejected() {
        let err = serde_json::from_str::<EnvConfig>(r#"{"horizon": 10, "horizn": 3}"#).unwrap_err();
        assert!(err.to_string().contains("horizn"));
    }
}
