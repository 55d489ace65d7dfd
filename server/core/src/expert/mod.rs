//! The expert: antipodal grasp sets per object, and a planner in the spirit of OMG-Planner that
//! picks a grasp from the scene's reachable, collision-free goal set while optimising a
//! joint-space trajectory (CHOMP-style covariant updates on signed distances), then turns it
//! into env actions. Reads the simulation; never steps it.

pub mod arm_model;
pub mod chomp;
pub mod geometry;
pub mod grasps;
pub mod planner;
pub mod rollout;
