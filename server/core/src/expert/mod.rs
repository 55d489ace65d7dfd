//! The expert: antipodal grasp sets per object, and a planner in the spirit of OMG-Planner that
//! picks a grasp from the scene's reachable, collision-free goal set while optimising a
//! joint-space trajectory (CHOMP-style covariant updates on signed distances), then turns it
//! into env actions. Sits above the env and the pool: reads a scene's state (`SceneState`),
//! never steps it, except the rollout loop, which drives a pool through its public API.

pub mod arm_model;
mod cache;
pub mod chomp;
pub mod envs;
pub mod geometry;
mod goal_set;
pub mod grasps;
pub mod params;
pub mod planner;
pub mod rollout;
mod scene_cost;
mod waypoints;

pub use envs::{plan_env, plan_pool};
