//! `trajectory`: the task reference at a time → `reference/setpoint` (and the arm's tool
//! target, `arm/command`).

use crate::arm::hdr;
use crate::scenario::Resolved;
use omav_control::hybrid::SLIDE_SPEED_MPS;
use omav_control::Phase;
use omav_messages::*;
use omav_models::math::{arr3, quat_from_wxyz, quat_to_wxyz, Quat};
use omav_trajectory::task::{Setpoint, TaskReference, Waypoint};

/// `trajectory`: samples the task at the control rate.
#[derive(Debug, Clone)]
pub struct TrajectoryCore {
    reference: TaskReference,
    waypoints: Vec<Waypoint>,
    workpiece_pose: Vec<([f64; 3], [f64; 4], Quat)>,
    seq: u64,
}

impl TrajectoryCore {
    pub fn new(res: &Resolved) -> Self {
        let workpiece_pose = res.scenario.workpiece.iter().map(|w| (w.position_w_m, w.q_wp, quat_from_wxyz(&w.q_wp))).collect();
        Self { reference: res.reference.clone(), waypoints: res.scenario.waypoint.clone(), workpiece_pose, seq: 0 }
    }

    /// The setpoint message for time `time_s` (stamped `now_ns`) and the sample behind it.
    pub fn step(&mut self, time_s: f64, now_ns: u64) -> (ReferenceSetpoint, Setpoint) {
        self.seq += 1;
        let sp = self.reference.sample(time_s);
        // The phase the task plans (the controller reports the one it is in).
        let planned = if sp.push_n > 0.0 {
            if sp.velocity_w.norm() > SLIDE_SPEED_MPS {
                Phase::Slide
            } else {
                Phase::Contact
            }
        } else if self.waypoints[sp.segment].force_n > 0.0 {
            Phase::Retract
        } else {
            Phase::Free
        };
        let (wp_pos, wp_q, q_wp) = sp.workpiece.map(|i| self.workpiece_pose[i]).unwrap_or(([0.0; 3], Q_IDENTITY, Quat::identity()));
        let msg = ReferenceSetpoint {
            header: hdr(self.seq, now_ns, now_ns),
            position_w_m: arr3(&sp.position_w),
            q_wb: quat_to_wxyz(&sp.q_wr),
            velocity_w_mps: arr3(&sp.velocity_w),
            omega_r_radps: arr3(&sp.omega_r),
            accel_w_mps2: arr3(&sp.accel_w),
            workpiece_position_w_m: wp_pos,
            workpiece_q_wp: wp_q,
            force_ref_p_n: arr3(&(q_wp.inverse() * sp.push_w)),
            tip_target_b_m: arr3(&sp.tool_b),
            phase: planned as u8,
        };
        (msg, sp)
    }
}
