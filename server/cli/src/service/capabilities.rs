//! The optional features this server has, as GetServerInfoResponse.capabilities lists them:
//! the one list of their names. A client checks for a name before it relies on the feature
//! (`hcg.Client.require`), so a newer client can tell an older server apart.

/// Each name is a feature of the proto that a server may lack.
pub const CAPABILITIES: &[&str] = &[
    // StepRequest.env_ids: Step and StepStream step only the listed envs.
    "step_env_subset",
    // SendStep / RecvStep and CreatePoolRequest.batch_size: EnvPool-style asynchronous steps.
    "async_step",
    // PoolOptions.grouping: PointNet++ grouping indices with every observation (groups).
    "grouping",
    // PlanRequest / RolloutRequest.planning_iterations: the expert's iteration-bounded
    // planner (the default), GetServerInfoResponse.planning_iterations its default budget.
    "planning_iterations",
    // SaveState / RestoreState: an env's whole state as an opaque blob, restored into the same
    // or another pool of the same options, continuing bit for bit (since 0.5.0).
    "env_state",
    // ProbeGrasp and RolloutRequest.probe_grasps: would a grasp asked now succeed, tried and
    // undone in the server (hindsight grasp labels, since 0.5.0).
    "grasp_probe",
];

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn names_are_unique_lowercase_words() {
        let mut seen = std::collections::HashSet::new();
        for name in CAPABILITIES {
            assert!(seen.insert(name), "{name} listed twice");
            assert!(
                name.chars().all(|c| c.is_ascii_lowercase() || c == '_'),
                "{name}"
            );
        }
    }
}
