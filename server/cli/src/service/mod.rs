//! The gRPC service over the simulation core: the generated `hcg.v1` code (`proto`), tensors on
//! the wire (`tensor`), request options (`options`), the pool registry (`registry`: owners,
//! limits in envs and bytes), byte budgets (`budget`) and the one admission gate over both
//! (`admission`), the optional features it lists (`capabilities`), the token check (`auth`),
//! the accept loop and connection tracking (`accept`, `connection`, `oversize`), sessions that
//! own pools across connections (`session`), the pool
//! runner the service owns (`runner`: pools at work) and their teardown (`teardown`), the
//! StepStream loop (`stream`), the rollout thread (`rollout`), replies (`reply`, `expert`) and
//! the handlers (`simulator`). Only handlers touch tonic request types; only `jobs` catches
//! panics and only `error` maps errors to statuses.

pub mod accept;
pub mod admission;
pub mod auth;
pub mod budget;
pub mod capabilities;
pub mod connection;
pub mod error;
pub mod expert;
#[cfg(test)]
mod fuzz;
pub mod jobs;
pub mod options;
pub mod oversize;
pub mod registry;
pub mod reply;
pub mod rollout;
pub mod runner;
pub mod session;
pub mod simulator;
pub mod stream;
pub mod teardown;
pub mod tensor;

pub mod proto {
    tonic::include_proto!("hcg.v1");

    /// The encoded `FileDescriptorSet` of `hcg.v1`, served by gRPC reflection.
    pub const FILE_DESCRIPTOR_SET: &[u8] = tonic::include_file_descriptor_set!("hcg_v1_descriptor");
}

/// MuJoCo's version string, e.g. "3.17.0".
pub fn mujoco_version() -> String {
    // SAFETY: mj_versionString returns a pointer to a static NUL-terminated string.
    unsafe { std::ffi::CStr::from_ptr(mujoco_rs::mujoco_c::mj_versionString()) }
        .to_string_lossy()
        .into_owned()
}
