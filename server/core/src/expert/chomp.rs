//! Covariant trajectory optimisation in joint space (CHOMP): a fixed start and end, interior
//! waypoints moved along the smoothness metric's inverse applied to the gradient of
//! smoothness plus an obstacle cost, projected into the joint limits after every step.

use crate::robot::ARM_JOINTS;

pub type Q = [f64; ARM_JOINTS];

#[derive(Clone, Debug)]
pub struct ChompParams {
    /// Segments between start and end (interior waypoints = segments - 1).
    pub segments: usize,
    pub max_iterations: usize,
    /// Step size (CHOMP's 1 / eta).
    pub step: f64,
    /// Weight of smoothness against the obstacle cost.
    pub smoothness: f64,
    /// Largest change of any joint of any waypoint in one iteration, radians.
    pub max_update_rad: f64,
}

impl Default for ChompParams {
    fn default() -> Self {
        Self {
            segments: 20,
            max_iterations: 40,
            step: 0.02,
            smoothness: 0.5,
            max_update_rad: 0.08,
        }
    }
}

/// The obstacle cost of one waypoint and its gradient in joint space.
pub trait WaypointCost {
    fn cost(&mut self, q: &Q, gradient: Option<&mut Q>) -> f64;
}

/// A joint path from `start` to `end` (both included).
#[derive(Clone, Debug)]
pub struct Trajectory {
    pub waypoints: Vec<Q>,
    /// Obstacle cost summed over the waypoints, at the end.
    pub obstacle_cost: f64,
    pub iterations: usize,
}

/// Solves A x = r for A = tridiag(-1, 2, -1) (the finite-difference smoothness metric).
fn solve_smoothness(r: &mut [f64]) {
    let n = r.len();
    if n == 0 {
        return;
    }
    let mut c = vec![0.0; n];
    c[0] = -0.5;
    r[0] /= 2.0;
    for i in 1..n {
        let m = 2.0 + c[i - 1];
        c[i] = -1.0 / m;
        r[i] = (r[i] + r[i - 1]) / m;
    }
    for i in (0..n - 1).rev() {
        r[i] -= c[i] * r[i + 1];
    }
}

/// Optimises the path from `start` to `end`, starting from the straight line in joint space.
/// `keep_going` is asked before every iteration (a time budget).
pub fn optimise(
    start: &Q,
    end: &Q,
    limits: &[[f64; 2]; ARM_JOINTS],
    params: &ChompParams,
    cost: &mut impl WaypointCost,
    mut keep_going: impl FnMut() -> bool,
) -> Trajectory {
    let n = params.segments.max(2) - 1;
    let mut xi: Vec<Q> = (1..=n)
        .map(|i| {
            let s = i as f64 / (n + 1) as f64;
            std::array::from_fn(|j| start[j] + s * (end[j] - start[j]))
        })
        .collect();
    let mut iterations = 0;
    let mut grads = vec![[0.0; ARM_JOINTS]; n];
    let mut column = vec![0.0; n];
    for _ in 0..params.max_iterations {
        if !keep_going() {
            break;
        }
        iterations += 1;
        let mut total = 0.0;
        for (i, g) in grads.iter_mut().enumerate() {
            *g = [0.0; ARM_JOINTS];
            total += cost.cost(&xi[i], Some(g));
        }
        // Smoothness gradient: A xi - boundary terms = 2 xi_i - xi_{i-1} - xi_{i+1}.
        for i in 0..n {
            for j in 0..ARM_JOINTS {
                let prev = if i == 0 { start[j] } else { xi[i - 1][j] };
                let next = if i + 1 == n { end[j] } else { xi[i + 1][j] };
                grads[i][j] += params.smoothness * (2.0 * xi[i][j] - prev - next);
            }
        }
        // Covariant step: the update is A^-1 times the gradient, per joint.
        let mut biggest: f64 = 0.0;
        let mut updates = vec![[0.0; ARM_JOINTS]; n];
        for j in 0..ARM_JOINTS {
            for i in 0..n {
                column[i] = grads[i][j];
            }
            solve_smoothness(&mut column);
            for i in 0..n {
                updates[i][j] = params.step * column[i];
                biggest = biggest.max(updates[i][j].abs());
            }
        }
        let scale = if biggest > params.max_update_rad {
            params.max_update_rad / biggest
        } else {
            1.0
        };
        for i in 0..n {
            for j in 0..ARM_JOINTS {
                let [lo, hi] = limits[j];
                xi[i][j] = (xi[i][j] - scale * updates[i][j]).clamp(lo + 1e-3, hi - 1e-3);
            }
        }
        if total == 0.0 && biggest * scale < 1e-3 {
            break;
        }
    }
    let obstacle_cost: f64 = xi.iter().map(|q| cost.cost(q, None)).sum();
    let mut waypoints = Vec::with_capacity(n + 2);
    waypoints.push(*start);
    waypoints.extend(xi);
    waypoints.push(*end);
    Trajectory {
        waypoints,
        obstacle_cost,
        iterations,
    }
}

/// The CHOMP hinge on a clearance `d` with margin `eps`: 0 beyond eps, quadratic inside it,
/// linear through contact. Returns (cost, d cost / d d).
pub fn hinge(d: f64, eps: f64) -> (f64, f64) {
    if d < 0.0 {
        (-d + 0.5 * eps, -1.0)
    } else if d < eps {
        let e = d - eps;
        (e * e / (2.0 * eps), e / eps)
    } else {
        (0.0, 0.0)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn smoothness_solve_inverts_the_metric() {
        let x = [0.3, -1.0, 2.0, 0.5];
        let mut r: Vec<f64> = (0..4)
            .map(|i| {
                2.0 * x[i] - if i > 0 { x[i - 1] } else { 0.0 } - if i < 3 { x[i + 1] } else { 0.0 }
            })
            .collect();
        solve_smoothness(&mut r);
        for i in 0..4 {
            assert!((r[i] - x[i]).abs() < 1e-12);
        }
    }

    /// A "wall" in joint 0 around 0.5 that the straight line from 0 to 1 crosses at q1 = 0.
    struct Bump;
    impl WaypointCost for Bump {
        fn cost(&mut self, q: &Q, gradient: Option<&mut Q>) -> f64 {
            // Distance from the point (0.5, 0) in the (q0, q1) plane, minus a radius of 0.2.
            let (dx, dy) = (q[0] - 0.5, q[1]);
            let r = (dx * dx + dy * dy).sqrt().max(1e-9);
            let (c, dc) = hinge(r - 0.2, 0.1);
            if let Some(g) = gradient {
                g[0] += dc * dx / r;
                g[1] += dc * dy / r;
            }
            c
        }
    }

    #[test]
    fn the_path_bends_around_an_obstacle_and_keeps_its_ends() {
        let limits = [[-3.0, 3.0]; ARM_JOINTS];
        let start = [0.0; ARM_JOINTS];
        let mut end = [0.0; ARM_JOINTS];
        end[0] = 1.0;
        end[1] = 0.01;
        let params = ChompParams {
            max_iterations: 300,
            ..Default::default()
        };
        let t = optimise(&start, &end, &limits, &params, &mut Bump, || true);
        assert_eq!(t.waypoints.first(), Some(&start));
        assert_eq!(t.waypoints.last(), Some(&end));
        let worst = t
            .waypoints
            .iter()
            .map(|q| ((q[0] - 0.5).powi(2) + q[1].powi(2)).sqrt())
            .fold(f64::INFINITY, f64::min);
        assert!(
            worst > 0.2,
            "the path still passes through the obstacle ({worst})"
        );
    }
}
