//! The wrist camera: intrinsics, poses in the OpenCV convention, and rendering of RGB,
//! metric depth and per-pixel labels through MuJoCo's own renderer on OSMesa.
//!
//! Each env owns one `Renderer` (an OSMesa context with MuJoCo's GL context for the env's
//! current model), made current on whichever rayon thread steps the env and released after.
//! Depth and labels are drawn with the robot's collision geoms only (group 2), which are far
//! lighter for llvmpipe than the visual meshes and all a mask needs; `cull` says which geoms
//! that pass may leave out, `readback` reads the frame back and converts it.

use mujoco_rs::mujoco_c::{mjtFramebuffer, mjtObj, mjtRndFlag, mjvScene};
use mujoco_rs::prelude::*;
use mujoco_rs::wrappers::mj_model::traits::ModelType;
use nalgebra::{Isometry3, Matrix3, Rotation3, Translation3, UnitQuaternion, Vector3};

use crate::cull;
use crate::error::CoreError;
use crate::osmesa::{self, OsMesaContext};
use crate::readback::{self, DepthConvention};

/// How many private OSMesa copies serve render slots past 0 (see `osmesa`): 0 until an env
/// of slot 1 or later exists, or when the copies could not be loaded.
pub fn loaded_render_copies() -> usize {
    osmesa::loaded_copies()
}

/// Per-pixel class. The numeric values are the observation's mask convention for 0 and 1.
#[repr(u8)]
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Label {
    Target = 0,
    Obstacle = 1,
    Robot = 2,
    Background = 3,
}

/// Pinhole intrinsics in the OpenCV convention (pixel centres at integer coordinates,
/// u right, v down).
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize)]
pub struct Intrinsics {
    pub width: u32,
    pub height: u32,
    pub fx: f64,
    pub fy: f64,
    pub cx: f64,
    pub cy: f64,
}

impl Intrinsics {
    pub fn from_fov(size: u32, fov_deg: f64) -> Self {
        let f = size as f64 / 2.0 / (fov_deg.to_radians() / 2.0).tan();
        let c = (size as f64 - 1.0) / 2.0;
        Self {
            width: size,
            height: size,
            fx: f,
            fy: f,
            cx: c,
            cy: c,
        }
    }

    /// The camera-frame point at depth `z_m` along pixel (u, v).
    pub fn back_project(&self, u: f64, v: f64, z_m: f64) -> Vector3<f64> {
        Vector3::new(
            (u - self.cx) / self.fx * z_m,
            (v - self.cy) / self.fy * z_m,
            z_m,
        )
    }

    /// Pixel (u, v) and depth of a camera-frame point, if it is in front of the camera.
    pub fn project(&self, p: &Vector3<f64>) -> Option<(f64, f64, f64)> {
        (p.z > 1e-9).then(|| {
            (
                self.fx * p.x / p.z + self.cx,
                self.fy * p.y / p.z + self.cy,
                p.z,
            )
        })
    }
}

/// The OpenCV camera frame's pose in the world from MuJoCo's camera (which looks along -z,
/// y up): OpenCV's x, y, z are MuJoCo's x, -y, -z.
pub fn world_from_camera(data: &MjData<impl ModelType>, cam_id: usize) -> Isometry3<f64> {
    let p = data.cam_xpos()[cam_id];
    let m = data.cam_xmat()[cam_id];
    let r_mj = Matrix3::new(m[0], m[1], m[2], m[3], m[4], m[5], m[6], m[7], m[8]);
    let flip = Matrix3::from_diagonal(&Vector3::new(1.0, -1.0, -1.0));
    let rot = Rotation3::from_matrix_unchecked(r_mj * flip);
    Isometry3::from_parts(
        Translation3::new(p[0], p[1], p[2]),
        UnitQuaternion::from_rotation_matrix(&rot),
    )
}

/// Image buffers of one frame, rows top-down (v = 0 first).
#[derive(Clone, Debug, Default)]
pub struct Frame {
    pub size: u32,
    pub depth_m: Vec<f32>,
    pub labels: Vec<u8>,
}

impl Frame {
    /// Pixels of this frame with `label`.
    pub fn count(&self, label: Label) -> usize {
        self.labels.iter().filter(|&&l| l == label as u8).count()
    }

    pub fn new(size: u32) -> Self {
        let n = (size * size) as usize;
        Self {
            size,
            depth_m: vec![0.0; n],
            labels: vec![Label::Background as u8; n],
        }
    }
}

/// Makes llvmpipe rasterize on the thread that renders (`LP_NUM_THREADS=0`) unless the user
/// has chosen a value. By default llvmpipe hands every frame to rasterizer threads of its own,
/// one per core, which sit beside the pool's rayon threads on the same cores: on this project's
/// 2-core machines a 224x224 depth + labels frame then took about 30% more wall time than
/// rasterizing in place, for the same pixels (tiles are rasterized by the same code either
/// way; `tests/frames.rs` passes under both). Mesa reads the variable once, when the first
/// OSMesa context is made.
///
/// # Safety
/// Sets a process environment variable: call it before any other thread exists (first thing
/// in `main`), as `std::env::set_var` requires.
pub unsafe fn prefer_rasterizing_in_place() {
    if std::env::var_os("LP_NUM_THREADS").is_none() {
        // SAFETY: the caller guarantees that no other thread reads or writes the environment.
        unsafe { std::env::set_var("LP_NUM_THREADS", "0") };
    }
}

/// Scene entries beyond the model's geoms (decor, if ever enabled).
const SCENE_SPARE_GEOMS: usize = 64;

struct GlState {
    context: MjrContext,
    scene: MjvScene,
}

/// How often a cloud-only frame had to be drawn whole (the bench prints it).
#[derive(Clone, Copy, Debug, Default)]
pub struct CloudOnlyCounts {
    /// Frames drawn without the table and floor.
    pub frames: u64,
    /// Of those, frames drawn again whole because a pixel tied in depth with the table.
    pub drawn_whole: u64,
}

/// Renders one env's wrist camera.
pub struct Renderer {
    gl: Option<GlState>,
    osmesa: OsMesaContext,
    size: u32,
    near_m: f64,
    far_m: f64,
    /// RGB pictures and the `mjr_readPixels` fallback (3 bytes a pixel), grown on first use.
    rgb_scratch: Vec<u8>,
    /// Depth + labels frames as the framebuffer holds them (4 bytes a pixel).
    rgba_scratch: Vec<u8>,
    depth_scratch: Vec<f32>,
    /// How our own depth read relates to MuJoCo's, proved on the first frame of each model.
    depth_convention: DepthConvention,
    /// Segmentation colour id (the scene geom's `segid` + 1; 0 is nothing drawn) -> label.
    id_labels: Vec<u8>,
    /// Model geom id -> radius of its bounding sphere (metres), for culling.
    geom_rbound: Vec<f32>,
    /// Depth + labels frames for the cloud alone: background pixels carry no meaning, so the
    /// table and floor are left out and the foreground pixels they hide relabelled.
    cloud_only: bool,
    /// Cloud-only frames drawn, and how many of them were drawn whole after a depth tie.
    pub cloud_only_counts: CloudOnlyCounts,
    dropped: Vec<cull::Dropped>,
    frame_camera: Option<cull::FrameCamera>,
}

// SAFETY: the GL objects inside are only touched between `osmesa.make_current()` and
// `osmesa.release()` on the calling thread (see `with_gl`), including when they are dropped.
unsafe impl Send for Renderer {}

impl Renderer {
    /// `slot` picks the OSMesa copy the context lives in (`osmesa`'s render slots): envs that
    /// different threads step at the same time should get different slots.
    pub fn new(size: u32, near_m: f64, far_m: f64, slot: usize) -> Result<Self, CoreError> {
        let n = (size * size) as usize;
        Ok(Self {
            gl: None,
            // MuJoCo draws into its own offscreen framebuffer (the model's offwidth x
            // offheight); the context's default framebuffer is only there to make it current.
            osmesa: OsMesaContext::new(1, slot)?,
            size,
            near_m,
            far_m,
            rgb_scratch: Vec::new(),
            rgba_scratch: vec![0; 4 * n],
            depth_scratch: vec![0.0; n],
            depth_convention: DepthConvention::Unknown,
            id_labels: Vec::new(),
            geom_rbound: Vec::new(),
            cloud_only: false,
            cloud_only_counts: CloudOnlyCounts::default(),
            dropped: Vec::new(),
            frame_camera: None,
        })
    }

    /// Uploads a (new) model's meshes and textures; call after every recompile.
    pub fn bind(&mut self, model: &MjModel) -> Result<(), CoreError> {
        self.osmesa.make_current()?;
        self.gl = None; // frees the previous GL context while ours is current
        // SAFETY: our OSMesa context is current on this thread.
        let mut context = unsafe { MjrContext::new(model) };
        context.offscreen();
        // Room for every model geom and some decor: mjv_updateScene adds each geom at most once
        // (no decor is enabled), so nothing is ever dropped, and the zeroed geom array is a
        // few dozen entries instead of 2000 (about 1.4 MB an env).
        let max_geoms = model.ffi().ngeom as usize + SCENE_SPARE_GEOMS;
        let mut scene = MjvScene::new(model, max_geoms);
        {
            // SAFETY: plain flag bytes of the scene struct.
            let s = unsafe { scene.ffi_mut() };
            s.flags[mjtRndFlag::mjRND_SHADOW as usize] = 0;
            s.flags[mjtRndFlag::mjRND_REFLECTION as usize] = 0;
            s.flags[mjtRndFlag::mjRND_SKYBOX as usize] = 0;
        }
        self.gl = Some(GlState { context, scene });
        self.depth_convention = DepthConvention::Unknown;
        self.geom_rbound = model.geom_rbound().iter().map(|&r| r as f32).collect();
        self.osmesa.release();
        Ok(())
    }

    /// Renders depth (metres; 0 where nothing is within `far`) and labels of the wrist camera.
    /// `geom_labels` maps each model geom id to its `Label`. Kept out of line so that profiles
    /// (callgrind's `--toggle-collect`) can name the whole depth + labels pass.
    #[inline(never)]
    pub fn depth_and_labels<M: ModelType>(
        &mut self,
        data: &mut MjData<M>,
        cam_id: usize,
        geom_labels: &[u8],
        frame: &mut Frame,
    ) -> Result<(), CoreError> {
        let size = self.size as usize;
        let (near, far) = (self.near_m as f32, self.far_m as f32);
        self.draw(data, cam_id, DrawMode::Segmentation { geom_labels })?;
        let (depth, labels) = (&self.depth_scratch, &self.id_labels);
        match self.depth_convention {
            DepthConvention::Mujoco => readback::convert_frame::<3>(
                size,
                &self.rgb_scratch,
                depth,
                false,
                near,
                far,
                labels,
                frame,
            ),
            c => readback::convert_frame::<4>(
                size,
                &self.rgba_scratch,
                depth,
                c == DepthConvention::Reversed,
                near,
                far,
                labels,
                frame,
            ),
        }
        if let Some(cam) = self.frame_camera.take() {
            // The pixel rays from the camera's pose in the data, as the cloud back-projects.
            let cam = cam.posed(&world_from_camera(data, cam_id));
            let background = Label::Background as u8;
            let (labels, depth) = (&mut frame.labels, &mut frame.depth_m);
            let relabelled =
                cull::relabel_hidden(&cam, &self.dropped, size, background, labels, depth);
            self.cloud_only_counts.frames += 1;
            if relabelled.is_none() {
                self.cloud_only_counts.drawn_whole += 1;
                // A pixel ties in depth with the table: only GL's own depth test knows which
                // of the two the whole frame shows, so this frame is drawn whole.
                return self.whole_depth_and_labels(data, cam_id, geom_labels, frame);
            }
        }
        Ok(())
    }

    /// `depth_and_labels` with every pixel as drawn, whether or not the renderer is cloud-only.
    pub fn whole_depth_and_labels<M: ModelType>(
        &mut self,
        data: &mut MjData<M>,
        cam_id: usize,
        geom_labels: &[u8],
        frame: &mut Frame,
    ) -> Result<(), CoreError> {
        let cloud_only = std::mem::replace(&mut self.cloud_only, false);
        let drawn = self.depth_and_labels(data, cam_id, geom_labels, frame);
        self.cloud_only = cloud_only;
        drawn
    }

    /// Leaves the table and floor out of depth + labels frames (`cloud_only`): for envs whose
    /// frames only feed the cloud. Every target, obstacle and robot pixel stays as drawn whole.
    pub fn set_cloud_only(&mut self, on: bool) {
        self.cloud_only = on;
    }

    /// Renders an RGB picture (rows top-down, 3 bytes a pixel) of the wrist camera.
    pub fn rgb<M: ModelType>(
        &mut self,
        data: &mut MjData<M>,
        cam_id: usize,
        has_visual: bool,
        out: &mut Vec<u8>,
    ) -> Result<(), CoreError> {
        let size = self.size as usize;
        self.draw(
            data,
            cam_id,
            DrawMode::Color {
                visual_meshes: has_visual,
            },
        )?;
        out.resize(3 * size * size, 0);
        for row in 0..size {
            let v = size - 1 - row;
            out[3 * v * size..3 * (v + 1) * size]
                .copy_from_slice(&self.rgb_scratch[3 * row * size..3 * (row + 1) * size]);
        }
        Ok(())
    }

    fn draw<M: ModelType>(
        &mut self,
        data: &mut MjData<M>,
        cam_id: usize,
        mode: DrawMode,
    ) -> Result<(), CoreError> {
        self.osmesa.make_current()?;
        let result = self.draw_current(data, cam_id, mode);
        self.osmesa.release();
        result
    }

    fn draw_current<M: ModelType>(
        &mut self,
        data: &mut MjData<M>,
        cam_id: usize,
        mode: DrawMode,
    ) -> Result<(), CoreError> {
        let gl = self
            .gl
            .as_mut()
            .ok_or_else(|| CoreError::Render("renderer has no model bound".into()))?;
        let mut opt = MjvOption {
            geomgroup: [0, 1, 0, 0, 0, 0],
            sitegroup: [0; 6],
            ..Default::default()
        };
        let segment = matches!(mode, DrawMode::Segmentation { .. });
        match mode {
            DrawMode::Color {
                visual_meshes: true,
            } => opt.geomgroup[0] = 1,
            _ => opt.geomgroup[2] = 1,
        }
        let mut cam = MjvCamera::new_fixed(cam_id);
        let pert = MjvPerturb::default();
        gl.scene.update(data, &opt, &pert, &mut cam);
        {
            // SAFETY: plain flag bytes of the scene struct.
            let s = unsafe { gl.scene.ffi_mut() };
            s.flags[mjtRndFlag::mjRND_SEGMENT as usize] = segment as u8;
            s.flags[mjtRndFlag::mjRND_IDCOLOR as usize] = segment as u8;
        }
        if let DrawMode::Segmentation { geom_labels } = mode {
            // SAFETY: the scene was just updated; its geoms are ours until the next update.
            let scene = unsafe { gl.scene.ffi_mut() };
            label_scene(scene, geom_labels, &mut self.id_labels);
            cull::cull_outside_frustum(scene, &self.geom_rbound);
            self.frame_camera = if self.cloud_only {
                cull::drop_background(
                    scene,
                    geom_labels,
                    Label::Background as u8,
                    &mut self.dropped,
                )
            } else {
                None
            };
            cull::cull_hidden_planes(scene);
            cull::draw_planes_after_boxes_above(scene);
        }
        gl.context.set_buffer(mjtFramebuffer::mjFB_OFFSCREEN);
        let viewport = MjrRectangle::new(0, 0, self.size as i32, self.size as i32);
        gl.scene.render(&viewport, &gl.context);
        let n = (self.size * self.size) as usize;
        if !segment || self.depth_convention == DepthConvention::Mujoco {
            self.rgb_scratch.resize(3 * n, 0);
            return gl
                .context
                .read_pixels(
                    Some(&mut self.rgb_scratch),
                    Some(&mut self.depth_scratch),
                    &viewport,
                )
                .map_err(|e| CoreError::Render(e.to_string()));
        }
        // Our own read: the framebuffer's RGBA and raw depth as stored (MuJoCo asks for RGB and
        // converts depth, which made Mesa and MuJoCo touch every pixel once more).
        osmesa::read_rgba_and_depth(self.size, &mut self.rgba_scratch, &mut self.depth_scratch);
        if self.depth_convention == DepthConvention::Unknown {
            // First frame of this model: prove the read against MuJoCo's on every pixel.
            let (mut rgb, mut depth) = (vec![0u8; 3 * n], vec![0f32; n]);
            gl.context
                .read_pixels(Some(&mut rgb), Some(&mut depth), &viewport)
                .map_err(|e| CoreError::Render(e.to_string()))?;
            self.depth_convention = if gl.context.ffi().offSamples != 0 {
                DepthConvention::Mujoco
            } else {
                DepthConvention::detect(&self.rgba_scratch, &self.depth_scratch, &rgb, &depth)
            };
            if self.depth_convention == DepthConvention::Mujoco {
                (self.rgb_scratch, self.depth_scratch) = (rgb, depth);
            }
        }
        Ok(())
    }
}

impl Drop for Renderer {
    fn drop(&mut self) {
        if self.gl.is_some() && self.osmesa.make_current().is_ok() {
            self.gl = None;
            self.osmesa.release();
        }
    }
}

#[derive(Clone, Copy)]
enum DrawMode<'a> {
    Segmentation { geom_labels: &'a [u8] },
    Color { visual_meshes: bool },
}

/// Segmentation colour id (the geom's `segid` + 1, segid being its index in the scene before
/// any culling; 0 where nothing was drawn) -> label, from the objid of each geom in the scene.
fn label_scene(scene: &mjvScene, geom_labels: &[u8], out: &mut Vec<u8>) {
    out.clear();
    out.push(Label::Background as u8);
    for i in 0..scene.ngeom as usize {
        // SAFETY: i < ngeom <= maxgeom, geoms points to maxgeom entries.
        let g = unsafe { &*scene.geoms.add(i) };
        let label =
            if g.objtype == mjtObj::mjOBJ_GEOM as i32 && (g.objid as usize) < geom_labels.len() {
                geom_labels[g.objid as usize]
            } else {
                Label::Background as u8
            };
        let id = g.segid.max(0) as usize + 1;
        if out.len() <= id {
            out.resize(id + 1, Label::Background as u8);
        }
        out[id] = label;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn projection_round_trips() {
        let k = Intrinsics::from_fov(224, 90.0);
        assert!((k.fx - 112.0).abs() < 1e-9);
        assert!((k.cx - 111.5).abs() < 1e-9);
        let p = k.back_project(30.0, 200.0, 0.7);
        let (u, v, z) = k.project(&p).unwrap();
        assert!((u - 30.0).abs() < 1e-9 && (v - 200.0).abs() < 1e-9 && (z - 0.7).abs() < 1e-12);
    }
}
