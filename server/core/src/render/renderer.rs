//! The renderer: one env's wrist camera drawn through MuJoCo's own renderer on OSMesa, as RGB
//! pictures or as depth + labels frames in one of two passes (`FramePass`): whole, or
//! cloud-only (the table and floor left out, `cloud_only`).
//!
//! Each env owns one `Renderer` (an OSMesa context with MuJoCo's GL context for the env's
//! current model), made current on whichever rayon thread steps the env and released after.
//! Depth and labels are drawn with the robot's collision geoms only (group 2), which are far
//! lighter for llvmpipe than the visual meshes and all a mask needs; `cull` says which geoms
//! that pass may leave out, `readback` reads the frame back and converts it.

use mujoco_rs::mujoco_c::{mjtFramebuffer, mjtObj, mjtRndFlag, mjvScene};
use mujoco_rs::prelude::*;
use mujoco_rs::wrappers::mj_model::traits::ModelType;

use super::cloud_only::{self, Dropped, FrameCamera};
use super::cull;
use super::frame::{Frame, Label};
use super::osmesa::{self, OsMesaContext};
use super::readback::{self, DepthConvention, ReadbackFormat};
use crate::camera::world_from_camera;
use crate::error::CoreError;

/// Scene entries beyond the model's geoms (decor, if ever enabled).
const SCENE_SPARE_GEOMS: usize = 64;

struct GlState {
    context: MjrContext,
    scene: MjvScene,
}

/// Which pixels a depth + labels frame holds as drawn.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum FramePass {
    /// Every pixel, the table and floor included.
    Whole,
    /// Only the pixels the cloud reads exact: the table and floor are left out of the pass and
    /// the foreground pixels they would hide relabelled (`cloud_only`); the background's depth
    /// carries no meaning. Every target, obstacle and robot pixel and every label equals the
    /// whole frame's (a frame where that cannot be proved is drawn whole).
    CloudOnly,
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
    /// Cloud-only frames drawn, and how many of them were drawn whole after a depth tie.
    pub cloud_only_counts: CloudOnlyCounts,
    /// The shapes the last cloud-only pass left out (reused from frame to frame).
    dropped: Vec<Dropped>,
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
            cloud_only_counts: CloudOnlyCounts::default(),
            dropped: Vec::new(),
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

    /// Renders depth (metres; 0 where nothing is within `far`) and labels of the wrist camera
    /// in `pass`. `geom_labels` maps each model geom id to its `Label`. Kept out of line so that
    /// profiles (callgrind's `--toggle-collect`) can name the whole depth + labels pass.
    #[inline(never)]
    pub fn depth_and_labels<M: ModelType>(
        &mut self,
        data: &mut MjData<M>,
        cam_id: usize,
        geom_labels: &[u8],
        pass: FramePass,
        frame: &mut Frame,
    ) -> Result<(), CoreError> {
        if pass == FramePass::CloudOnly && self.draw_cloud_only(data, cam_id, geom_labels, frame)? {
            return Ok(());
        }
        self.draw_depth_and_labels(data, cam_id, geom_labels, FramePass::Whole, frame)
            .map(|_| ())
    }

    /// A cloud-only frame: true when it holds every foreground pixel as the whole frame would
    /// (false: a depth tie, the frame must be drawn whole). Counted in `cloud_only_counts` when
    /// the table and floor were left out.
    fn draw_cloud_only<M: ModelType>(
        &mut self,
        data: &mut MjData<M>,
        cam_id: usize,
        geom_labels: &[u8],
        frame: &mut Frame,
    ) -> Result<bool, CoreError> {
        let pass = FramePass::CloudOnly;
        let Some(cam) = self.draw_depth_and_labels(data, cam_id, geom_labels, pass, frame)? else {
            // The scene was left whole (`drop_background`): the frame is as drawn.
            return Ok(true);
        };
        // The pixel rays from the camera's pose in the data, as the cloud back-projects.
        let cam = cam.posed(&world_from_camera(data, cam_id));
        let background = Label::Background as u8;
        let (labels, depth) = (&mut frame.labels, &mut frame.depth_m);
        let size = self.size as usize;
        let relabelled =
            cloud_only::relabel_hidden(&cam, &self.dropped, size, background, labels, depth);
        self.cloud_only_counts.frames += 1;
        if relabelled.is_none() {
            // A pixel ties in depth with the table: only GL's own depth test knows which of
            // the two the whole frame shows, so this frame is drawn whole.
            self.cloud_only_counts.drawn_whole += 1;
        }
        Ok(relabelled.is_some())
    }

    /// Draws and reads back one depth + labels frame; in a cloud-only pass that left shapes
    /// out, the camera to relabel the pixels they hide with.
    fn draw_depth_and_labels<M: ModelType>(
        &mut self,
        data: &mut MjData<M>,
        cam_id: usize,
        geom_labels: &[u8],
        pass: FramePass,
        frame: &mut Frame,
    ) -> Result<Option<FrameCamera>, CoreError> {
        let mode = DrawMode::Segmentation { geom_labels, pass };
        let camera = self.draw(data, cam_id, mode)?;
        let (near, far) = (self.near_m as f32, self.far_m as f32);
        let format = ReadbackFormat::new(self.size as usize, self.depth_convention, near, far);
        let colour = if format.bytes_per_pixel == 3 {
            &self.rgb_scratch
        } else {
            &self.rgba_scratch
        };
        readback::convert_frame(&format, colour, &self.depth_scratch, &self.id_labels, frame);
        Ok(camera)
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

    /// Draws a frame into the scratch buffers; a cloud-only pass that left shapes out returns
    /// the camera it drew with.
    fn draw<M: ModelType>(
        &mut self,
        data: &mut MjData<M>,
        cam_id: usize,
        mode: DrawMode,
    ) -> Result<Option<FrameCamera>, CoreError> {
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
    ) -> Result<Option<FrameCamera>, CoreError> {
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
        let mut frame_camera = None;
        if let DrawMode::Segmentation { geom_labels, pass } = mode {
            // SAFETY: the scene was just updated; its geoms are ours until the next update.
            let scene = unsafe { gl.scene.ffi_mut() };
            label_scene(scene, geom_labels, &mut self.id_labels);
            cull::cull_outside_frustum(scene, &self.geom_rbound);
            if pass == FramePass::CloudOnly {
                frame_camera = cloud_only::drop_background(
                    scene,
                    geom_labels,
                    Label::Background as u8,
                    &mut self.dropped,
                );
            }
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
                .map(|_| frame_camera)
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
        Ok(frame_camera)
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
    Segmentation {
        geom_labels: &'a [u8],
        pass: FramePass,
    },
    Color {
        visual_meshes: bool,
    },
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
