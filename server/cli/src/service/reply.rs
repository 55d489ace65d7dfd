//! Replies from a pool's state: the batch of a Reset or Step (one buffer per field), or some
//! of its rows (an env subset's Step, a RecvStep), images, the env ids a request lists,
//! checked, and the hand geometry the server reports.

use std::time::Instant;

use hcg_core::env::JOINT_DIMS;
use hcg_core::episode::Termination;
use hcg_core::pool::Batch;
use hcg_core::{EnvPool, StepInfo};
use nalgebra::Isometry3;

use super::error::ServiceError;
use super::proto;
use super::tensor;

/// Packs the whole pool's batch into one reply, one buffer per field, with the images the
/// pool asked for.
pub fn batch_response(
    pool: &mut EnvPool,
    images: &[proto::ImageKind],
    started: Instant,
) -> Result<proto::StepResponse, ServiceError> {
    let all: Vec<usize> = (0..pool.len()).collect();
    let images = images
        .iter()
        .map(|&kind| {
            Ok(proto::RenderedImages {
                kind: kind as i32,
                pixels: Some(render_images(pool, &all, kind)?),
            })
        })
        .collect::<Result<Vec<_>, ServiceError>>()?;
    let b = pool.len();
    let p = pool.config().env.num_points;
    let world_from_ee = (0..b).map(|i| {
        let pose = pool
            .env(i)
            .and_then(|e| e.world_from_ee())
            .unwrap_or_else(nalgebra::Isometry3::identity);
        tensor::matrix(&pose)
    });
    let g = pool
        .config()
        .env
        .grouping
        .as_ref()
        .map_or(0, |s| s.indices_per_env());
    let batch = &pool.batch;
    let infos: Vec<&StepInfo> = batch.infos.iter().collect();
    Ok(proto::StepResponse {
        observation: Some(proto::Observation {
            // The batch the envs wrote, shared with the reply: no copy.
            points: Some(tensor::shared_f32s(&batch.points, &[b, p, 4])),
            joints: Some(tensor::shared_f32s(&batch.joints, &[b, JOINT_DIMS])),
            remaining: Some(tensor::u32s(&batch.remaining, &[b])),
            groups: (g > 0).then(|| tensor::shared_u16s(&batch.groups, &[b, g])),
        }),
        info: Some(episode_info(
            &infos,
            batch.was_reset.iter().copied(),
            world_from_ee,
        )),
        server_time_s: started.elapsed().as_secs_f64(),
        images,
        env_ids: (0..b as u32).collect(),
    })
}

/// Packs rows `ids` of `batch` (in that order) into one reply, copying each once; `pose_of`
/// gives an env's hand pose, `images` the rows' images.
pub fn rows_response(
    batch: &Batch,
    ids: &[usize],
    pose_of: impl Fn(usize) -> Option<Isometry3<f64>>,
    images: Vec<proto::RenderedImages>,
    started: Instant,
) -> proto::StepResponse {
    let b = ids.len();
    let p = batch.points.len() / batch.infos.len().max(1) / 4;
    let g = batch.groups.len() / batch.infos.len().max(1);
    let mut points = Vec::with_capacity(b * p * 4);
    let mut joints = Vec::with_capacity(b * JOINT_DIMS);
    let mut groups = Vec::with_capacity(b * g);
    for &i in ids {
        points.extend_from_slice(batch.points_of(i));
        joints.extend_from_slice(batch.joints_of(i));
        groups.extend_from_slice(batch.groups_of(i));
    }
    let infos: Vec<&StepInfo> = ids.iter().map(|&i| &batch.infos[i]).collect();
    let world_from_ee = ids
        .iter()
        .map(|&i| tensor::matrix(&pose_of(i).unwrap_or_else(Isometry3::identity)));
    let remaining: Vec<u32> = ids.iter().map(|&i| batch.remaining[i]).collect();
    proto::StepResponse {
        observation: Some(proto::Observation {
            points: Some(tensor::f32s(&points, &[b, p, 4])),
            joints: Some(tensor::f32s(&joints, &[b, JOINT_DIMS])),
            remaining: Some(tensor::u32s(&remaining, &[b])),
            groups: (g > 0).then(|| tensor::shared_u16s(&std::sync::Arc::new(groups), &[b, g])),
        }),
        info: Some(episode_info(
            &infos,
            ids.iter().map(|&i| batch.was_reset[i]),
            world_from_ee,
        )),
        server_time_s: started.elapsed().as_secs_f64(),
        images,
        env_ids: ids.iter().map(|&i| i as u32).collect(),
    }
}

/// The info tensors of one reply's rows (`infos`, in order), each field packed once, straight
/// from the infos into its tensor's bytes; `was_reset` and `world_from_ee` give each row's
/// reset flag and hand pose.
fn episode_info(
    infos: &[&StepInfo],
    was_reset: impl Iterator<Item = bool>,
    world_from_ee: impl ExactSizeIterator<Item = [f64; 16]>,
) -> proto::EpisodeInfo {
    let b = infos.len();
    let f32_of = |f: fn(&StepInfo) -> f32| tensor::f32s_of(infos.iter().map(|i| f(i)), &[b]);
    let u32_of = |f: fn(&StepInfo) -> u32| tensor::u32s_of(infos.iter().map(|i| f(i)), &[b]);
    let u64_of = |f: fn(&StepInfo) -> u64| tensor::u64s_of(infos.iter().map(|i| f(i)), &[b]);
    let bool_of = |f: fn(&StepInfo) -> bool| tensor::bools(infos.iter().map(|i| f(i)), &[b]);
    proto::EpisodeInfo {
        reward: Some(f32_of(|i| i.reward)),
        done: Some(bool_of(|i| i.done)),
        success: Some(bool_of(|i| i.success)),
        collision: Some(bool_of(|i| i.collision)),
        lifted_m: Some(f32_of(|i| i.lifted_m)),
        termination: Some(tensor::u8s(
            infos
                .iter()
                .map(|i| termination_code(i.termination) as u8)
                .collect(),
            &[b],
        )),
        episode: Some(u64_of(|i| i.episode)),
        scene_seed: Some(u64_of(|i| i.scene_seed)),
        num_obstacles: Some(u32_of(|i| i.num_obstacles)),
        step: Some(u32_of(|i| i.step)),
        target_pixels: Some(u32_of(|i| i.target_pixels)),
        fresh_target_points: Some(u32_of(|i| i.fresh_target_points)),
        grasp_attempted: Some(bool_of(|i| i.grasp_attempted)),
        was_reset: Some(tensor::bools(was_reset, &[b])),
        world_from_ee: Some(tensor::matrices_of(world_from_ee, &[b, 4, 4])),
    }
}

/// The images of rows `ids` a reply of the pool carries.
pub fn step_images_of(
    pool: &mut EnvPool,
    ids: &[usize],
    images: &[proto::ImageKind],
) -> Result<Vec<proto::RenderedImages>, ServiceError> {
    images
        .iter()
        .map(|&kind| {
            Ok(proto::RenderedImages {
                kind: kind as i32,
                pixels: Some(render_images(pool, ids, kind)?),
            })
        })
        .collect()
}

/// The Panda hand's geometry as the core holds it (`hcg_core::hand`).
pub fn hand_geometry() -> proto::HandGeometry {
    use hcg_core::hand as h;
    proto::HandGeometry {
        tcp_in_hand_m: h::TCP_IN_HAND_M.to_vec(),
        finger_open_m: h::FINGER_OPEN_M,
        finger_root_z_m: h::FINGER_ROOT_Z_M,
        finger_tip_z_m: h::FINGER_TIP_Z_M,
        finger_half_extents_m: h::FINGER_HALF_M.to_vec(),
        palm_half_extents_m: h::PALM_HALF_M.to_vec(),
        palm_centre_z_m: h::PALM_CENTRE_Z_M,
        camera_in_hand_m: h::CAMERA_POS_IN_HAND_M.to_vec(),
        camera_tilt_deg: h::CAMERA_TILT_DEG,
    }
}

pub fn termination_code(t: Option<Termination>) -> proto::Termination {
    match t {
        None => proto::Termination::Unspecified,
        Some(Termination::Success) => proto::Termination::Success,
        Some(Termination::Collision) => proto::Termination::Collision,
        Some(Termination::Dropped) => proto::Termination::Dropped,
        Some(Termination::Timeout) => proto::Termination::Timeout,
        Some(Termination::FailedGrasp) => proto::Termination::FailedGrasp,
        Some(Termination::Unstable) => proto::Termination::Unstable,
    }
}

/// Checks env ids against the pool size; empty means every env.
pub fn env_ids(ids: &[u32], num_envs: usize) -> Result<Vec<usize>, ServiceError> {
    if ids.is_empty() {
        return Ok((0..num_envs).collect());
    }
    let mut seen = vec![false; num_envs];
    ids.iter()
        .map(|&i| {
            let i = i as usize;
            if i >= num_envs {
                return Err(ServiceError::invalid(
                    "env_ids",
                    format!("env id {i} out of range for a pool of {num_envs}"),
                ));
            }
            if std::mem::replace(&mut seen[i], true) {
                return Err(ServiceError::invalid(
                    "env_ids",
                    format!("env id {i} is listed twice"),
                ));
            }
            Ok(i)
        })
        .collect()
}

/// Refuses envs that were never reset (they have nothing to draw or plan from).
pub fn require_scenes(pool: &EnvPool, ids: &[usize]) -> Result<(), ServiceError> {
    match ids
        .iter()
        .find(|&&i| pool.env(i).and_then(|e| e.world_from_ee()).is_none())
    {
        Some(i) => Err(ServiceError::Precondition(format!(
            "env {i} has no scene yet: call Reset first"
        ))),
        None => Ok(()),
    }
}

pub fn render_images(
    pool: &mut EnvPool,
    ids: &[usize],
    kind: proto::ImageKind,
) -> Result<proto::Tensor, ServiceError> {
    let size = pool.config().env.image_size as usize;
    let n = ids.len();
    require_scenes(pool, ids)?;
    Ok(match kind {
        proto::ImageKind::Rgb | proto::ImageKind::Overview => {
            let out = pool.render_rgb(ids, kind == proto::ImageKind::Overview)?;
            tensor::u8s(out, &[n, size, size, 3])
        }
        proto::ImageKind::Depth | proto::ImageKind::Labels => {
            // Every pixel as drawn: an env whose observations' frames left the table and floor
            // out draws its frame again whole (`Env::whole_frame`).
            let frames = pool.whole_frames(ids)?;
            if kind == proto::ImageKind::Depth {
                let out: Vec<f32> = frames
                    .iter()
                    .flat_map(|f| f.depth_m.iter().copied())
                    .collect();
                tensor::f32s(&out, &[n, size, size])
            } else {
                let out: Vec<u8> = frames
                    .iter()
                    .flat_map(|f| f.labels.iter().copied())
                    .collect();
                tensor::u8s(out, &[n, size, size])
            }
        }
        proto::ImageKind::Unspecified => {
            return Err(ServiceError::invalid(
                "kinds",
                "IMAGE_KIND_UNSPECIFIED is not an image".into(),
            ));
        }
    })
}
