//! The flight controller's own failsafe, as the plant plays it: the autopilot under the
//! companion computer takes over when the actuator bridge asks it to (`hw/actuators.fc_mode`
//! HOLD or LAND) or when the bridge's frames stop (offboard loss, like PX4's
//! `COM_OF_LOSS_T`). In HOLD it holds position and attitude where it engaged, moved by the
//! last hold offset the bridge sent (backed off from the surface the tool pressed on); in
//! LAND it descends at [`LAND_SPEED_MPS`] and disarms on the ground. Its state estimate is
//! modelled as exact: what is tested here is who acts and when, not the autopilot's estimator.

use omav_messages::fc;
use omav_models::math::{Quat, V3};
use omav_models::Wrench;

/// A frame without `armed` disarms the flight controller within this height (m) of where it
/// first armed.
pub const DISARM_HEIGHT_M: f64 = 0.05;
/// No actuator frame for this long (s) while armed in OFFBOARD: the flight controller holds.
pub const OFFBOARD_TIMEOUT_S: f64 = 0.02;
/// Descent rate in LAND (m/s).
pub const LAND_SPEED_MPS: f64 = 0.3;
/// Position loop: natural frequency (rad/s), critically damped.
const POS_WN: f64 = 4.0;
/// Attitude loop: natural frequency (rad/s), critically damped.
const ATT_WN: f64 = 15.0;

/// The flight controller's mode logic and hold controller; pure.
#[derive(Debug, Clone)]
pub struct FlightController {
    pub mode: u8,
    /// Armed by an offboard frame (the offboard-loss timer only runs once flying).
    armed: bool,
    last_frame_s: f64,
    /// The last hold offset the bridge sent (world frame).
    offset_w: V3,
    target: Option<(V3, Quat)>,
    /// Lowest height LAND descends to (the take-off height): below it, disarm.
    ground_z: Option<f64>,
    /// Mode switches made on its own (offboard loss).
    pub offboard_losses: u32,
}

impl Default for FlightController {
    fn default() -> Self {
        Self { mode: fc::OFFBOARD, armed: false, last_frame_s: 0.0, offset_w: V3::zeros(), target: None, ground_z: None, offboard_losses: 0 }
    }
}

/// What the flight controller wants of the rotors this tick.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum FcOutput {
    /// Apply the bridge's frame.
    Offboard,
    /// Fly this body wrench (about the body origin, body frame).
    Wrench(Wrench),
    /// Rotors stopped.
    Disarmed,
}

impl FlightController {
    /// An actuator frame arrived at time `t_s` with `position` the vehicle's now.
    pub fn on_frame(&mut self, t_s: f64, armed: bool, fc_mode: u8, offset_w: V3, position: V3, q: Quat) {
        self.last_frame_s = t_s;
        self.offset_w = offset_w;
        if armed && self.ground_z.is_none() {
            self.ground_z = Some(position.z);
        }
        // A disarm is taken on the ground only (the operator's abort before takeoff): in the
        // air a frame without `armed` is a companion that lost its state (a restarted bridge),
        // and the flight controller stays armed.
        let on_ground = self.ground_z.is_some_and(|z| position.z <= z + DISARM_HEIGHT_M);
        self.armed = armed || (self.armed && !on_ground);
        match fc_mode {
            fc::HOLD | fc::LAND if self.mode == fc::OFFBOARD => self.engage(fc_mode, position, q),
            fc::LAND if self.mode == fc::HOLD => self.mode = fc::LAND,
            fc::OFFBOARD if armed => {
                self.mode = fc::OFFBOARD;
                self.target = None;
            }
            _ => {}
        }
    }

    /// An explicit failsafe or hand-back command (MAVLink COMMAND_LONG DO_SET_MODE): the same
    /// transitions a frame's mode asks for, without counting as a frame for the
    /// offboard-loss timer.
    pub fn on_command(&mut self, fc_mode: u8, offset_w: V3, position: V3, q: Quat) {
        self.offset_w = offset_w;
        match fc_mode {
            fc::HOLD | fc::LAND if self.mode == fc::OFFBOARD => self.engage(fc_mode, position, q),
            fc::LAND if self.mode == fc::HOLD => self.mode = fc::LAND,
            fc::OFFBOARD if self.armed => {
                self.mode = fc::OFFBOARD;
                self.target = None;
            }
            _ => {}
        }
    }

    fn engage(&mut self, mode: u8, position: V3, q: Quat) {
        self.mode = mode;
        self.target = Some((position + self.offset_w, q));
    }

    /// Whether [`Self::step`] needs the vehicle's state at `t_s`: only when it flies on its own
    /// or is about to (offboard loss). The plant skips computing the state otherwise.
    pub fn active(&self, t_s: f64) -> bool {
        self.mode != fc::OFFBOARD || (self.armed && t_s - self.last_frame_s > OFFBOARD_TIMEOUT_S)
    }

    /// Once per tick at time `t_s`, with the vehicle's true state (origin position, attitude,
    /// origin velocity, body rate), mass, COG and inertia: the mode, and in HOLD or LAND the
    /// wrench to fly.
    #[allow(clippy::too_many_arguments)]
    pub fn step(&mut self, t_s: f64, dt: f64, p: V3, q: Quat, v: V3, w: V3, mass_kg: f64, cog_b: V3, inertia: &omav_models::math::M3) -> FcOutput {
        if self.mode == fc::OFFBOARD {
            if self.armed && t_s - self.last_frame_s > OFFBOARD_TIMEOUT_S {
                self.offboard_losses += 1;
                self.engage(fc::HOLD, p, q);
            } else {
                return FcOutput::Offboard;
            }
        }
        let Some((mut pt, qt)) = self.target else { return FcOutput::Offboard };
        let mut vt = V3::zeros();
        if self.mode == fc::LAND {
            let ground = self.ground_z.unwrap_or(0.0);
            if p.z <= ground + 0.02 {
                return FcOutput::Disarmed;
            }
            pt.z = (pt.z - LAND_SPEED_MPS * dt).max(ground - 0.05);
            vt.z = -LAND_SPEED_MPS;
            self.target = Some((pt, qt));
        }
        let g = V3::new(0.0, 0.0, omav_models::math::GRAVITY_MPS2);
        let a = (pt - p) * POS_WN * POS_WN + (vt - v) * 2.0 * POS_WN;
        let f_b = q.inverse() * ((a + g) * mass_kg);
        let qe = q.inverse() * qt;
        let e = qe.scaled_axis();
        let alpha = e * ATT_WN * ATT_WN - w * 2.0 * ATT_WN;
        // Gravity acts at the COG: its moment about the origin is cancelled too.
        let g_b = q.inverse() * (-g * mass_kg);
        let tau = inertia * alpha + w.cross(&(inertia * w)) - cog_b.cross(&g_b);
        FcOutput::Wrench(Wrench::new(f_b.x, f_b.y, f_b.z, tau.x, tau.y, tau.z))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn offboard_loss_engages_hold_at_the_last_offset_and_a_frame_hands_back() {
        let mut f = FlightController::default();
        let p = V3::new(0.0, 0.0, 1.2);
        let q = Quat::identity();
        let off = V3::new(0.0, 0.0, 0.05);
        f.on_frame(1.0, true, fc::OFFBOARD, off, p, q);
        let i = omav_models::math::M3::identity();
        assert_eq!(f.step(1.01, 0.001, p, q, V3::zeros(), V3::zeros(), 5.0, V3::zeros(), &i), FcOutput::Offboard);
        let FcOutput::Wrench(w) = f.step(1.03, 0.001, p, q, V3::zeros(), V3::zeros(), 5.0, V3::zeros(), &i) else { panic!("offboard loss must hold") };
        assert_eq!(f.mode, fc::HOLD);
        assert_eq!(f.offboard_losses, 1);
        // It climbs towards the offset (5 cm up) against gravity: more than the weight.
        assert!(w[2] > 5.0 * 9.81, "{w:?}");
        f.on_frame(1.04, true, fc::OFFBOARD, V3::zeros(), p, q);
        assert_eq!(f.mode, fc::OFFBOARD);
    }

    #[test]
    fn land_descends_and_disarms_on_the_ground() {
        let mut f = FlightController::default();
        let q = Quat::identity();
        f.on_frame(0.0, true, fc::OFFBOARD, V3::zeros(), V3::new(0.0, 0.0, 0.3), q);
        f.on_frame(5.0, true, fc::LAND, V3::zeros(), V3::new(0.0, 0.0, 1.3), q);
        assert_eq!(f.mode, fc::LAND);
        let i = omav_models::math::M3::identity();
        let FcOutput::Wrench(w) = f.step(5.001, 0.001, V3::new(0.0, 0.0, 1.3), q, V3::zeros(), V3::zeros(), 5.0, V3::zeros(), &i) else { panic!() };
        // Descending: less than the weight.
        assert!(w[2] < 5.0 * 9.81, "{w:?}");
        assert_eq!(f.step(9.0, 0.001, V3::new(0.0, 0.0, 0.31), q, V3::zeros(), V3::zeros(), 5.0, V3::zeros(), &i), FcOutput::Disarmed);
    }
}
