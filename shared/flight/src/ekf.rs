//! `ekf`: `sensors/*`, `arm/joint_state` and `control/wrench` in → `estimate/state`.

use crate::arm::{start_joints, ArmModel};
use crate::scenario::Resolved;
use omav_estimation::{EkfModel, EstimationParams, Estimator, FtSetup, Meas, ObserverSpec, VelocitySource};
use omav_messages::*;
use omav_models::Wrench;

/// `ekf`: the estimator core with the arm's configuration and the command fed from messages.
pub struct EkfCore {
    pub est: Estimator,
    arm: ArmModel,
    /// The nominal model the filter uses now (it moves with the arm).
    pub model: EkfModel,
}

/// The momentum observers a scenario runs: the published one first, then the sweep on the
/// same velocity, then those on the mocap velocity.
pub fn observers(res: &Resolved) -> Vec<ObserverSpec> {
    let m = &res.estimation.momentum;
    let o = &res.scenario.estimator;
    let same = std::iter::once(m.gain_per_s).chain(o.momentum_sweep_per_s.iter().copied()).map(|g| ObserverSpec { gain_per_s: g, velocity: m.velocity });
    same.chain(o.momentum_mocap_per_s.iter().map(|&g| ObserverSpec { gain_per_s: g, velocity: VelocitySource::Mocap })).collect()
}

impl EkfCore {
    pub fn new(res: &Resolved) -> Self {
        Self::with_params(res, &res.estimation, &observers(res))
    }

    /// The core with other estimation parameters than the scenario's (a filter run beside
    /// the flying one, `[estimator] compare_ekf`, which needs no observers of its own), on the
    /// same vehicle, with these momentum observers.
    pub fn with_params(res: &Resolved, p: &EstimationParams, observer_specs: &[ObserverSpec]) -> Self {
        let arm = ArmModel::new(res, &start_joints(res));
        let mp = arm.mass();
        let model = EkfModel { mass_kg: mp.mass_kg, inertia: mp.inertia_cog, cog_b: mp.cog_b, tip_b: arm.cfg.tip_b, ft_pos_b: arm.arm.ft_pos_b };
        let tare = (p.ft.tare_s * res.sensors.ft.rate_hz).round() as u32;
        let retare = (p.ft.retare_s * res.sensors.ft.rate_hz).round() as u32;
        let ft = FtSetup { tare_samples: tare, retare_samples: retare, bias_rw: (p.ft.bias_rw_n_sqrt_s, p.ft.bias_rw_nm_sqrt_s) };
        let m = &res.sensors.mocap;
        let est = Estimator::new(model, p.ekf.clone(), p.input.lag_s, p.input.thrust_calibration_s, arm.arm.mass_kg(), arm.cfg.cog_b, ft, observer_specs).with_mocap_stream(m.rate_hz, m.latency_s);
        Self { est, arm, model }
    }

    pub fn push(&mut self, m: Meas) {
        self.est.push(m);
    }

    /// One control step: predict to `now_ns` and apply what was pushed.
    pub fn step(&mut self, now_ns: u64) -> Option<EstimateState> {
        self.est.step(now_ns)
    }

    /// The arm moved: tool lever, arm COG and the whole vehicle's mass properties follow.
    pub fn on_joint_state(&mut self, js: &ArmJointState) {
        if self.arm.update(js) {
            let mp = self.arm.mass();
            let c = &self.arm.cfg;
            self.model = EkfModel { mass_kg: mp.mass_kg, inertia: mp.inertia_cog, cog_b: mp.cog_b, tip_b: c.tip_b, ft_pos_b: self.arm.arm.ft_pos_b };
            self.est.set_arm(c.tip_b, c.cog_b, mp.mass_kg, mp.inertia_cog, mp.cog_b);
        }
    }

    /// The command the controller sent: the models' input. The calibration's thrust scale
    /// acts on the command (the allocation is asked for w / scale), so the estimator's input
    /// is that command, which its model scales back to w.
    pub fn on_wrench(&mut self, cw: &ControlWrench) {
        let w = Wrench::new(cw.force_b_n[0], cw.force_b_n[1], cw.force_b_n[2], cw.torque_b_nm[0], cw.torque_b_nm[1], cw.torque_b_nm[2]);
        let s = self.est.thrust_scale();
        self.est.set_input(&(w / s));
        self.est.set_free_of_contact(cw.phase == omav_control::Phase::Free as u8);
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::path::Path;

    /// An estimate carries the origin of the newest sample it took in, and none (0) on a tick
    /// that only predicted: such a tick's simulated stamp is no monotonic origin to time from.
    #[test]
    fn a_tick_without_a_sample_carries_no_origin() {
        let res = crate::scenario::resolve(Path::new(concat!(env!("CARGO_MANIFEST_DIR"), "/../../deploy/scenarios/hover.toml"))).unwrap_or_else(|e| panic!("{e}"));
        let mut core = EkfCore::new(&res);
        let mocap = |stamp_ns: u64, origin_ns: u64| SensorsMocap {
            header: Header { seq: 1, stamp_ns, origin_ns, publish_ns: origin_ns },
            position_w_m: [0.0, 0.0, 0.3],
            q_wb: [1.0, 0.0, 0.0, 0.0],
            velocity_w_mps: [0.0; 3],
        };
        core.push(Meas::Mocap(mocap(10_000_000, 5_000)));
        let e = core.step(10_000_000).expect("initialised from the mocap frame");
        assert_eq!(e.header.origin_ns, 5_000);
        let e = core.step(15_000_000).expect("predicted on");
        assert_eq!(e.header.origin_ns, 0, "nothing new came");
        core.push(Meas::Mocap(mocap(20_000_000, 9_000)));
        assert_eq!(core.step(20_000_000).map(|e| e.header.origin_ns), Some(9_000));
    }

    /// On the legs with no FT sample yet (the EtherCAT link still coming up) and no command:
    /// the accelerometer feels the legs' support, and f̂_i stays at zero until the FT sensor
    /// speaks; then it follows the sensor.
    #[test]
    fn the_interaction_force_waits_for_the_ft_sensor() {
        let res = crate::scenario::resolve(Path::new(concat!(env!("CARGO_MANIFEST_DIR"), "/../../deploy/scenarios/hover.toml"))).unwrap_or_else(|e| panic!("{e}"));
        let mut core = EkfCore::new(&res);
        let h = |stamp_ns: u64| Header { seq: 1, stamp_ns, origin_ns: stamp_ns, publish_ns: stamp_ns };
        let mut worst: f64 = 0.0;
        for k in 1..=100u64 {
            let t = k * 2_000_000;
            if k % 5 == 0 {
                core.push(Meas::Mocap(SensorsMocap { header: h(t), position_w_m: [0.0, 0.0, 0.3], q_wb: [1.0, 0.0, 0.0, 0.0], velocity_w_mps: [0.0; 3] }));
            }
            core.push(Meas::Imu(SensorsImu { header: h(t), omega_b_radps: [0.0; 3], accel_b_mps2: [0.0, 0.0, 9.81], fc_mode: 0 }));
            if let Some(e) = core.step(t) {
                worst = worst.max(omav_models::math::v3(&e.force_i_b_n).norm());
            }
        }
        assert_eq!(worst, 0.0, "no FT sample: f̂_i at its prior");
    }

    /// The mocap stream is lost at its latency plus two periods after the newest frame's
    /// capture, at the stream's rate: DESIGN.md's 100 Hz (25 ms), and the vehicle's Motive at
    /// 200 Hz (`deploy/params/sensors_nuc.toml`, 15 ms), which a 20 ms failsafe needs.
    #[test]
    fn the_mocap_stream_is_lost_two_periods_after_its_latency() {
        let hover = Path::new(concat!(env!("CARGO_MANIFEST_DIR"), "/../../deploy/scenarios/hover.toml"));
        let nuc = Path::new(concat!(env!("CARGO_MANIFEST_DIR"), "/../../deploy/params/sensors_nuc.toml"));
        let design = crate::scenario::resolve(hover).unwrap_or_else(|e| panic!("{e}"));
        let vehicle = crate::scenario::resolve(hover).and_then(|r| r.with_sensors(nuc)).unwrap_or_else(|e| panic!("{e}"));
        for (res, timeout_ms) in [(design, 25u64), (vehicle, 15)] {
            let mut core = EkfCore::new(&res);
            let h = |stamp_ns: u64| Header { seq: 1, stamp_ns, origin_ns: stamp_ns, publish_ns: stamp_ns };
            let frame = |t: u64| Meas::Mocap(SensorsMocap { header: h(t), position_w_m: [0.0, 0.0, 0.3], q_wb: [1.0, 0.0, 0.0, 0.0], velocity_w_mps: [0.0; 3] });
            core.push(frame(1_000_000));
            let lost_at = |core: &mut EkfCore, t_ms: u64| core.step(t_ms * 1_000_000).map(|e| e.sensors_lost & omav_messages::lost::MOCAP != 0);
            assert_eq!(lost_at(&mut core, 1 + timeout_ms), Some(false), "{timeout_ms} ms: not yet");
            assert_eq!(lost_at(&mut core, 2 + timeout_ms), Some(true), "{timeout_ms} ms: lost");
            core.push(frame((20 + timeout_ms) * 1_000_000));
            assert_eq!(lost_at(&mut core, 21 + timeout_ms), Some(false), "{timeout_ms} ms: back with the next frame");
        }
    }
}
