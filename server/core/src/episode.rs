//! Episode rules: what ends an episode, the reward, and the per-step info. Pure data and
//! small decisions; the env applies them to the simulation.

use serde::Serialize;

/// Why an episode ended.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Termination {
    /// The target was grasped and lifted past the success height.
    Success,
    /// A robot link touched an obstacle or the table before the grasp.
    Collision,
    /// The target fell off the table.
    Dropped,
    /// The horizon ran out.
    Timeout,
    /// The fingers closed and lifted, but the target did not come along.
    FailedGrasp,
    /// The physics diverged (MuJoCo warning or non-finite state); the env needs a reset.
    Unstable,
}

impl Termination {
    pub fn reward(self) -> f32 {
        match self {
            Termination::Success => 1.0,
            Termination::Collision => -1.0,
            _ => 0.0,
        }
    }

    pub fn as_str(self) -> &'static str {
        match self {
            Termination::Success => "success",
            Termination::Collision => "collision",
            Termination::Dropped => "dropped",
            Termination::Timeout => "timeout",
            Termination::FailedGrasp => "failed_grasp",
            Termination::Unstable => "unstable",
        }
    }
}

/// What one step reports besides the observation.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize)]
pub struct StepInfo {
    pub reward: f32,
    pub done: bool,
    pub success: bool,
    pub collision: bool,
    /// Height the target rose above where it rested at the start of the episode.
    pub lifted_m: f32,
    /// Target pixels in the current view.
    pub target_pixels: u32,
    /// Target points this frame added to the aggregated cloud (0 when the target is out of view).
    pub fresh_target_points: u32,
    pub grasp_attempted: bool,
    pub termination: Option<Termination>,
    pub step: u32,
    pub episode: u64,
    pub scene_seed: u64,
    /// Obstacles the scene really holds (the target not counted).
    pub num_obstacles: u32,
}

impl StepInfo {
    pub fn end(&mut self, why: Termination) {
        self.done = true;
        self.termination = Some(why);
        self.reward = why.reward();
        self.success = why == Termination::Success;
        self.collision = why == Termination::Collision;
    }
}

/// Class of a body for contact rules.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum BodyClass {
    Robot,
    Target,
    Obstacle,
    /// Table, floor, world.
    Static,
}

/// Does a contact between these two classes count as a collision during the approach?
pub fn is_collision(a: BodyClass, b: BodyClass) -> bool {
    use BodyClass::*;
    matches!(
        (a, b),
        (Robot, Obstacle) | (Obstacle, Robot) | (Robot, Static) | (Static, Robot)
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rewards_follow_the_method() {
        assert_eq!(Termination::Success.reward(), 1.0);
        assert_eq!(Termination::Collision.reward(), -1.0);
        assert_eq!(Termination::Timeout.reward(), 0.0);
        let mut info = StepInfo::default();
        info.end(Termination::Collision);
        assert!(info.done && info.collision && !info.success && info.reward == -1.0);
    }

    #[test]
    fn touching_the_target_is_not_a_collision() {
        assert!(!is_collision(BodyClass::Robot, BodyClass::Target));
        assert!(is_collision(BodyClass::Static, BodyClass::Robot));
        assert!(!is_collision(BodyClass::Obstacle, BodyClass::Static));
    }
}
