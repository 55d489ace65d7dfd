#![allow(dead_code)]
//! Helpers shared by the integration tests.

use hcg_core::scripted::TopDownGrasp;
use hcg_core::{Env, EnvConfig, StepInfo};

pub fn env_with(cfg: EnvConfig) -> Env {
    Env::new(0, cfg, &hcg_core::deps_dir()).expect("env (did scripts/setup.sh run?)")
}

/// Runs the scripted policy until the episode ends; returns the last info.
pub fn run_scripted(env: &mut Env, policy: &mut TopDownGrasp) -> StepInfo {
    loop {
        let (a, g) = policy.act(env);
        let info = *env.step(&a, g).expect("step");
        if info.done {
            return info;
        }
    }
}
