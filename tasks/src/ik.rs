//! Damped least-squares inverse kinematics on the tool site's Jacobian.
//!
//! dq = J^T (J J^T + lambda^2 I)^-1 e, with e the stacked position and rotation-vector error,
//! iterated on a scratch copy of the kinematics so the simulated state is never touched.

use crate::arm::{DOF, Side};
use crate::rotation::{Mat3, norm, rotation_error, sub};
use crate::sim::{ArmIndex, Data, Pose, Sim};

#[derive(Clone, Debug)]
pub struct IkParams {
    pub damping: f64,
    pub max_iterations: usize,
    /// Converged when the position error is below this (metres) ...
    pub pos_tolerance: f64,
    /// ... and the orientation error below this (radians).
    pub rot_tolerance: f64,
    /// Largest joint change per iteration (radians), which keeps far targets from overshooting.
    pub max_step: f64,
}

impl Default for IkParams {
    fn default() -> Self {
        IkParams {
            damping: 0.03,
            max_iterations: 200,
            pos_tolerance: 5e-4,
            rot_tolerance: 2e-3,
            max_step: 0.25,
        }
    }
}

#[derive(Clone, Debug)]
pub struct IkSolution {
    /// One angle per joint of the chain.
    pub q: Vec<f64>,
    pub pos_error: f64,
    pub rot_error: f64,
    pub iterations: usize,
    pub converged: bool,
}

/// A serial chain by its model addresses: the joints IK may move (hinges: one qpos and one dof
/// each), their limits, and the tool site it places. Any arm of any embodiment.
#[derive(Clone, Copy, Debug)]
pub struct Chain<'a> {
    pub qpos: &'a [usize],
    pub dof: &'a [usize],
    pub range: &'a [[f64; 2]],
    pub site: usize,
}

impl ArmIndex {
    pub fn chain(&self) -> Chain<'_> {
        Chain { qpos: &self.qpos, dof: &self.dof, range: &self.range, site: self.tcp_site }
    }
}

impl Sim {
    /// Inverse kinematics for one arm's tool site, on scratch data: the simulation is untouched.
    pub fn solve_ik(
        &mut self,
        side: Side,
        target: &Pose,
        q_init: &[f64; DOF],
        params: &IkParams,
    ) -> IkSolution {
        let (kin, arm) = self.kinematics(side);
        solve(kin, arm.chain(), Goal::Pose, target, q_init, params)
    }

    /// Forward kinematics of one arm's tool site at joint angles `q`, on scratch data.
    pub fn forward_kinematics(&mut self, side: Side, q: &[f64; DOF]) -> Pose {
        let (kin, arm) = self.kinematics(side);
        forward(kin, arm.chain(), q)
    }
}

/// What IK matches: the whole pose, or only the position (for tools whose orientation does not
/// matter, or whose site frames differ from robot to robot).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Goal {
    Pose,
    Position,
}

/// Forward kinematics of the tool site for joint angles `q` (other joints as in `kin`).
pub fn forward(kin: &mut Data, chain: Chain, q: &[f64]) -> Pose {
    for (&a, &v) in chain.qpos.iter().zip(q) {
        kin.qpos_mut()[a] = v;
    }
    kin.kinematics();
    Pose { pos: kin.site_xpos()[chain.site], rot: kin.site_xmat()[chain.site] }
}

pub fn solve(
    kin: &mut Data,
    chain: Chain,
    goal: Goal,
    target: &Pose,
    q_init: &[f64],
    params: &IkParams,
) -> IkSolution {
    let mut q = q_init.to_vec();
    let mut iterations = 0;
    loop {
        let pose = forward(kin, chain, &q);
        let ep = sub(target.pos, pose.pos);
        let er = rotation_error(&target.rot, &pose.rot);
        let (pos_error, rot_error) = (norm(ep), norm(er));
        let converged = pos_error < params.pos_tolerance
            && (goal == Goal::Position || rot_error < params.rot_tolerance);
        if converged || iterations == params.max_iterations {
            return IkSolution { q, pos_error, rot_error, iterations, converged };
        }
        iterations += 1;
        kin.com_pos(); // mj_jacSite reads cdof and subtree_com, which mj_comPos computes.
        let mut jac = chain_jacobian(kin, chain);
        let mut err = vec![ep[0], ep[1], ep[2], er[0], er[1], er[2]];
        if goal == Goal::Position {
            jac.truncate(3);
            err.truncate(3);
        }
        let dq = damped_step(&jac, &err, params.damping);
        let largest = dq.iter().fold(0.0f64, |m, v| m.max(v.abs()));
        let scale = if largest > params.max_step { params.max_step / largest } else { 1.0 };
        for (i, qi) in q.iter_mut().enumerate() {
            *qi = (*qi + scale * dq[i]).clamp(chain.range[i][0], chain.range[i][1]);
        }
    }
}

/// The 6 x n Jacobian (rows: linear xyz, angular xyz) restricted to the chain's joints.
fn chain_jacobian(kin: &Data, chain: Chain) -> Vec<Vec<f64>> {
    let (jacp, jacr) = kin.jac_site(true, true, chain.site);
    let nv = kin.model().ffi().nv as usize;
    let mut jac = vec![vec![0.0; chain.dof.len()]; 6];
    for row in 0..3 {
        for (col, &dof) in chain.dof.iter().enumerate() {
            jac[row][col] = jacp[row * nv + dof];
            jac[row + 3][col] = jacr[row * nv + dof];
        }
    }
    jac
}

/// J^T (J J^T + lambda^2 I)^-1 e, for an m x n Jacobian.
fn damped_step(jac: &[Vec<f64>], err: &[f64], damping: f64) -> Vec<f64> {
    let (m, n) = (jac.len(), jac[0].len());
    let mut a = vec![vec![0.0; m]; m];
    for i in 0..m {
        for j in 0..m {
            a[i][j] = (0..n).map(|k| jac[i][k] * jac[j][k]).sum();
        }
        a[i][i] += damping * damping;
    }
    let y = solve_symmetric_positive(a, err);
    (0..n).map(|k| (0..m).map(|i| jac[i][k] * y[i]).sum()).collect()
}

/// Cholesky solve of a symmetric positive definite system (the damping guarantees SPD).
fn solve_symmetric_positive(a: Vec<Vec<f64>>, b: &[f64]) -> Vec<f64> {
    let m = b.len();
    let mut l = vec![vec![0.0; m]; m];
    for i in 0..m {
        for j in 0..=i {
            let s: f64 = a[i][j] - (0..j).map(|k| l[i][k] * l[j][k]).sum::<f64>();
            l[i][j] = if i == j { s.max(1e-12).sqrt() } else { s / l[j][j] };
        }
    }
    let mut y = vec![0.0; m];
    for i in 0..m {
        y[i] = (b[i] - (0..i).map(|k| l[i][k] * y[k]).sum::<f64>()) / l[i][i];
    }
    let mut x = vec![0.0; m];
    for i in (0..m).rev() {
        x[i] = (y[i] - (i + 1..m).map(|k| l[k][i] * x[k]).sum::<f64>()) / l[i][i];
    }
    x
}

/// Tool-down orientation in the world: the tool axis (site z) points to -z.
pub fn tool_down(yaw: f64) -> Mat3 {
    let (s, c) = yaw.sin_cos();
    // Columns: x = (c, s, 0), y = (s, -c, 0), z = (0, 0, -1).
    [c, s, 0.0, s, -c, 0.0, 0.0, 0.0, -1.0]
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    #[allow(clippy::needless_range_loop)] // indices read as the matrix algebra they spell
    fn cholesky_solves_a_known_system() {
        let mut a = vec![vec![0.0; 6]; 6];
        for i in 0..6 {
            for j in 0..6 {
                a[i][j] = 1.0 / (1.0 + (i as f64 - j as f64).abs());
            }
            a[i][i] += 1.0;
        }
        let x_true = [1.0, -2.0, 0.5, 3.0, 0.0, -1.0];
        let mut b = vec![0.0; 6];
        for i in 0..6 {
            b[i] = (0..6).map(|j| a[i][j] * x_true[j]).sum();
        }
        let x = solve_symmetric_positive(a, &b);
        for i in 0..6 {
            assert!((x[i] - x_true[i]).abs() < 1e-10);
        }
    }

    #[test]
    fn tool_down_is_a_rotation_pointing_down() {
        let m = tool_down(0.7);
        let det = m[0] * (m[4] * m[8] - m[5] * m[7]) - m[1] * (m[3] * m[8] - m[5] * m[6])
            + m[2] * (m[3] * m[7] - m[4] * m[6]);
        assert!((det - 1.0).abs() < 1e-12);
        assert_eq!(crate::rotation::column(&m, 2), [0.0, 0.0, -1.0]);
    }
}
