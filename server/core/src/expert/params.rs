//! The planner's parameters, read by the search (`planner`) and its parts (`goal_set`,
//! `scene_cost`, `waypoints`): a leaf the parts depend on, so none of them depends on the
//! search.

use super::chomp::ChompParams;

/// The CHOMP iterations a plan may spend by default, summed over the goals it optimises: six
/// goals optimised in full (40 iterations each), about what the former default, a 1 s wall
/// clock, allowed on an idle 2-core machine (a goal's 40 iterations and its contact checks
/// take 0.12-0.16 s there; docs/reports/expert.md, "Iteration-bounded planner"). A count, not
/// the clock: the plan is a function of the state alone, on any machine under any load.
pub const DEFAULT_PLANNING_ITERATIONS: usize = 240;

#[derive(Clone, Debug)]
pub struct PlannerParams {
    /// Most CHOMP iterations one plan spends, summed over the goals it optimises (the last goal
    /// tried gets what is left); `None`: the whole search, `max_planning_iterations()`. The
    /// default bound: counted, so plans depend on the state only.
    pub planning_iterations: Option<usize>,
    /// An optional wall-clock budget of one plan, checked between goals (IK and CHOMP); `None`:
    /// no clock. Where it binds, the plan depends on the machine's speed and load.
    pub time_budget_s: Option<f64>,
    /// Distance of the standoff pose behind the grasp, along the approach.
    pub standoff_m: f64,
    /// Most goals (grasp + standoff with IK) kept from the grasp set.
    pub max_goals: usize,
    pub chomp: ChompParams,
    /// Clearances the obstacle cost asks of arm spheres: obstacles, table, target (arm links
    /// only; the gripper may come close to the target).
    pub margin_obstacle_m: f64,
    pub margin_table_m: f64,
    pub margin_target_m: f64,
    /// Largest hand motion per env step on the way to the standoff, and on the approach.
    pub step_m: f64,
    pub step_rad: f64,
    pub approach_step_m: f64,
    /// A hand this close to a grasp pose (position, and rotation angle) grasps now: an empty
    /// plan. The env's steps land within about 3 mm (up to 9 mm) and a degree of their pose.
    pub grasp_now_m: f64,
    pub grasp_now_rad: f64,
    /// A hand on a grasp's approach corridor goes straight on to the grasp instead of back to
    /// the standoff: turned at most `approach_rad` from the grasp orientation, at most
    /// `approach_lateral_m` off the approach axis, and along it between the standoff and the
    /// grasp, `approach_along_m` of slack at either end. Wide enough to hold about half the
    /// DART perturbations of the approach (+-3 cm, +-0.2 rad per axis; at 0.15 rad and 1.5 cm
    /// most of them backed off); the path back onto the axis is contact-checked like any.
    pub approach_rad: f64,
    pub approach_lateral_m: f64,
    pub approach_along_m: f64,
}

impl Default for PlannerParams {
    fn default() -> Self {
        Self {
            planning_iterations: Some(DEFAULT_PLANNING_ITERATIONS),
            time_budget_s: None,
            standoff_m: 0.08,
            max_goals: 12,
            chomp: ChompParams::default(),
            margin_obstacle_m: 0.04,
            margin_table_m: 0.03,
            margin_target_m: 0.03,
            step_m: 0.05,
            step_rad: 0.3,
            approach_step_m: 0.02,
            grasp_now_m: 0.01,
            grasp_now_rad: 0.1,
            approach_rad: 0.25,
            approach_lateral_m: 0.025,
            approach_along_m: 0.01,
        }
    }
}

impl PlannerParams {
    /// The CHOMP iterations of the whole search: every goal (at most `max_goals`) optimised
    /// in full. A larger `planning_iterations` changes nothing.
    pub fn max_planning_iterations(&self) -> usize {
        self.max_goals * self.chomp.max_iterations
    }

    /// The wall-clock planner of releases before 0.4.0: `time_budget_s` alone, no count.
    pub fn wall_clock(time_budget_s: f64) -> Self {
        Self {
            planning_iterations: None,
            time_budget_s: Some(time_budget_s),
            ..Self::default()
        }
    }
}
