//! The sensor drivers' cores: each turns a raw `hw/*` frame into a validated `sensors/*`
//! message in SI units and the body frame, stamps its origin, and counts what it rejects. The
//! driver services and `omav experiment` run these same step functions; nothing here does IO.

pub mod arm_bus;

use omav_messages::{Header, HwFt, HwImu, HwMocap, Invalid, SensorsFt, SensorsImu, SensorsMocap, Validate};
use omav_models::math::{arr3, quat_from_wxyz, quat_to_wxyz, v3, V3};

/// Why a frame was not passed on.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Rejection {
    /// The frame failed validation (non-finite, out of range, not a unit quaternion).
    Invalid(Invalid),
    /// Its stamp is not newer than the last accepted one.
    StaleStamp,
    /// The sensor flagged it (FT status word non-zero, mocap body untracked).
    SensorFault,
}

/// Counts per driver, for `system/health` and the run report.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct DriverStats {
    pub accepted: u64,
    pub rejected: u64,
    /// Frames lost upstream, from gaps in the sequence numbers.
    pub seq_gaps: u64,
}

/// Counts frames missing upstream from the sequence numbers of every frame received
/// (accepted or not: a frame this driver rejects is not lost upstream).
fn track_seq(stats: &mut DriverStats, last_seq: &mut u64, h: &Header) {
    if *last_seq != 0 && h.seq > *last_seq + 1 {
        stats.seq_gaps += h.seq - *last_seq - 1;
    }
    *last_seq = (*last_seq).max(h.seq);
}

fn next_header(seq_out: &mut u64, h: &Header, now_ns: u64) -> Header {
    *seq_out += 1;
    // The driver is where a raw sample enters the stack: its origin is now.
    Header { seq: *seq_out, stamp_ns: h.stamp_ns, origin_ns: now_ns, publish_ns: now_ns }
}

/// The FT driver: sensor frame → body frame (the sensor's axes are mounted along the body's).
#[derive(Debug, Clone, Default)]
pub struct FtDriver {
    pub stats: DriverStats,
    last_seq: u64,
    last_stamp: Option<u64>,
    seq_out: u64,
}

impl FtDriver {
    pub fn step(&mut self, hw: &HwFt, now_ns: u64) -> Result<SensorsFt, Rejection> {
        track_seq(&mut self.stats, &mut self.last_seq, &hw.header);
        let r = (|| {
            hw.validate().map_err(Rejection::Invalid)?;
            if hw.status != 0 {
                return Err(Rejection::SensorFault);
            }
            if self.last_stamp.is_some_and(|s| hw.header.stamp_ns <= s) {
                return Err(Rejection::StaleStamp);
            }
            Ok(())
        })();
        if let Err(e) = r {
            self.stats.rejected += 1;
            return Err(e);
        }
        self.last_stamp = Some(hw.header.stamp_ns);
        self.stats.accepted += 1;
        let header = next_header(&mut self.seq_out, &hw.header, now_ns);
        Ok(SensorsFt { header, force_b_n: hw.force_s_n, torque_b_nm: hw.torque_s_nm, saturated: hw.saturated })
    }
}

/// The IMU driver: IMU frame → body frame (mounted along the body axes).
#[derive(Debug, Clone, Default)]
pub struct ImuDriver {
    pub stats: DriverStats,
    last_seq: u64,
    last_stamp: Option<u64>,
    seq_out: u64,
}

impl ImuDriver {
    pub fn step(&mut self, hw: &HwImu, now_ns: u64) -> Result<SensorsImu, Rejection> {
        track_seq(&mut self.stats, &mut self.last_seq, &hw.header);
        if let Err(e) = hw.validate() {
            self.stats.rejected += 1;
            return Err(Rejection::Invalid(e));
        }
        if self.last_stamp.is_some_and(|s| hw.header.stamp_ns <= s) {
            self.stats.rejected += 1;
            return Err(Rejection::StaleStamp);
        }
        self.last_stamp = Some(hw.header.stamp_ns);
        self.stats.accepted += 1;
        let header = next_header(&mut self.seq_out, &hw.header, now_ns);
        Ok(SensorsImu { header, omega_b_radps: hw.gyro_i_radps, accel_b_mps2: hw.accel_i_mps2, fc_mode: hw.fc_mode })
    }
}

/// Velocity from differentiated mocap positions is smoothed by a first-order filter with this
/// time constant (s): the raw difference of 0.5 mm noise at 100 Hz would be 0.07 m/s noise.
pub const MOCAP_VELOCITY_TAU_S: f64 = 0.02;

/// The mocap driver: marker frame = body frame; velocity by filtered differentiation.
#[derive(Debug, Clone, Default)]
pub struct MocapDriver {
    pub stats: DriverStats,
    last_seq: u64,
    seq_out: u64,
    last: Option<(u64, V3)>,
    vel: V3,
}

impl MocapDriver {
    pub fn step(&mut self, hw: &HwMocap, now_ns: u64) -> Result<SensorsMocap, Rejection> {
        track_seq(&mut self.stats, &mut self.last_seq, &hw.header);
        if let Err(e) = hw.validate() {
            self.stats.rejected += 1;
            return Err(Rejection::Invalid(e));
        }
        if hw.tracked == 0 {
            self.stats.rejected += 1;
            return Err(Rejection::SensorFault);
        }
        let p = v3(&hw.position_w_m);
        if let Some((t0, p0)) = self.last {
            if hw.header.stamp_ns <= t0 {
                self.stats.rejected += 1;
                return Err(Rejection::StaleStamp);
            }
            let dt = (hw.header.stamp_ns - t0) as f64 * 1e-9;
            let raw = (p - p0) / dt;
            let a = 1.0 - (-dt / MOCAP_VELOCITY_TAU_S).exp();
            self.vel += (raw - self.vel) * a;
        }
        self.last = Some((hw.header.stamp_ns, p));
        self.stats.accepted += 1;
        let header = next_header(&mut self.seq_out, &hw.header, now_ns);
        let q = quat_from_wxyz(&hw.q_wm);
        Ok(SensorsMocap { header, position_w_m: hw.position_w_m, q_wb: quat_to_wxyz(&q), velocity_w_mps: arr3(&self.vel) })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use omav_messages::Q_IDENTITY;

    fn ft(seq: u64, stamp: u64) -> HwFt {
        HwFt { header: Header { seq, stamp_ns: stamp, origin_ns: 0, publish_ns: stamp }, force_s_n: [1.0, 2.0, 3.0], torque_s_nm: [0.0; 3], status: 0, saturated: 0 }
    }

    #[test]
    fn ft_rejects_nan_fault_and_stale_and_counts_gaps() {
        let mut d = FtDriver::default();
        let m = d.step(&ft(1, 1000), 1500).unwrap();
        assert_eq!((m.header.seq, m.header.origin_ns, m.header.stamp_ns), (1, 1500, 1000));
        let mut bad = ft(2, 2000);
        bad.force_s_n[1] = f64::NAN;
        assert_eq!(d.step(&bad, 2500), Err(Rejection::Invalid(Invalid::NonFinite("force_s_n"))));
        let mut fault = ft(3, 3000);
        fault.status = 4;
        assert_eq!(d.step(&fault, 3500), Err(Rejection::SensorFault));
        assert_eq!(d.step(&ft(4, 1000), 4500), Err(Rejection::StaleStamp));
        let m = d.step(&ft(7, 7000), 7500).unwrap();
        assert_eq!(m.header.seq, 2);
        // Frames 5 and 6 never arrived; 2, 3 and 4 arrived and were rejected here.
        assert_eq!(d.stats, DriverStats { accepted: 2, rejected: 3, seq_gaps: 2 });
    }

    #[test]
    fn mocap_velocity_converges_to_the_true_velocity() {
        let mut d = MocapDriver::default();
        let mut v = V3::zeros();
        for k in 0..100u64 {
            let t = k * 10_000_000;
            let hw =
                HwMocap { header: Header { seq: k + 1, stamp_ns: t, origin_ns: 0, publish_ns: t }, frame_number: k, position_w_m: [0.5 * t as f64 * 1e-9, 0.0, 1.0], q_wm: Q_IDENTITY, tracked: 1 };
            v = v3(&d.step(&hw, t).unwrap().velocity_w_mps);
        }
        assert!((v.x - 0.5).abs() < 1e-9, "{v:?}");
        let mut untracked = HwMocap { q_wm: Q_IDENTITY, ..Default::default() };
        untracked.header.stamp_ns = 2_000_000_000;
        assert_eq!(d.step(&untracked, 0), Err(Rejection::SensorFault));
    }
}
