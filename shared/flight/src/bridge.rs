//! `actuator-bridge`: `control/wrench` → allocation → `actuators/command` and `hw/actuators`,
//! with the virtual disturbance of eq. 75–76 added at the actuators and the failsafe's last
//! line.

use crate::arm::hdr;
use crate::failsafe::FC_HOLD_MAX_S;
use crate::scenario::{Resolved, VirtualDisturbance, MAX_VIRTUAL};
use omav_messages::*;
use omav_models::math::{quat_from_wxyz, v3, V3};
use omav_models::{Airframe, Wrench};

/// The virtual disturbance (d_v world, τ_v body) a schedule has in effect at time t.
pub fn virtual_at(schedule: &[VirtualDisturbance], t: f64) -> (V3, V3) {
    let mut f = V3::zeros();
    let mut tq = V3::zeros();
    for v in schedule.iter().take(MAX_VIRTUAL) {
        if t >= v.start_s && t < v.end_s {
            f += v3(&v.force_w_n);
            tq += v3(&v.torque_b_nm);
        }
    }
    (f, tq)
}

/// What the bridge made of one wrench.
#[derive(Debug, Clone, Copy)]
pub struct BridgeOutput {
    pub command: ActuatorsCommand,
    /// The frame for the flight controller; None when it failed validation (the previous
    /// frame stays in effect and the rejection is counted).
    pub hw: Option<HwActuators>,
    /// The virtual disturbance it added (for the plant's bookkeeping of the truth).
    pub virtual_force_w_n: V3,
    pub virtual_torque_b_nm: V3,
}

/// `actuator-bridge`: allocation and the last check before the hardware, and the last line of
/// the failsafe (docs/safety.md): it raises the controller's safety state with what the
/// supervisor says is lost, refuses a disarm in the air, and asks the flight controller to
/// hold (then land) when the chain cannot fly. With the controller silent past its timeout
/// the shell calls [`BridgeCore::timeout`], which needs no supervisor.
#[derive(Debug, Clone)]
pub struct BridgeCore {
    airframe: Airframe,
    prev_tilt: [f64; 6],
    schedule: Vec<VirtualDisturbance>,
    pub rejections: u64,
    /// Armed once: from then on a disarm is a fault, not a command.
    flying: bool,
    /// Since when (simulated s) the flight controller has been asked to hold.
    fc_hold_since_s: Option<f64>,
    last: Option<ControlWrench>,
    /// The operator's phase (`system/mode.operator`): DISARMED keeps the rotors stopped.
    pub operator: u8,
}

impl BridgeCore {
    pub fn new(res: &Resolved) -> Self {
        Self {
            airframe: Airframe::new(&res.vehicle),
            prev_tilt: [0.0; 6],
            schedule: res.scenario.virtual_disturbance.clone(),
            rejections: 0,
            flying: false,
            fc_hold_since_s: None,
            last: None,
            operator: 0,
        }
    }

    pub fn step(&mut self, time_s: f64, now_ns: u64, cw: &ControlWrench) -> BridgeOutput {
        self.step_guarded(time_s, now_ns, cw, 0)
    }

    /// One wrench from the controller, with `supervisor_lost` ([`lost`] bits) from
    /// `system/mode`.
    pub fn step_guarded(&mut self, time_s: f64, now_ns: u64, cw: &ControlWrench, supervisor_lost: u32) -> BridgeOutput {
        self.last = Some(*cw);
        let mut c = *cw;
        let mut s = c.safety;
        let mut lost_now = c.lost | supervisor_lost;
        if supervisor_lost & lost::CONTROL != 0 {
            s = s.max(safety::FC_HOLD);
        }
        if self.flying && c.armed == 0 {
            // A controller without a state (restarted, no estimate yet) in the air.
            s = s.max(safety::FC_HOLD);
            lost_now |= lost::ESTIMATE;
            c.armed = 1;
        }
        if self.operator == operator::DISARMED {
            // Not armed by the operator: nothing spins (reached on the ground only: before
            // `arm`, by `abort` or `land` while armed there, and at the landing route's end).
            c.armed = 0;
            self.flying = false;
        }
        if lost_now != 0 && s == safety::NOMINAL {
            s = safety::DEGRADED;
        }
        self.flying |= c.armed == 1;
        self.emit(time_s, now_ns, &c, s, lost_now)
    }

    /// The controller has been silent past its timeout: the last wrench's frame, with the
    /// flight controller asked to hold. None on the ground (nothing to hold).
    pub fn timeout(&mut self, time_s: f64, now_ns: u64, supervisor_lost: u32) -> Option<BridgeOutput> {
        let c = self.last?;
        if !self.flying {
            return None;
        }
        let mut c = c;
        c.armed = 1;
        Some(self.emit(time_s, now_ns, &c, safety::FC_HOLD, c.lost | supervisor_lost | lost::CONTROL))
    }

    fn emit(&mut self, time_s: f64, now_ns: u64, cw: &ControlWrench, mut s: u8, lost_now: u32) -> BridgeOutput {
        let fc_mode = if s >= safety::FC_HOLD {
            let since = *self.fc_hold_since_s.get_or_insert(time_s);
            if s == safety::FC_LAND || time_s - since > FC_HOLD_MAX_S {
                s = safety::FC_LAND;
                fc::LAND
            } else {
                fc::HOLD
            }
        } else {
            self.fc_hold_since_s = None;
            fc::OFFBOARD
        };
        let w = Wrench::new(cw.force_b_n[0], cw.force_b_n[1], cw.force_b_n[2], cw.torque_b_nm[0], cw.torque_b_nm[1], cw.torque_b_nm[2]);
        // eq. 76: the virtual disturbance enters at the actuators, not at the EKF's input.
        let (d_v, tau_v) = virtual_at(&self.schedule, time_s);
        let dvb = quat_from_wxyz(&cw.q_wb_state).inverse() * d_v;
        let w_alloc = w - Wrench::new(dvb.x, dvb.y, dvb.z, tau_v.x, tau_v.y, tau_v.z);
        let al = if cw.armed == 0 {
            // Disarmed on the ground: nothing spins, nothing saturates.
            omav_models::Allocation { rotor_speed_radps: [0.0; 12], tilt_rad: self.prev_tilt, saturated_mask: 0, achieved: Wrench::zeros() }
        } else {
            self.airframe.allocate(&(w_alloc / cw.thrust_scale), &self.prev_tilt)
        };
        self.prev_tilt = al.tilt_rad;
        let a = al.achieved;
        let seq = cw.header.seq;
        let command = ActuatorsCommand {
            header: hdr(seq, now_ns, cw.header.origin_ns),
            rotor_speed_radps: al.rotor_speed_radps,
            tilt_rad: al.tilt_rad,
            achieved_force_b_n: [a[0], a[1], a[2]],
            achieved_torque_b_nm: [a[3], a[4], a[5]],
            saturated_mask: al.saturated_mask,
            safety: s,
            lost: lost_now,
        };
        let hw =
            HwActuators { header: hdr(seq, now_ns, cw.header.origin_ns), rotor_speed_radps: al.rotor_speed_radps, tilt_rad: al.tilt_rad, armed: cw.armed, fc_mode, hold_offset_w_m: cw.retreat_w_m };
        let hw = if hw.validate().is_ok() {
            Some(hw)
        } else {
            self.rejections += 1;
            None
        };
        BridgeOutput { command, hw, virtual_force_w_n: d_v, virtual_torque_b_nm: tau_v }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::scenario::resolve;
    use std::path::Path;

    fn l_slide() -> Resolved {
        resolve(Path::new(concat!(env!("CARGO_MANIFEST_DIR"), "/../../deploy/scenarios/l_slide.toml"))).unwrap_or_else(|e| panic!("{e}"))
    }

    /// A hover wrench from the controller: armed (or not), with its safety, lost bits and retreat.
    fn wrench(seq: u64, armed: u8, s: u8, lost_bits: u32) -> ControlWrench {
        ControlWrench {
            header: hdr(seq, seq * 5_000_000, seq * 5_000_000),
            force_b_n: [0.5, -0.3, 40.0],
            torque_b_nm: [0.01, 0.0, -0.02],
            armed,
            q_wb_state: Q_IDENTITY,
            thrust_scale: 1.0,
            safety: s,
            lost: lost_bits,
            retreat_w_m: [0.0, 0.0, RETREAT],
            ..Default::default()
        }
    }
    const RETREAT: f64 = 0.05;

    /// (safety, lost, fc_mode, armed) of what the bridge sent.
    fn sent(b: &BridgeOutput) -> (u8, u32, u8, u8) {
        let hw = b.hw.expect("a valid frame");
        assert_eq!(hw.hold_offset_w_m, [0.0, 0.0, RETREAT]);
        (b.command.safety, b.command.lost, hw.fc_mode, hw.armed)
    }

    #[test]
    fn step_guarded_raises_the_controllers_safety_with_the_supervisors_lost_bits() {
        let res = l_slide();
        #[allow(clippy::type_complexity)]
        let cases: [(&str, u8, u32, u32, (u8, u32, u8, u8)); 9] = [
            ("nominal", safety::NOMINAL, 0, 0, (safety::NOMINAL, 0, fc::OFFBOARD, 1)),
            ("supervisor: ft", safety::NOMINAL, 0, lost::FT, (safety::DEGRADED, lost::FT, fc::OFFBOARD, 1)),
            ("supervisor: recorder", safety::NOMINAL, 0, lost::RECORDER, (safety::DEGRADED, lost::RECORDER, fc::OFFBOARD, 1)),
            ("controller: imu", safety::DEGRADED, lost::IMU, 0, (safety::DEGRADED, lost::IMU, fc::OFFBOARD, 1)),
            ("controller holds, supervisor: imu", safety::HOLD, lost::MOCAP, lost::IMU, (safety::HOLD, lost::MOCAP | lost::IMU, fc::OFFBOARD, 1)),
            ("controller holds for the flight controller", safety::HOLD, 0, 0, (safety::HOLD, 0, fc::OFFBOARD, 1)),
            ("supervisor: control", safety::NOMINAL, 0, lost::CONTROL, (safety::FC_HOLD, lost::CONTROL, fc::HOLD, 1)),
            ("controller asks fc hold", safety::FC_HOLD, lost::ESTIMATE, 0, (safety::FC_HOLD, lost::ESTIMATE, fc::HOLD, 1)),
            ("controller asks fc land", safety::FC_LAND, lost::ESTIMATE, lost::FT, (safety::FC_LAND, lost::ESTIMATE | lost::FT, fc::LAND, 1)),
        ];
        for (name, s, cl, sup, want) in cases {
            let mut b = BridgeCore::new(&res);
            let out = b.step_guarded(1.0, 5_000_000, &wrench(1, 1, s, cl), sup);
            assert_eq!(sent(&out), want, "{name}");
            assert_eq!(out.command.header.seq, 1);
            assert!(out.command.rotor_speed_radps.iter().all(|w| *w > 0.0), "{name}: armed, the rotors spin");
        }
    }

    #[test]
    fn step_guarded_refuses_a_disarm_in_the_air() {
        let res = l_slide();
        let mut b = BridgeCore::new(&res);
        // On the ground a disarmed controller is obeyed: nothing spins.
        for k in 1..5 {
            let out = b.step_guarded(k as f64 * 0.005, k * 5_000_000, &wrench(k, 0, safety::NOMINAL, 0), 0);
            assert_eq!(sent(&out), (safety::NOMINAL, 0, fc::OFFBOARD, 0));
            assert_eq!(out.command.rotor_speed_radps, [0.0; 12]);
        }
        let out = b.step_guarded(0.025, 25_000_000, &wrench(5, 1, safety::NOMINAL, 0), 0);
        assert_eq!(sent(&out), (safety::NOMINAL, 0, fc::OFFBOARD, 1));
        // Once flown, a disarm (a controller with no state) is a fault: stay armed, FC holds.
        for k in 6..10 {
            let out = b.step_guarded(k as f64 * 0.005, k * 5_000_000, &wrench(k, 0, safety::NOMINAL, 0), 0);
            assert_eq!(sent(&out), (safety::FC_HOLD, lost::ESTIMATE, fc::HOLD, 1), "step {k}");
            assert!(out.command.rotor_speed_radps.iter().all(|w| *w > 0.0));
        }
        // The controller back: the hold is over.
        let out = b.step_guarded(0.05, 50_000_000, &wrench(10, 1, safety::NOMINAL, 0), 0);
        assert_eq!(sent(&out), (safety::NOMINAL, 0, fc::OFFBOARD, 1));
    }

    #[test]
    fn timeout_holds_then_lands_after_fc_hold_max() {
        let res = l_slide();
        let mut b = BridgeCore::new(&res);
        assert!(b.timeout(0.0, 0, 0).is_none(), "no wrench yet");
        b.step_guarded(0.5, 500_000_000, &wrench(1, 0, safety::NOMINAL, 0), 0);
        assert!(b.timeout(0.6, 600_000_000, 0).is_none(), "on the ground: nothing to hold");
        let last = wrench(2, 1, safety::DEGRADED, lost::IMU);
        b.step_guarded(1.0, 1_000_000_000, &last, 0);
        let t0 = 2.0;
        let out = b.timeout(t0, 2_000_000_000, 0).expect("in the air");
        assert_eq!(sent(&out), (safety::FC_HOLD, lost::IMU | lost::CONTROL, fc::HOLD, 1));
        assert_eq!(out.command.header.seq, last.header.seq, "the last wrench's frame");
        assert_eq!(out.command.header.stamp_ns, 2_000_000_000);
        let out = b.timeout(t0 + 1.0, 3_000_000_000, lost::FT).unwrap();
        assert_eq!(sent(&out), (safety::FC_HOLD, lost::IMU | lost::CONTROL | lost::FT, fc::HOLD, 1));
        // The hold's bound counts from the first timeout.
        let out = b.timeout(t0 + FC_HOLD_MAX_S, 0, 0).unwrap();
        assert_eq!(sent(&out).2, fc::HOLD);
        let out = b.timeout(t0 + FC_HOLD_MAX_S + 0.005, 0, 0).unwrap();
        assert_eq!(sent(&out), (safety::FC_LAND, lost::IMU | lost::CONTROL, fc::LAND, 1));
        let out = b.timeout(t0 + FC_HOLD_MAX_S + 1.0, 0, 0).unwrap();
        assert_eq!(sent(&out).2, fc::LAND);
        // A wrench that cannot fly either (the controller asks a hold) keeps landing.
        let out = b.step_guarded(t0 + FC_HOLD_MAX_S + 1.1, 0, &wrench(3, 1, safety::FC_HOLD, lost::ESTIMATE), 0);
        assert_eq!(sent(&out), (safety::FC_LAND, lost::ESTIMATE, fc::LAND, 1));
        // A flyable wrench ends the hold; the next timeout's bound starts again.
        let t1 = t0 + FC_HOLD_MAX_S + 2.0;
        let out = b.step_guarded(t1, 0, &wrench(4, 1, safety::NOMINAL, 0), 0);
        assert_eq!(sent(&out), (safety::NOMINAL, 0, fc::OFFBOARD, 1));
        let out = b.timeout(t1 + 0.5, 0, 0).unwrap();
        assert_eq!(sent(&out), (safety::FC_HOLD, lost::CONTROL, fc::HOLD, 1));
        let out = b.timeout(t1 + 0.5 + FC_HOLD_MAX_S, 0, 0).unwrap();
        assert_eq!(sent(&out).2, fc::HOLD);
    }

    #[test]
    fn fc_hold_from_the_controller_lands_after_fc_hold_max() {
        let res = l_slide();
        let mut b = BridgeCore::new(&res);
        b.step_guarded(1.0, 0, &wrench(1, 1, safety::NOMINAL, 0), 0);
        for (t, want) in [(2.0, fc::HOLD), (2.0 + FC_HOLD_MAX_S, fc::HOLD), (2.01 + FC_HOLD_MAX_S, fc::LAND)] {
            let out = b.step_guarded(t, 0, &wrench(2, 1, safety::FC_HOLD, lost::ESTIMATE), 0);
            assert_eq!(sent(&out).2, want, "at {t} s");
        }
    }

    #[test]
    fn virtual_at_sums_the_intervals_in_effect() {
        let v = |start_s, end_s, f: [f64; 3], t: [f64; 3]| VirtualDisturbance { start_s, end_s, force_w_n: f, torque_b_nm: t };
        let s = [v(1.0, 3.0, [1.0, 0.0, 0.0], [0.0; 3]), v(2.0, 4.0, [0.0, 2.0, -1.0], [0.0, 0.0, 0.3])];
        let z = V3::zeros();
        for (t, f, tq) in [
            (0.0, z, z),
            (0.999, z, z),
            (1.0, V3::new(1.0, 0.0, 0.0), z),
            (2.0, V3::new(1.0, 2.0, -1.0), V3::new(0.0, 0.0, 0.3)),
            (2.999, V3::new(1.0, 2.0, -1.0), V3::new(0.0, 0.0, 0.3)),
            (3.0, V3::new(0.0, 2.0, -1.0), V3::new(0.0, 0.0, 0.3)),
            (4.0, z, z),
        ] {
            assert_eq!(virtual_at(&s, t), (f, tq), "at {t} s");
        }
        assert_eq!(virtual_at(&[], 1.0), (z, z));
        // At most MAX_VIRTUAL intervals count (the scenario check refuses more).
        let many = vec![v(0.0, 1.0, [1.0, 0.0, 0.0], [0.0; 3]); MAX_VIRTUAL + 3];
        assert_eq!(virtual_at(&many, 0.5).0, V3::new(MAX_VIRTUAL as f64, 0.0, 0.0));
    }

    #[test]
    fn the_virtual_disturbance_enters_at_the_actuators() {
        let mut res = l_slide();
        let plain = BridgeCore::new(&res).step(1.5, 0, &wrench(1, 1, safety::NOMINAL, 0));
        res.scenario.virtual_disturbance = vec![VirtualDisturbance { start_s: 1.0, end_s: 2.0, force_w_n: [2.0, 0.0, -1.0], torque_b_nm: [0.0, 0.1, 0.0] }];
        let mut cw = wrench(1, 1, safety::NOMINAL, 0);
        // Yawed 90°: the world's x is the body's -y.
        let q = omav_models::math::Quat::from_euler_angles(0.0, 0.0, std::f64::consts::FRAC_PI_2);
        cw.q_wb_state = omav_models::math::quat_to_wxyz(&q);
        let out = BridgeCore::new(&res).step(1.5, 0, &cw);
        assert_eq!((out.virtual_force_w_n, out.virtual_torque_b_nm), (V3::new(2.0, 0.0, -1.0), V3::new(0.0, 0.1, 0.0)));
        assert_eq!(plain.command.saturated_mask | out.command.saturated_mask, 0);
        let d_f = v3(&plain.command.achieved_force_b_n) - v3(&out.command.achieved_force_b_n);
        let d_t = v3(&plain.command.achieved_torque_b_nm) - v3(&out.command.achieved_torque_b_nm);
        assert!((d_f - V3::new(0.0, -2.0, -1.0)).norm() < 1e-6, "the rotors make w - d_v (body): {d_f:?}");
        assert!((d_t - V3::new(0.0, 0.1, 0.0)).norm() < 1e-6, "{d_t:?}");
        // Outside its interval: nothing added.
        let after = BridgeCore::new(&res).step(2.0, 0, &wrench(1, 1, safety::NOMINAL, 0));
        assert_eq!(after.command.achieved_force_b_n, plain.command.achieved_force_b_n);
    }
}
