//! The planner on envs: one env's scene, or many envs of a pool in parallel. The expert sits
//! above the env: it borrows a scene's state (`Env::scene_state`) and never steps it.

use super::planner::{self, ExpertCache, Plan, PlanFailure, PlannerParams};
use crate::env::Env;
use crate::error::CoreError;
use crate::pool::EnvPool;

/// The expert's plan from `env`'s current state to a grasp of its target.
pub fn plan_env(
    env: &mut Env,
    cache: &ExpertCache,
    params: &PlannerParams,
) -> Result<Plan, PlanFailure> {
    let scene = env.scene_state().ok_or(PlanFailure::NoScene)?;
    planner::plan(scene, cache, params)
}

/// The expert's plans for the envs `ids` of `pool` (in that order), computed in parallel on
/// the pool's threads; `cache` keeps grasp sets across scenes.
pub fn plan_pool(
    pool: &mut EnvPool,
    ids: &[usize],
    cache: &ExpertCache,
    params: &PlannerParams,
) -> Result<Vec<Result<Plan, PlanFailure>>, CoreError> {
    pool.map_envs(ids, |env| plan_env(env, cache, params))
}
