//! The hybrid force-motion controller of paper §3 (eq. 24–37).
//!
//! Sign convention (docs/conventions.md): estimates and truth carry f_i as the force ON the
//! vehicle; the force reference is the force the tool exerts ON the surface, given in the
//! workpiece frame (`force_ref_p_n`, normally (0, 0, −F): into the surface, whose normal z_P
//! points out). The force controller works in "push" terms, p = −f_i, which is the paper's
//! f_i of eq. 25–26. A static push test (tests/control.rs) pins the sign.
//!
//! - eq. 30: p_ref,B = R_WBᵀ R_WP f_ref,P.
//! - eq. 31–33: ζ = the body axis with the largest |⟨p_ref, λ⟩|; χ = the leading axis (body
//!   origin → tool tip). ζ = χ: force along χ (σ_p = 1); otherwise the force acts only through
//!   the torques about the two axes normal to χ (σ_r = 1), the motion controller holding
//!   position and yaw.
//! - eq. 27–29: Σ_p, Σ_r in the frame E whose z axis is χ; S_F = blkdiag(R_BE Σ_p R_BEᵀ, S_r)
//!   (the similarity transform: the paper's "R_BE [Σ]" read as a change of frame), S_M = I − S_F.
//!   S_r selects, within Σ_r's plane normal to χ, only the axis a = χ × p̂ about which r_E × p
//!   acts; the other axis stays with the motion controller.
//! - eq. 24–26: w_F = J_iᵀ (p_ref + k_p e + k_i ∫e), e = p_ref − p̂, J_iᵀ = [I; [r_E]×], the
//!   integral clamped (anti-windup) and the reference rate-limited.
//! - eq. 34–36: in contact, the push measured off the controlled axis is removed from the
//!   reference and the remainder projected on ζ with 1/cos θ, θ ≤ 45°.
//! - eq. 37: w_act = S_M (w_M − w_g) + w_g + S_F w_F − ŵ_d, with w_g the motion controller's
//!   gravity compensation, kept whatever the selection (else a vertical force axis would drop
//!   the vehicle), and ŵ_d = [R_WBᵀ f̂_d; τ̂_d] when disturbance rejection is on.
//! - Contact: detected from |p̂| with hysteresis (on above `contact_on_n` for `contact_on_s`,
//!   off below `contact_off_n` for `contact_off_s`; both scaled down for small references), or
//!   at once on an impact (one step above `contact_impact_n`: a stiff surface's touch is over
//!   before the debounce has run, docs/control.md "Stiff surfaces"). A
//!   loss under a commanded force is first held as a bounce (`reacquire_s`, `reacquire_m`:
//!   the loop keeps its axis, its integral frozen); then the force loop is released (its
//!   integrator reset) and motion control takes every axis again.
//! - Approach (our extension): while a force is commanded and there is no contact, the motion
//!   reference along the push is capped to `approach_speed_mps`, a guarded approach; a push
//!   made through the attitude (§3.1.3: inside the safety region, which the task check keeps
//!   it to) is approached by a guarded turn about χ × p from a reference that is the
//!   contact's geometry, also at a corner toward the next surface (`HybridController::guarded_turn`).
//! - The force guard (our extension): a touch on the way to a planned push (before the plan
//!   reached the surface) stops the reference short of it, and the push then flies the plan
//!   shifted back by as much (`early_standoff_m`, `HybridController::force_guard`); a surface
//!   deeper than planned is crept up to (`approach_overrun_m`).
//! - The force loop's gains are a design for the rotors' lag and the contact's resonance
//!   (docs/control.md "The force loop", `crate::design`): the feed-forward and the EKF's
//!   disturbance estimate make the force; eq. 25's k_p is 0 and k_i small.

use crate::motion::{MotionController, MotionReference, NominalModel, RigidState};
use omav_models::math::{skew, Quat, M3, V3};
use omav_models::params::{positive, within, Check, KeyError};
use omav_models::Wrench;
use serde::Deserialize;

/// `[force]` in controller.toml.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ForceGains {
    /// PI gains of eq. 25 (k_p dimensionless, k_i in 1/s).
    pub k_p: f64,
    pub k_i: f64,
    /// Anti-windup: the integral's contribution is clamped to ±this (N).
    pub i_max_n: f64,
    /// The force reference moves at most this fast (N/s).
    pub ref_rate_n_per_s: f64,
    pub contact_on_n: f64,
    pub contact_on_s: f64,
    /// An impact: one step with the push above this (N) declares the contact at once. On a
    /// stiff surface the touch lasts π √(m/k) (22 ms at 100 kN/m for 5 kg), less than
    /// `contact_on_s` plus the rotors' lag: a contact declared after the debounce pushes only
    /// once the tool has bounced off. Above the push's noise in free air; 0: off.
    pub contact_impact_n: f64,
    pub contact_off_n: f64,
    pub contact_off_s: f64,
    /// A contact lost while the force is still commanded is first taken for a bounce: the
    /// force loop keeps its axis (the push feed-forward and the integral as it was) for up to
    /// this long (s), so the tool comes back at p/m instead of the position loop driving it
    /// back at the reference behind the surface (a 4 Hz bounce at 0.5 N on a wall). 0: off.
    pub reacquire_s: f64,
    /// ... and only while the body has moved less than this (m) along ζ since the loss: a
    /// surface that has ended (an edge) is left to the motion loop at once.
    pub reacquire_m: f64,
    /// A guarded approach: while a force is commanded and the tool is not (or no longer) on
    /// the surface, the reference moves toward it at most this fast (m/s), whatever the plan
    /// says (it lies behind the surface, and the position loop would drive the tool into it at
    /// centimetres per second: at 3 kN/m and 5 kg, 1.3 N of impact per cm/s, and a bounce where
    /// a 0.5 N push is to be held), and leads the body by at most the error that balances the
    /// loop's damping at this speed: the two together drive the body at up to twice it (the
    /// L-slide's tool meets the table at 14–17 mm/s with 10 mm/s here; docs/control.md, "The
    /// approach speed again", has the sweep, and the same sweep with the body capped at this
    /// speed, the reference's velocity given up to the error). 0: off.
    pub approach_speed_mps: f64,
    /// The way back to a surface the tool was on when a failsafe released it (the hold backs
    /// off 5 cm; [`HybridController::remember_surface`]): this fast (m/s) while the tip is
    /// farther than `reapproach_slow_m` from where it touched, then `approach_speed_mps`.
    /// At 1 cm/s all the way, a resumed push took 5 s to come back. 0: off.
    pub reapproach_speed_mps: f64,
    pub reapproach_slow_m: f64,
    /// A surface deeper than planned: once the planned approach has ended (the reference
    /// still along the push) with the tool at its reference and no contact for
    /// [`CREEP_DWELL_S`], a push along the tool's axis creeps on at `approach_speed_mps`,
    /// at most this far (m) past the plan
    /// (the workpiece tolerance a task is planned for: a world's body, or what motion capture
    /// locates, may stand that far from the task's frame). 0: off.
    pub approach_overrun_m: f64,
    /// A surface met before the plan reached it (the force guard): a contact while no force
    /// is commanded and the task is in free flight (not leaving a surface) stops the reference
    /// this far (m) short of where the body was when the tool touched, along the push felt;
    /// when the force on that surface is then commanded, the rest of the plan on it is
    /// shifted back by as much ([`HybridController::early_shift_m`]). Without it, a wall 4 cm
    /// nearer than planned is hit at the plan's speed and then pressed by the position loop's
    /// error. 0: off.
    pub early_standoff_m: f64,
    /// Feed the disturbance estimate back (eq. 37).
    pub reject_disturbance: bool,
    /// Reference adaptation (eq. 34–36).
    pub adapt_reference: bool,
    /// Safety: when the attitude strays this far from its reference (deg) while the force loop
    /// owns a torque axis, the loop is released as on a contact loss.
    pub max_attitude_error_deg: f64,
    /// Velocity damping on the force-controlled axis (1/s, times the mass): −d m v_n, v_n the
    /// tool tip's velocity into the surface. Our extension, off by design (docs/control.md
    /// "The force loop"): the estimate's velocity carries ≈ 15 mm/s of noise, which this term
    /// feeds to the rotors (8 /s doubled the force ripple of a slide).
    pub damping_per_s: f64,
    /// The same for a force made through torque (σ_r): −d J ω about the selected axis (1/s).
    pub rate_damping_per_s: f64,
    /// When the force is made through torque (σ_r), also push the body toward the surface with
    /// the reference push p_ref (our extension). Otherwise the surface's reaction is left to the
    /// position loop, which gives way by p / (k_r m) (≈ 4 cm at 3 N) and then holds that offset.
    pub interaction_feedforward: bool,
}

impl Default for ForceGains {
    fn default() -> Self {
        Self {
            k_p: 0.0,
            k_i: 0.5,
            i_max_n: 5.0,
            ref_rate_n_per_s: 20.0,
            contact_on_n: 1.0,
            contact_on_s: 0.02,
            contact_impact_n: 2.5,
            contact_off_n: 0.3,
            contact_off_s: 0.05,
            reacquire_s: 1.0,
            reacquire_m: 0.01,
            approach_speed_mps: 0.01,
            reapproach_speed_mps: 0.05,
            reapproach_slow_m: 0.015,
            approach_overrun_m: 0.05,
            early_standoff_m: 0.005,
            reject_disturbance: true,
            adapt_reference: true,
            max_attitude_error_deg: 15.0,
            damping_per_s: 0.0,
            rate_damping_per_s: 10.0,
            interaction_feedforward: true,
        }
    }
}

impl Check for ForceGains {
    fn check(&self) -> Result<(), KeyError> {
        within("k_p", self.k_p, 0.0, 10.0)?;
        within("k_i", self.k_i, 0.0, 100.0)?;
        within("i_max_n", self.i_max_n, 0.0, 50.0)?;
        positive("ref_rate_n_per_s", self.ref_rate_n_per_s)?;
        positive("contact_on_n", self.contact_on_n)?;
        within("contact_off_n", self.contact_off_n, 0.0, self.contact_on_n)?;
        within("contact_on_s", self.contact_on_s, 0.0, 1.0)?;
        if self.contact_impact_n != 0.0 {
            within("contact_impact_n", self.contact_impact_n, self.contact_on_n, 100.0)?;
        }
        within("contact_off_s", self.contact_off_s, 0.0, 1.0)?;
        within("reacquire_s", self.reacquire_s, 0.0, 5.0)?;
        within("reacquire_m", self.reacquire_m, 0.0, 0.1)?;
        within("approach_speed_mps", self.approach_speed_mps, 0.0, 1.0)?;
        within("reapproach_speed_mps", self.reapproach_speed_mps, 0.0, 0.2)?;
        within("reapproach_slow_m", self.reapproach_slow_m, 0.005, 0.1)?;
        within("approach_overrun_m", self.approach_overrun_m, 0.0, 0.2)?;
        within("early_standoff_m", self.early_standoff_m, 0.0, 0.05)?;
        within("max_attitude_error_deg", self.max_attitude_error_deg, 1.0, 90.0)?;
        within("damping_per_s", self.damping_per_s, 0.0, 100.0)?;
        within("rate_damping_per_s", self.rate_damping_per_s, 0.0, 100.0)?;
        Ok(())
    }
}

/// What the hybrid controller needs beyond the motion reference.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ForceReference {
    /// Workpiece orientation q_WP.
    pub q_wp: Quat,
    /// Force on the surface, workpiece frame (zero: pure motion control).
    pub force_p: V3,
    /// The task is on its way to a push (`reference/setpoint.phase` = Approach: the segment
    /// that ends where a push begins, no force yet): a touch now came before the plan, and
    /// the force guard takes it ([`ForceGains::early_standoff_m`]). Otherwise a touch in free flight is the task's
    /// own (a test bench pressing a wall under motion control).
    pub approach: bool,
}

/// Where the tool was on a surface when a failsafe released it: the tip's position and the
/// push's direction (into the surface), world frame.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct KnownSurface {
    pub tip_w: V3,
    pub push_w: V3,
}

/// The estimates the controller uses.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct WrenchEstimate {
    /// Interaction force on the vehicle, body.
    pub f_i_b: V3,
    pub f_d_w: V3,
    pub tau_d_b: V3,
}

/// Interaction axis choice of eq. 31–33.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Axis {
    X = 0,
    Y = 1,
    Z = 2,
}

/// The task phase the controller is in (`reference/setpoint.phase`, `control/wrench.phase`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
#[repr(u8)]
pub enum Phase {
    /// No force commanded and none measured: motion control on every axis.
    #[default]
    Free = 0,
    /// A force is commanded, contact not yet detected: the motion loop brings the tool in.
    /// As the task's plan (`reference/setpoint.phase`): the segment that ends where a push
    /// begins, no force yet (a touch now is early: the force guard).
    Approach = 1,
    /// In contact and the reference at rest: the force loop holds the push.
    Contact = 2,
    /// In contact while the reference moves along the surface.
    Slide = 3,
    /// The force reference has ended after a contact: the push ramps down and the tool leaves
    /// the surface under motion control; Free once the measured push is gone.
    Retract = 4,
}

/// Reference speed above which a contact counts as sliding (m/s).
pub const SLIDE_SPEED_MPS: f64 = 0.01;

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct HybridOutput {
    pub w_act: Wrench,
    pub w_m: Wrench,
    pub w_f: Wrench,
    /// ζ, or None when no force is commanded or contact is not established.
    pub zeta: Option<Axis>,
    pub sigma_p: bool,
    pub sigma_r: bool,
    /// The (adapted) push reference, body frame.
    pub push_ref_b: V3,
    pub in_contact: bool,
    /// The contact was lost and the loop holds its axis through what may be a bounce.
    pub holding: bool,
    pub phase: Phase,
}

#[derive(Debug, Clone)]
pub struct HybridController {
    pub motion: MotionController,
    pub gains: ForceGains,
    integ: V3,
    push_ref: V3,
    contact: bool,
    above_s: f64,
    below_s: f64,
    phase: Phase,
    /// ζ of the previous step while the loop was active.
    zeta_prev: Option<Axis>,
    /// Since a contact was lost under a commanded force: for how long (s) and where the
    /// body was (world). The loop holds its axis through the bounce ([`ForceGains::reacquire_s`]).
    bounce: Option<(f64, V3)>,
    /// The guarded approach's allowed position error along the push (m): it grows while the
    /// body moves toward the surface slower than the approach speed (a blocked tool), so that
    /// the motion loop's push reaches the contact threshold ([`APPROACH_PUSH_FACTOR`]).
    approach_e_m: f64,
    /// A released contact's surface, for the way back ([`Self::remember_surface`]), and how
    /// long it has been known (s).
    known: Option<(KnownSurface, f64)>,
    /// How far the reference has crept on past the plan (m), looking for a surface deeper
    /// than planned ([`ForceGains::approach_overrun_m`]), and the push's direction (world)
    /// when the force on this surface began; kept while a force is commanded on that surface
    /// (a bounce must not fall back to the plan), dropped when none is or the push turns
    /// to another surface.
    overrun_m: f64,
    overrun_dir_w: V3,
    /// The rotational approach's allowed lead of the reference attitude over the body's about
    /// a (rad), as `approach_e_m` is the translation's.
    approach_rot: f64,
    /// In contact or holding through a bounce: the creep waits.
    touched: bool,
    /// How long the plan has been at rest with the tool at it and nothing touched (s).
    still_s: f64,
    /// A surface met before the plan reached it ([`ForceGains::early_standoff_m`]).
    early: Option<EarlyTouch>,
    /// How many times the force guard has stopped the reference on a touch in free flight.
    early_touches: u32,
    /// Surfaces the creep did not find within its bound, and whether this one was counted.
    surfaces_not_found: u32,
    not_found: bool,
}

/// A surface the tool met in free flight, before the plan's approach reached it: the force
/// guard's stop and the plan's shift back.
#[derive(Debug, Clone, Copy, PartialEq)]
struct EarlyTouch {
    /// The push felt on the surface when it was met (world, unit).
    dir_w: V3,
    /// With no force commanded the reference goes no farther along `dir_w` than this (m):
    /// the body's position along it at the touch, less the standoff.
    limit_m: f64,
    /// How far the plan is shifted back along `dir_w` (m): the stop's depth in free flight,
    /// kept as it was once the force on that surface is commanded.
    shift_m: f64,
    /// The force on that surface has been commanded (the shift is kept from then on).
    pushed: bool,
    /// The contact was declared at the last step (a touch is its rising edge).
    touching: bool,
    /// For how long nothing has been felt at the stop (s).
    quiet_s: f64,
}

/// With nothing felt at a stop for this long (s), the stop itself creeps on toward the plan
/// at the approach speed: a touch that was not a surface (an estimate's transient) costs a
/// delay, never the task, and a real surface is met again at the guarded speed.
pub const EARLY_QUIET_S: f64 = 1.0;

/// After a push on a surface met early, the plan's shift fades out over twice the shift and
/// this much (m) of the shifted reference's way back behind the stop.
pub const EARLY_FADE_M: f64 = 0.01;

/// The creep begins once the plan has been at rest this long with the tool at it and nothing
/// touched (s): not in the instants before a contact that is being made is declared
/// (`contact_on_s`), nor at the slow start of an approach segment (a rest-to-rest min-snap
/// segment of 2 cm over 3 s moves under 1 mm/s for its first 0.37 s).
pub const CREEP_DWELL_S: f64 = 0.5;

/// The push turned this far from the creep's direction (rad, 10°) is on another surface.
pub const OVERRUN_TURN_RAD: f64 = 0.17;

/// The planned approach has ended when the reference moves along the push slower than this
/// (m/s): the task's approach segments move at centimetres per second.
pub const PLAN_STILL_MPS: f64 = 1e-3;

/// How long a released contact's surface guides the way back (s): 5 cm at the re-approach's
/// speed and the last centimetres at the guarded one take ≈ 2.5 s; past this the surface is
/// an old one (the task moved on).
pub const KNOWN_SURFACE_S: f64 = 5.0;

/// A guarded approach blocked by a surface pushes at most this many times
/// [`ForceGains::contact_on_n`] (through the motion loop's position error): enough for the
/// contact to be declared on a slow touch that brings no impact with it (a tilted surface, a
/// soft one), and no more while it is not.
pub const APPROACH_PUSH_FACTOR: f64 = 2.0;

/// The body axis of a vector's largest component: eq. 31's choice of ζ (and the task check's
/// test of whether a push is along the tool, omav-flight).
pub fn dominant_axis(v: &V3) -> Axis {
    let a = v.map(f64::abs);
    if a.x >= a.y && a.x >= a.z {
        Axis::X
    } else if a.y >= a.z {
        Axis::Y
    } else {
        Axis::Z
    }
}

fn unit(axis: Axis) -> V3 {
    match axis {
        Axis::X => V3::x(),
        Axis::Y => V3::y(),
        Axis::Z => V3::z(),
    }
}

/// A rotation R_BE whose third column is `chi`.
fn frame_with_z(chi: &V3) -> M3 {
    let z = chi.normalize();
    let helper = if z.x.abs() < 0.9 { V3::x() } else { V3::y() };
    let x = helper.cross(&z).normalize();
    let y = z.cross(&x);
    M3::from_columns(&[x, y, z])
}

/// The reference adaptation of eq. 34–36: the push to make along ζ (unit `zeta`, body) so
/// that the push along the reference's own direction is `p_ref`'s magnitude, whatever the
/// contact makes off ζ. The push measured off ζ (eq. 34: ζ̄ ∘ p̂, what the loop does not
/// control: friction, the surface's reaction to a tilted push) is taken from the reference
/// (eq. 35), and what remains along the reference's direction n̂ is what ζ must make, seen
/// through the angle θ between ζ and n̂ (eq. 36, θ at most π/4 by eq. 31's choice of ζ):
/// |f_ζ| = n̂ · (p_ref − p̂_ζ̄) / cos θ. On a frictionless surface tilted by θ the loop then
/// settles with the normal push equal to |p_ref| (the measured part along ζ is N cos θ and the
/// part off it N sin θ, so N cos θ = (|p_ref| − N sin² θ) / cos θ gives N = |p_ref|); on one
/// whose friction holds the tool (the push all along ζ), with f_ζ = |p_ref| / cos θ and so
/// again N = |p_ref|, where tracking p_ref's own ζ component alone gives |p_ref| cos² θ.
pub fn adapt_reference(p_ref: &V3, push_hat: &V3, zeta: &V3) -> V3 {
    let Some(n) = p_ref.try_normalize(1e-9) else { return V3::zeros() };
    let off = push_hat - zeta * push_hat.dot(zeta); // eq. 34
    let p_new = p_ref - off; // eq. 35
    let c = n.dot(zeta);
    let cos_t = c.abs().max(core::f64::consts::FRAC_1_SQRT_2);
    zeta * (c.signum() * p_new.dot(&n) / cos_t) // eq. 36
}

/// The motion reference of a guarded approach along the push direction `n_w` (unit, world):
/// the reference velocity along it capped at `speed`, and the position error along it capped
/// at `e_max` (from `speed` × `k_v / k_r`, where the position loop's pull balances its
/// damping at `speed`, up while the tool is blocked). Across the push direction the reference
/// is left as it is.
fn guarded_approach(r: &MotionReference, x: &RigidState, n_w: &V3, speed: f64, e_max: f64) -> MotionReference {
    let mut g = *r;
    let e_n = (r.position_w - x.position_w).dot(n_w);
    if e_n > e_max {
        g.position_w -= n_w * (e_n - e_max);
    }
    let v_n = r.velocity_w.dot(n_w);
    if v_n > speed {
        g.velocity_w -= n_w * (v_n - speed);
    }
    let a_n = r.accel_w.dot(n_w);
    if a_n > 0.0 && (e_n > e_max || v_n > speed) {
        g.accel_w -= n_w * a_n;
    }
    g
}

impl HybridController {
    pub fn new(motion: MotionController, gains: ForceGains) -> Self {
        Self {
            motion,
            gains,
            integ: V3::zeros(),
            push_ref: V3::zeros(),
            contact: false,
            above_s: 0.0,
            below_s: 0.0,
            phase: Phase::Free,
            zeta_prev: None,
            bounce: None,
            approach_e_m: 0.0,
            known: None,
            overrun_m: 0.0,
            overrun_dir_w: V3::zeros(),
            approach_rot: 0.0,
            touched: false,
            still_s: 0.0,
            early: None,
            early_touches: 0,
            surfaces_not_found: 0,
            not_found: false,
        }
    }

    /// How many times the force guard has stopped the reference on a touch in free flight
    /// (a surface nearer than planned, [`ForceGains::early_standoff_m`]).
    pub fn early_touches(&self) -> u32 {
        self.early_touches
    }

    /// Pushes whose surface the creep did not find within `approach_overrun_m` (a surface
    /// later than the bound, or none: the task then pushes air at the bound).
    pub fn surfaces_not_found(&self) -> u32 {
        self.surfaces_not_found
    }

    /// How far the plan is held back along the push from a surface met before the plan
    /// reached it (m; 0 when none was).
    pub fn early_shift_m(&self) -> f64 {
        self.early.map_or(0.0, |e| e.shift_m)
    }

    /// The force guard ([`ForceGains::early_standoff_m`]): a contact in free flight on the way
    /// to a planned push (no force commanded yet, not leaving a surface) is a surface nearer
    /// than the plan. The
    /// reference then goes no farther along the push felt than the standoff short of where the
    /// body was at the touch (set again on a new touch only); a force then commanded on that
    /// surface (the push within [`OVERRUN_TURN_RAD`] of it) flies the rest of the plan shifted
    /// back by the stop's depth, so its approach starts where it was planned to, short of the
    /// surface found, and the guarded approach brings the tool in; after that push the plan
    /// stays shifted, the shift fading out as the plan goes back behind the stop. A
    /// push on another surface keeps the stop as it is (no step). The plan behind the stop,
    /// nothing touching, ends it. `push_w`: the commanded push's direction
    /// (world, zero when none). Returns the reference to fly when the guard acts.
    fn force_guard(&mut self, dt: f64, x: &RigidState, r: &MotionReference, push_hat_b: &V3, (commanded, wanted, approach): (bool, bool, bool), push_w: &V3) -> Option<MotionReference> {
        let standoff = self.gains.early_standoff_m;
        if standoff <= 0.0 {
            self.early = None;
            return None;
        }
        let free = approach && !commanded && !wanted && self.phase == Phase::Free;
        if free && self.contact && self.early.is_none() {
            let d = (x.q_wb * push_hat_b).try_normalize(1e-9)?;
            self.early = Some(EarlyTouch { dir_w: d, limit_m: x.position_w.dot(&d) - standoff, shift_m: 0.0, pushed: false, quiet_s: 0.0, touching: true });
            self.early_touches += 1;
        }
        let contact = self.contact;
        let e = self.early.as_mut()?;
        let d = e.dir_w;
        let plan_n = r.position_w.dot(&d);
        let mut g = *r;
        // A new touch of the surface (not the one the stop was set on, which the body leaves
        // as it backs off to the stop) sets the stop again.
        let touched = contact && !e.touching;
        e.touching = contact;
        if commanded && push_w.angle(&d) <= OVERRUN_TURN_RAD {
            // The push on that surface: the plan shifted back by the stop's depth.
            e.pushed = true;
            g.position_w -= d * e.shift_m;
            return Some(g);
        }
        if e.pushed {
            // After the push on it: the rest of the plan shifted back as the push was, the
            // shift fading out linearly as the shifted reference goes back behind the stop,
            // over twice the shift and a centimetre (so the reference still moves the plan's
            // way, at half its speed at least), and the guard ended where it has faded.
            let fade = 2.0 * e.shift_m + EARLY_FADE_M;
            let behind = e.limit_m - (plan_n - e.shift_m);
            let s = e.shift_m * (1.0 - (behind / fade).clamp(0.0, 1.0));
            if s <= 0.0 && !contact {
                self.early = None;
                return None;
            }
            g.position_w -= d * s;
            if behind > 0.0 && behind < fade {
                let k = e.shift_m / fade;
                g.velocity_w -= d * (g.velocity_w.dot(&d) * k);
                g.accel_w -= d * (g.accel_w.dot(&d) * k);
            }
            return Some(g);
        }
        // Before the push (or a push on another surface): the stop. It creeps on after a
        // quiet second only while the task is still on its way to the push.
        let mut creep = 0.0;
        if contact {
            e.quiet_s = 0.0;
            if touched {
                e.limit_m = e.limit_m.min(x.position_w.dot(&d) - standoff);
            }
        } else {
            e.quiet_s += dt;
            if approach && e.quiet_s >= EARLY_QUIET_S {
                creep = self.gains.approach_speed_mps;
                e.limit_m += creep * dt;
            }
        }
        let depth = plan_n - e.limit_m;
        if depth <= 0.0 && !contact {
            // The plan has come back off the stop: the surface is behind it.
            self.early = None;
            return None;
        }
        e.shift_m = depth.max(0.0);
        if depth > 0.0 {
            // The reference stands at the stop (or creeps on with it): nothing along the push
            // of the plan's motion into the surface.
            g.position_w -= d * depth;
            g.velocity_w += d * (creep - g.velocity_w.dot(&d));
            g.accel_w -= d * g.accel_w.dot(&d);
        }
        Some(g)
    }

    /// The surface the tool was on when a failsafe released it: the next approach comes back
    /// at `reapproach_speed_mps` until near it. Forgotten at the next contact, after
    /// [`KNOWN_SURFACE_S`], or by [`Self::forget_surface`].
    pub fn remember_surface(&mut self, s: KnownSurface) {
        self.known = Some((s, 0.0));
    }

    pub fn forget_surface(&mut self) {
        self.known = None;
    }

    /// A released contact's surface guides the next approach.
    pub fn knows_surface(&self) -> bool {
        self.known.is_some()
    }

    /// How far the approach has crept on past the plan, looking for a surface deeper than
    /// planned (m).
    pub fn overrun_m(&self) -> f64 {
        self.overrun_m
    }

    /// In contact, as the loop sees it (the hysteresis of `contact_on_n`/`contact_off_n`).
    pub fn in_contact(&self) -> bool {
        self.contact
    }

    /// Forgets what was integrated (both loops) and ramps the force reference up from zero
    /// again: after a time in which its commands were not flown (the flight controller held),
    /// what the integrators gathered is not the vehicle's.
    pub fn reset_integrators(&mut self) {
        self.motion.reset();
        self.integ = V3::zeros();
        self.push_ref = V3::zeros();
    }

    /// Contact detection with hysteresis on the measured push |p̂|. The thresholds scale
    /// down with a small reference (at most 80 % and 30 % of it), so a 0.5 N push can be held.
    fn detect(&mut self, push: f64, along: f64, reference: f64, dt: f64) {
        let g = &self.gains;
        // The on-threshold never drops below contact_off_n: while the reference ramps up from
        // zero, a scaled threshold would fall under the FT noise and declare a contact in free
        // air, handing the force axis to a loop with nothing to push on.
        let (on, off) = if reference > 1e-6 { ((0.8 * reference).clamp(g.contact_off_n, g.contact_on_n), g.contact_off_n.min(0.3 * reference)) } else { (g.contact_on_n, g.contact_off_n) };
        if push > on {
            self.above_s += dt;
        } else {
            self.above_s = 0.0;
        }
        if push < off {
            self.below_s += dt;
        } else {
            self.below_s = 0.0;
        }
        // An impact is the surface pushing back along the push (`along`: p̂ on the reference's
        // direction), not any spike of the estimate: after a stall of the machine the
        // estimate's |f̂_i| in free air reached 1.6 N on the rig.
        let impact = g.contact_impact_n > 0.0 && along > g.contact_impact_n;
        if !self.contact && (self.above_s >= g.contact_on_s || impact) {
            self.contact = true;
        }
        if self.contact && self.below_s >= g.contact_off_s {
            self.contact = false;
            // The loop is released at once, or after the bounce hold (`hold_bounce`).
            self.bounce = Some((0.0, V3::zeros()));
        }
        if self.contact {
            self.bounce = None;
        }
    }

    /// Through a bounce the loop keeps its axis; it lets go (its integral reset) when the hold
    /// is off, has lasted `reacquire_s`, or the body has moved `reacquire_m` along ζ (world
    /// `zeta_w`) since the loss. True while holding.
    fn hold_bounce(&mut self, dt: f64, position_w: &V3, zeta_w: Option<V3>, commanded: bool) -> bool {
        let g = &self.gains;
        let Some((held_s, from)) = self.bounce.as_mut() else { return false };
        if *held_s == 0.0 {
            *from = *position_w;
        }
        *held_s += dt;
        let moved = zeta_w.map_or(f64::INFINITY, |z| (position_w - *from).dot(&z).abs());
        if !commanded || g.reacquire_s <= 0.0 || *held_s > g.reacquire_s || moved > g.reacquire_m {
            self.bounce = None;
            self.integ = V3::zeros(); // release the force loop on contact loss
            return false;
        }
        true
    }

    /// The guarded turn of an approach made through the attitude: about a = χ × `push_b`
    /// (body), the reference `g` leads the body by the approach's allowed lead (growing while
    /// the tip is blocked, building at the reference's rate once a touch is `felt`), whatever
    /// the plan, at most `approach_overrun_m` of the tip's travel past it.
    #[allow(clippy::too_many_arguments)]
    fn guarded_turn(&mut self, g: &mut MotionReference, x: &RigidState, push_b: &V3, tip_b: &V3, m: &NominalModel, v: f64, felt: bool, dt: f64) {
        let chi = tip_b.normalize();
        let Some(a_b) = chi.cross(push_b).try_normalize(1e-9) else { return };
        let k = &self.motion.gains;
        let reach = tip_b.norm().max(1e-3);
        let i_a = (m.inertia * a_b).dot(&a_b).max(1e-6);
        // The turn's tip meets the surface with the inertia about a, I_a / |r_E|² (0.3 kg
        // for the stick arm), not the vehicle's mass: at the same impact as the
        // translation's, √(k m_eff) v_tip = √(k m) v, the tip may come v √(m / m_eff) fast
        // (3.7 cm/s), which keeps up with a task's turns.
        let w_a = v * (m.mass_kg / i_a).sqrt();
        let e_min = w_a * k.k_omega / k.k_att.max(1e-9);
        let e_cap = (APPROACH_PUSH_FACTOR * self.gains.contact_on_n * reach / (i_a * k.k_att.max(1e-9))).max(e_min);
        let w_n = x.omega_b.dot(&a_b).max(0.0);
        // Felt only while the turn is not already closing in at its rate (as the translation's).
        let felt = felt && w_n < w_a;
        let build = if felt { self.gains.ref_rate_n_per_s * reach / (i_a * k.k_att.max(1e-9)) } else { 0.0 };
        self.approach_rot = (self.approach_rot.max(e_min) + (w_a - w_n + build) * dt).clamp(e_min, e_cap);
        // The plan's lead over the body about a (body frame, positive toward the surface:
        // the tip moves along ω × r_E = |r_E| (p̂ − χ (χ · p̂))).
        let lead = (x.q_wb.inverse() * g.q_wr).scaled_axis();
        let lead_a = lead.dot(&a_b);
        let a_r = g.q_wr.inverse() * (x.q_wb * a_b);
        // The reference leads the body by the approach's allowed lead, whatever the plan:
        // the plan's attitude is the contact's geometry (the task check refuses one that
        // overshoots it), so the turn goes on toward the surface at the turn's rate until
        // the contact is declared, and at most `approach_overrun_m` of the tip's travel
        // past the plan (a surface farther than its nominal frame; the translation's creep
        // goes as far).
        let most = self.gains.approach_overrun_m / reach;
        let want = self.approach_rot.min(lead_a + most);
        // Its rate about a is then left out: the lead alone turns the body, and the rate
        // damping balances it at the turn's rate (e_min = w_a k_ω / k_att; a rate reference
        // on top would drive it at twice that).
        let w_ra = g.omega_r.dot(&a_r);
        if want != lead_a {
            g.q_wr = x.q_wb * Quat::from_scaled_axis(lead + a_b * (want - lead_a));
            g.omega_r -= a_r * w_ra;
        } else if w_ra > w_a {
            g.omega_r -= a_r * (w_ra - w_a);
        }
    }

    /// One control step. `tip_b` is the tool tip r_E (body), from the arm's configuration.
    #[allow(clippy::too_many_arguments)]
    pub fn step(&mut self, dt: f64, x: &RigidState, r: &MotionReference, fr: &ForceReference, est: &WrenchEstimate, m: &NominalModel, tip_b: &V3, integrate_motion: bool) -> HybridOutput {
        let push_hat = -est.f_i_b;
        let rt = x.q_wb.inverse();
        // eq. 30, rate-limited
        let target = rt * (fr.q_wp * fr.force_p);
        let step = (target - self.push_ref).cap_magnitude(self.gains.ref_rate_n_per_s * dt);
        self.push_ref += step;
        let along = target.try_normalize(1e-9).map_or(0.0, |d| push_hat.dot(&d));
        self.detect(push_hat.norm(), along, target.norm(), dt);
        let commanded = self.push_ref.norm() > 1e-6;
        if self.contact && x.q_wb.angle_to(&r.q_wr) > self.gains.max_attitude_error_deg.to_radians() {
            // The vehicle is tipping away from its reference: give every axis back to motion
            // control, as on a contact loss.
            self.contact = false;
            self.above_s = 0.0;
            self.integ = V3::zeros();
            self.bounce = None;
        }
        let zeta_w = self.zeta_prev.map(|z| x.q_wb * unit(z));
        let holding = !self.contact && self.hold_bounce(dt, &x.position_w, zeta_w, commanded);
        let active = commanded && (self.contact || holding);
        self.known = self.known.map(|(k, age)| (k, age + dt)).filter(|&(_, age)| !self.contact && age <= KNOWN_SURFACE_S);

        let chi = tip_b.normalize();
        let chi_axis = dominant_axis(&chi);
        let mut s_f = (M3::zeros(), M3::zeros());
        let mut w_f = Wrench::zeros();
        let mut zeta = None;
        let (mut sp, mut sr) = (false, false);
        let mut p_ref = self.push_ref;
        let mut corner_to = None;
        if active {
            let mut z = dominant_axis(&p_ref); // eq. 31
                                               // At a corner the reference turns from one surface's normal to the other's. ζ
                                               // follows it only once the tool is felt on the new surface (|p̂ · ζ_new| above the
                                               // contact threshold); until then it stays on the surface being pressed, else the
                                               // loop lets go of one surface before the tool reaches the other. Our extension.
            if let Some(prev) = self.zeta_prev.filter(|p| *p != z) {
                if push_hat.dot(&unit(z)).abs() < self.gains.contact_on_n.min(0.8 * p_ref.norm()) {
                    // Keep pressing the old surface with the whole push until then, and turn
                    // toward the new one if the push on it is made through the attitude.
                    corner_to = Some(unit(z) * p_ref.dot(&unit(z)).signum());
                    let u = unit(prev);
                    p_ref = u * (push_hat.dot(&u).signum() * p_ref.norm());
                    z = prev;
                }
            }
            self.zeta_prev = Some(z);
            zeta = Some(z);
            sp = z == chi_axis; // eq. 32–33
            sr = !sp;
            if self.gains.adapt_reference {
                p_ref = adapt_reference(&p_ref, &push_hat, &unit(z));
            }
            let e = p_ref - push_hat; // eq. 26
                                      // The integral acts along ζ only: off ζ the error is a push the loop does not own
                                      // (a second surface, friction), and an integral of it carried into the next ζ at a
                                      // corner lifted the tool off the new surface.
            let zu = unit(z);
            let lim = self.gains.i_max_n / self.gains.k_i.max(1e-9);
            // Through a bounce the error is the missing contact, not a force to make: the
            // integral is held and the proportional part left out.
            let (e, de) = if holding { (V3::zeros(), 0.0) } else { (e, e.dot(&zu) * dt) };
            self.integ = zu * (self.integ.dot(&zu) + de).clamp(-lim, lim);
            let cmd = p_ref + e * self.gains.k_p + self.integ * self.gains.k_i; // eq. 25
            let t = skew(tip_b) * cmd; // eq. 24: J_iᵀ = [I; [r_E]×]
            w_f = Wrench::new(cmd.x, cmd.y, cmd.z, t.x, t.y, t.z);
            let rbe = frame_with_z(&chi);
            let sig_p = M3::from_diagonal(&V3::new(0.0, 0.0, sp as u8 as f64));
            let s_r = if sr {
                // Of the two axes normal to χ (Σ_r), the torque r_E × p acts about a = χ × p̂
                // only: select that one and leave the other (yaw, when pressing down with a
                // horizontal tool) to the motion controller, which the paper's "stable body
                // pose in the remaining directions" asks for.
                let a = chi.cross(&p_ref);
                if a.norm() > 1e-9 {
                    let a = a.normalize();
                    a * a.transpose()
                } else {
                    M3::zeros()
                }
            } else {
                M3::zeros()
            };
            s_f = (rbe * sig_p * rbe.transpose(), s_r); // eq. 27–28
        } else {
            self.integ = V3::zeros();
            self.zeta_prev = None;
        }

        // The motion integrators must not wind against an axis the force loop owns, nor
        // while a commanded force is being approached (the position reference then lies
        // beyond the surface, and an integrator would ram the tool into it).
        // A surface found deeper than planned: the plan, shifted by how far the approach crept
        // on past it, while a force is commanded (also in contact and through a bounce: the
        // surface is there, not at the plan).
        // The surface being pushed on: a new one when the force is first commanded or the
        // push turns (the next workpiece); the creep, its dwell and the touch are per surface.
        let push_w = if commanded { x.q_wb * self.push_ref.normalize() } else { V3::zeros() };
        if !commanded || self.overrun_dir_w == V3::zeros() || push_w.angle(&self.overrun_dir_w) > OVERRUN_TURN_RAD {
            self.overrun_m = 0.0;
            self.still_s = 0.0;
            self.touched = false;
            self.not_found = false;
            self.overrun_dir_w = push_w;
        }
        // In contact, or holding through a bounce: the surface is where the tool is. Once the
        // loop has let go, a surface the tool no longer reaches may be deeper again (a graze
        // of a wall at the edge of the plan's reach).
        self.touched = self.contact || self.bounce.is_some();
        let stopped;
        let r = match self.force_guard(dt, x, r, &push_hat, (commanded, target.norm() > 1e-6, fr.approach), &push_w) {
            Some(g) => {
                stopped = g;
                &stopped
            }
            None => r,
        };
        let shifted;
        let r = if self.overrun_m > 0.0 {
            let mut s = *r;
            s.position_w += self.overrun_dir_w * self.overrun_m;
            shifted = s;
            &shifted
        } else {
            r
        };
        let guarded;
        let r = if commanded && !active && self.gains.approach_speed_mps > 0.0 {
            let n_w = x.q_wb * self.push_ref.normalize();
            // Far from where a released contact was, faster (the surface is known there).
            let tip_w = x.position_w + x.q_wb * tip_b;
            let far = self.known.is_some_and(|(s, _)| (s.tip_w - tip_w).dot(&s.push_w.normalize()) > self.gains.reapproach_slow_m);
            let v = if far { self.gains.reapproach_speed_mps.max(self.gains.approach_speed_mps) } else { self.gains.approach_speed_mps };
            let k = &self.motion.gains;
            // The error that balances the damping at the approach speed, and the most the
            // approach may push with when blocked; between them, the error grows by what the
            // body falls short of the approach speed (a reference that keeps advancing at
            // that speed into a surface the tool cannot pass).
            let e_min = v * k.k_v / k.k_r.max(1e-9);
            let e_cap = (APPROACH_PUSH_FACTOR * self.gains.contact_on_n / (m.mass_kg * k.k_r.max(1e-9))).max(e_min);
            let v_n = x.velocity_w.dot(&n_w).max(0.0);
            // A touch felt (the push above the loss threshold: above the estimate's noise in
            // free air) but not yet a contact: a tilted or soft surface met slowly. The
            // approach's push then builds at the force reference's own rate until the contact
            // is declared, however slowly the body was closing in (at the body's speed alone,
            // the tilted walls were declared late, the reference at 5 N meanwhile: 30° 0.81 N
            // of force RMSE, 45° 2.75 N). Felt along the push, and only while the body is not
            // already closing in at the approach speed: a transient of the estimate while
            // approaching must not speed the approach up (the floor below would pull the body
            // on at up to 2 N).
            let felt = push_hat.dot(&(rt * n_w)) > self.gains.contact_off_n && v_n < v;
            let build = if felt { self.gains.ref_rate_n_per_s / (m.mass_kg * k.k_r.max(1e-9)) } else { 0.0 };
            self.approach_e_m = (self.approach_e_m.max(e_min) + (v - v_n + build) * dt).clamp(e_min, e_cap);
            // The plan has come to rest along the push, the tool at it and nothing touched: the
            // surface is deeper than planned; the reference creeps on after it (bounded).
            let mut crept = *r;
            let e_plan = (r.position_w - x.position_w).dot(&n_w);
            // Along the tool's axis only (a push σ_p makes, eq. 32–33): a sideways push is
            // engaged through the attitude (σ_r), and a translation toward its surface is not
            // the way there.
            let along_tool = dominant_axis(&self.push_ref) == chi_axis;
            // The reference runs ahead of the tool by at most the approach's allowed error,
            // which grows while the tool is blocked: on a surface found, the guarded push then
            // builds up to twice the contact threshold and the contact is declared.
            let still = along_tool && !self.touched && r.velocity_w.dot(&n_w).abs() < PLAN_STILL_MPS && e_plan < self.approach_e_m;
            if along_tool {
                self.still_s = if still { self.still_s + dt } else { 0.0 };
            }
            // The creep at its bound with nothing found for another dwell: the surface is
            // later than the bound allows. Counted once per surface; the reference stays at
            // the bound (the task pushes air, which is safe, and says so).
            let at_bound = self.gains.approach_overrun_m > 0.0 && self.overrun_m >= self.gains.approach_overrun_m;
            if still && at_bound && self.still_s >= 2.0 * CREEP_DWELL_S + self.gains.approach_overrun_m / self.gains.approach_speed_mps && !self.not_found {
                self.not_found = true;
                self.surfaces_not_found += 1;
            }
            if still && self.still_s >= CREEP_DWELL_S && self.overrun_m < self.gains.approach_overrun_m {
                let d = (self.gains.approach_speed_mps * dt).min(self.gains.approach_overrun_m - self.overrun_m);
                self.overrun_m += d;
                crept.position_w += n_w * d;
                crept.velocity_w += n_w * self.gains.approach_speed_mps;
            }
            let mut g = guarded_approach(&crept, x, &n_w, v, self.approach_e_m);
            if felt && along_tool {
                // ... and the reference leads the body by the approach's error, not only at
                // most: a plan that lies behind the surface by less would hold the push under
                // the contact threshold.
                let e_n = (g.position_w - x.position_w).dot(&n_w);
                g.position_w += n_w * (self.approach_e_m - e_n).max(0.0);
            }
            if !along_tool {
                // A push made through the attitude (σ_r, eq. 32–33; inside the safety region
                // of §3.1.3, which the task's check keeps it to): the approach is a turn about
                // a = χ × p, the axis the force loop will own, guarded as the translation is.
                let push_ref = self.push_ref;
                self.guarded_turn(&mut g, x, &push_ref, tip_b, m, v, felt, dt);
            }
            guarded = g;
            &guarded
        } else if let Some(p_new) = corner_to.filter(|p| dominant_axis(p) != chi_axis && self.gains.approach_speed_mps > 0.0) {
            // At a corner, pressing the old surface until the tool is felt on the new one: a
            // push on the new one made through the attitude turns toward it about the axis the
            // old push leaves to the motion loop (pitch onto a table, then yaw onto a wall),
            // guarded as an approach, so the tool reaches it from a reference that is its
            // geometry.
            self.approach_e_m = 0.0;
            self.still_s = 0.0;
            let felt = push_hat.dot(&p_new) > self.gains.contact_off_n;
            let mut g = *r;
            self.guarded_turn(&mut g, x, &(p_new * self.push_ref.norm()), tip_b, m, self.gains.approach_speed_mps, felt, dt);
            guarded = g;
            &guarded
        } else {
            self.approach_e_m = 0.0;
            self.approach_rot = 0.0;
            self.still_s = 0.0;
            r
        };
        let mo = self.motion.step(dt, x, r, m, integrate_motion && !commanded);
        let w_m = mo.wrench_b;
        let fb = w_m - mo.gravity_b;
        let fbf = V3::new(fb[0], fb[1], fb[2]);
        let fbt = V3::new(fb[3], fb[4], fb[5]);
        let (spm, srm) = s_f;
        // Damping of the tool's motion into the surface only: the tip's velocity along the
        // push. The body's velocity along ζ also carries the slide (through any tilt) and the
        // wobble of the attitude, which this term then fed back as force ripple.
        let n_b = rt * (fr.q_wp * V3::z()); // the surface's normal
        let tip_v_b = rt * x.velocity_w + x.omega_b.cross(tip_b);
        let damp_f = -n_b * (tip_v_b.dot(&n_b) * self.gains.damping_per_s * m.mass_kg);
        let damp_t = -(m.inertia * x.omega_b) * self.gains.rate_damping_per_s;
        let mut f_sel = (M3::identity() - spm) * fbf + spm * (V3::new(w_f[0], w_f[1], w_f[2]) + damp_f);
        if sr && self.gains.interaction_feedforward {
            // The reference, not the measured push: feeding p̂ forward held the body 1 mm
            // closer but, at a corner, carried the old surface's push into the new one
            // (attitude 5° against 4°, consecutive_workpieces).
            f_sel += p_ref;
        }
        let t_sel = (M3::identity() - srm) * fbt + srm * (V3::new(w_f[3], w_f[4], w_f[5]) + damp_t);
        let mut w = Wrench::new(f_sel.x, f_sel.y, f_sel.z, t_sel.x, t_sel.y, t_sel.z) + mo.gravity_b; // eq. 29
        if self.gains.reject_disturbance {
            let fd = rt * est.f_d_w;
            w -= Wrench::new(fd.x, fd.y, fd.z, est.tau_d_b.x, est.tau_d_b.y, est.tau_d_b.z);
            // eq. 37
        }
        let wanted = target.norm() > 1e-6;
        self.phase = match (wanted, self.contact || holding) {
            (true, false) => Phase::Approach,
            (true, true) if r.velocity_w.norm() > SLIDE_SPEED_MPS => Phase::Slide,
            (true, true) => Phase::Contact,
            (false, _) if matches!(self.phase, Phase::Contact | Phase::Slide | Phase::Retract) && (self.contact || commanded) => Phase::Retract,
            (false, _) => Phase::Free,
        };
        HybridOutput { w_act: w, w_m, w_f, zeta, sigma_p: sp, sigma_r: sr, push_ref_b: p_ref, in_contact: self.contact, holding, phase: self.phase }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::motion::MotionGains;

    /// The push the surface feels along its normal n̂ at the loop's fixed point: the push
    /// measured along ζ equals the adapted reference's. `tangential` is the push's part
    /// across n̂ (0 on a frictionless surface, whatever the friction holds otherwise).
    fn settled_normal(p_ref: &V3, zeta: &V3, adapt: bool, friction_holds: bool) -> f64 {
        let n = p_ref.normalize();
        // Iteration on the normal push N: the contact's push for a given N is N n̂
        // (frictionless) or all along ζ with N its normal part (friction holds the tool).
        let mut normal = 1.0;
        for _ in 0..200 {
            let push = if friction_holds { zeta * (normal / n.dot(zeta)) } else { n * normal };
            let target = if adapt { adapt_reference(p_ref, &push, zeta) } else { *p_ref };
            // The loop drives the measured ζ push to the target's ζ part.
            let along = target.dot(zeta);
            let measured_per_normal = push.dot(zeta) / normal;
            // Half a step at a time, as an integrator approaches it (the adapted loop's gain
            // along ζ is 1 + tan² θ, twice at π/4: a full step would oscillate there).
            normal += 0.5 * (along / measured_per_normal - normal);
        }
        normal
    }

    #[test]
    fn the_adaptation_makes_the_normal_push_the_reference_on_tilted_surfaces() {
        for deg in [0.0f64, 15.0, 30.0, 45.0] {
            let th = deg.to_radians();
            // The reference 3 N along a normal tilted by θ from ζ = x_B.
            let p_ref = V3::new(th.cos(), th.sin(), 0.0) * 3.0;
            let zeta = V3::x();
            for friction_holds in [false, true] {
                let n = settled_normal(&p_ref, &zeta, true, friction_holds);
                assert!((n - 3.0).abs() < 1e-6, "{deg} deg, friction {friction_holds}: normal {n}");
            }
            // Without it, a surface whose friction holds the tool gets |p| cos² θ.
            let bare = settled_normal(&p_ref, &zeta, false, true);
            assert!((bare - 3.0 * th.cos().powi(2)).abs() < 1e-6, "{deg} deg: {bare}");
        }
    }

    #[test]
    fn the_adaptation_takes_the_push_measured_off_zeta_from_the_reference() {
        let zeta = V3::z();
        let p_ref = V3::new(0.0, 0.0, 4.0);
        // Along ζ already: the measured push off ζ (2 N of friction along x) does not change
        // what ζ must make when the reference has no x part (n̂ · off = 0) ...
        assert!((adapt_reference(&p_ref, &V3::new(2.0, 0.0, 4.0), &zeta) - p_ref).norm() < 1e-12);
        // ... but it does when the reference leans into it: n̂ · off enters (eq. 35).
        let p_ref = V3::new(1.0, 0.0, 3.0);
        let a = adapt_reference(&p_ref, &V3::new(2.0, 0.0, 3.0), &zeta);
        let n = p_ref.normalize();
        let want = (p_ref - V3::new(2.0, 0.0, 0.0)).dot(&n) / n.z;
        assert!((a - V3::z() * want).norm() < 1e-12, "{a:?} against {want}");
        // Pushing along −ζ keeps the sign; a zero reference stays zero.
        assert!(adapt_reference(&V3::new(0.0, 0.0, -3.0), &V3::new(0.0, 0.0, -3.0), &zeta).z < 0.0);
        assert_eq!(adapt_reference(&V3::zeros(), &V3::new(1.0, 0.0, 0.0), &zeta), V3::zeros());
        // θ is capped at π/4 (eq. 36): a reference further off ζ is not amplified past √2.
        let far = adapt_reference(&V3::new(3.0, 0.0, 1.0), &V3::zeros(), &zeta);
        assert!(far.z <= V3::new(3.0, 0.0, 1.0).norm() * core::f64::consts::SQRT_2 + 1e-12);
    }

    fn setup() -> (HybridController, RigidState, MotionReference, NominalModel) {
        let c = HybridController::new(MotionController::new(MotionGains::default()), ForceGains::default());
        let x = RigidState { position_w: V3::new(1.0, 0.0, 1.0), q_wb: Quat::identity(), velocity_w: V3::zeros(), omega_b: V3::zeros() };
        let r = MotionReference { position_w: x.position_w, q_wr: Quat::identity(), velocity_w: V3::zeros(), omega_r: V3::zeros(), accel_w: V3::zeros() };
        let m = NominalModel { mass_kg: 4.34, inertia: M3::identity() * 0.1, cog_b: V3::zeros() };
        (c, x, r, m)
    }

    fn wall() -> ForceReference {
        // A wall facing −x (z_P = −x_W); push 5 N into it: f_P = (0, 0, −5).
        ForceReference { q_wp: Quat::from_axis_angle(&V3::y_axis(), -core::f64::consts::FRAC_PI_2), force_p: V3::new(0.0, 0.0, -5.0), approach: false }
    }

    #[test]
    fn pushing_along_the_tool_axis_commands_force_along_it() {
        let (mut c, x, r, m) = setup();
        c.gains.k_i = 4.0; // a strong integral, to see it act within the test's half second
        let tip = V3::new(0.555, 0.0, 0.0);
        // In contact: the wall pushes back on the vehicle along −x.
        let est = WrenchEstimate { f_i_b: V3::new(-5.0, 0.0, 0.0), f_d_w: V3::zeros(), tau_d_b: V3::zeros() };
        let mut o = c.step(0.005, &x, &r, &wall(), &est, &m, &tip, true);
        for _ in 0..400 {
            o = c.step(0.005, &x, &r, &wall(), &est, &m, &tip, true);
        }
        assert!(o.in_contact);
        assert_eq!(o.zeta, Some(Axis::X));
        assert!(o.sigma_p && !o.sigma_r);
        // Push along +x_B only, from the force loop (the PI integral keeps what the reference
        // ramp left it); gravity compensated along z; no torque.
        assert!(o.w_act[0] > 1.0 && (o.w_act[0] - o.w_f[0]).abs() < 1e-12, "{o:?}");
        assert!(o.w_act[1].abs() < 1e-12);
        // Pushing less than asked makes the command grow: the integral acts.
        let weak = WrenchEstimate { f_i_b: V3::new(-3.0, 0.0, 0.0), ..est };
        let before = o.w_act[0];
        for _ in 0..100 {
            o = c.step(0.005, &x, &r, &wall(), &weak, &m, &tip, true);
        }
        assert!(o.w_act[0] > before + 1.0, "{before} -> {}", o.w_act[0]);
        assert!((o.w_act[2] - m.mass_kg * 9.81).abs() < 1e-9);
        assert!(o.w_act.fixed_rows::<3>(3).norm() < 1e-9);
    }

    #[test]
    fn a_sideways_force_is_applied_through_torque_only() {
        let (mut c, x, r, m) = setup();
        let tip = V3::new(0.555, 0.0, 0.0);
        // A table under the vehicle: push down (−z_W) 3 N, but the tool points along x_B.
        let fr = ForceReference { q_wp: Quat::identity(), force_p: V3::new(0.0, 0.0, -3.0), approach: false };
        let est = WrenchEstimate { f_i_b: V3::new(0.0, 0.0, 2.0), f_d_w: V3::zeros(), tau_d_b: V3::zeros() };
        let mut o = c.step(0.005, &x, &r, &fr, &est, &m, &tip, true);
        for _ in 0..400 {
            o = c.step(0.005, &x, &r, &fr, &est, &m, &tip, true);
        }
        assert_eq!(o.zeta, Some(Axis::Z));
        assert!(!o.sigma_p && o.sigma_r);
        // The linear force: gravity compensation plus the interaction feed-forward (the rotors
        // push the body toward the table with p_ref = 3 N down); a pitch torque r_E × p.
        assert!((o.w_act[2] - (m.mass_kg * 9.81 - 3.0)).abs() < 1e-9, "{o:?}");
        assert!(o.w_act[0].abs() < 1e-9 && o.w_act[1].abs() < 1e-9);
        assert!(o.w_act[4] > 0.5, "pitch torque {:?}", o.w_act);
        // Without the feed-forward, the paper's eq. 29: no linear force beyond gravity.
        c.gains.interaction_feedforward = false;
        let o = c.step(0.005, &x, &r, &fr, &est, &m, &tip, true);
        assert!((o.w_act[2] - m.mass_kg * 9.81).abs() < 1e-9, "{o:?}");
        assert!(o.w_act[4] > 0.5, "pitch torque {:?}", o.w_act);
    }

    #[test]
    fn contact_hysteresis_and_release() {
        let (mut c, x, r, m) = setup();
        let tip = V3::new(0.555, 0.0, 0.0);
        // Above the contact threshold, under the impact's.
        let touching = WrenchEstimate { f_i_b: V3::new(-1.2, 0.0, 0.0), f_d_w: V3::zeros(), tau_d_b: V3::zeros() };
        let apart = WrenchEstimate { f_i_b: V3::zeros(), ..touching };
        let o = c.step(0.005, &x, &r, &wall(), &touching, &m, &tip, true);
        assert!(!o.in_contact, "not after one sample");
        for _ in 0..5 {
            c.step(0.005, &x, &r, &wall(), &touching, &m, &tip, true);
        }
        assert!(c.contact);
        // A brief dip does not drop contact; a sustained one does. The loop then holds its
        // axis through what may be a bounce, and releases it after `reacquire_s`.
        c.step(0.005, &x, &r, &wall(), &apart, &m, &tip, true);
        assert!(c.contact);
        for _ in 0..12 {
            c.step(0.005, &x, &r, &wall(), &apart, &m, &tip, true);
        }
        assert!(!c.contact);
        let o = c.step(0.005, &x, &r, &wall(), &apart, &m, &tip, true);
        assert!(o.holding && o.zeta == Some(Axis::X) && !o.in_contact, "{o:?}");
        assert_eq!(o.phase, Phase::Contact);
        let steps = (c.gains.reacquire_s / 0.005).ceil() as usize;
        for _ in 0..steps {
            c.step(0.005, &x, &r, &wall(), &apart, &m, &tip, true);
        }
        let o = c.step(0.005, &x, &r, &wall(), &apart, &m, &tip, true);
        assert!(!o.holding);
        assert_eq!(o.zeta, None);
        assert!(o.w_f.norm() == 0.0);
        assert_eq!(o.phase, Phase::Approach);
    }

    /// An impact on a stiff surface is over before the debounce has run: one step above
    /// `contact_impact_n` declares the contact, so the loop pushes while the tool is still on.
    #[test]
    fn an_impact_declares_the_contact_at_once() {
        let (mut c, x, r, m) = setup();
        let tip = V3::new(0.555, 0.0, 0.0);
        let impact = WrenchEstimate { f_i_b: V3::new(-3.0, 0.0, 0.0), f_d_w: V3::zeros(), tau_d_b: V3::zeros() };
        let o = c.step(0.005, &x, &r, &wall(), &impact, &m, &tip, true);
        assert!(o.in_contact && o.zeta == Some(Axis::X), "{o:?}");
        // The same spike across the push (an estimate's transient, not the surface pushing
        // back) waits for the debounce.
        let (mut c, ..) = setup();
        let across = WrenchEstimate { f_i_b: V3::new(0.0, 3.0, 0.0), ..impact };
        assert!(!c.step(0.005, &x, &r, &wall(), &across, &m, &tip, true).in_contact);
        // Off, the same sample waits for `contact_on_s`.
        let (mut c, ..) = setup();
        c.gains.contact_impact_n = 0.0;
        assert!(!c.step(0.005, &x, &r, &wall(), &impact, &m, &tip, true).in_contact);
        // A value under the contact threshold is refused.
        let g = ForceGains { contact_impact_n: 0.5, ..ForceGains::default() };
        assert_eq!(g.check().unwrap_err().key, "contact_impact_n");
    }

    #[test]
    fn a_bounce_is_held_with_the_integral_kept_and_a_surface_that_ended_is_let_go() {
        let (mut c, x, r, m) = setup();
        let tip = V3::new(0.555, 0.0, 0.0);
        let weak = WrenchEstimate { f_i_b: V3::new(-3.0, 0.0, 0.0), f_d_w: V3::zeros(), tau_d_b: V3::zeros() };
        let apart = WrenchEstimate { f_i_b: V3::zeros(), ..weak };
        for _ in 0..400 {
            c.step(0.005, &x, &r, &wall(), &weak, &m, &tip, true);
        }
        assert!(c.integ.x > 0.0, "the integral gathered the missing push: {:?}", c.integ);
        // Off the wall: lost after `contact_off_s`, then held, the integral as it was.
        let off_steps = (c.gains.contact_off_s / 0.005).ceil() as usize + 1;
        for _ in 0..off_steps {
            c.step(0.005, &x, &r, &wall(), &apart, &m, &tip, true);
        }
        assert!(!c.contact && c.bounce.is_some());
        let pushing = c.integ;
        for _ in 0..30 {
            let o = c.step(0.005, &x, &r, &wall(), &apart, &m, &tip, true);
            assert!(o.holding && o.zeta.is_some(), "{o:?}");
        }
        assert_eq!(c.integ, pushing);
        // Back on the wall: the hold ends, the loop goes on from where it was.
        for _ in 0..10 {
            c.step(0.005, &x, &r, &wall(), &weak, &m, &tip, true);
        }
        assert!(c.contact && c.bounce.is_none());
        // Off again, and the body moves on along ζ past `reacquire_m`: released at once.
        let mut moved = x;
        for k in 0..40 {
            moved.position_w.x = x.position_w.x + 0.001 * k as f64;
            c.step(0.005, &moved, &r, &wall(), &apart, &m, &tip, true);
        }
        let o = c.step(0.005, &moved, &r, &wall(), &apart, &m, &tip, true);
        assert!(!o.holding && o.zeta.is_none(), "{o:?}");
        assert_eq!(c.integ, V3::zeros());
    }

    /// Nothing touches the tool, and the reference lies 5 cm behind the wall and runs at
    /// 0.2 m/s toward it: (controller, state, reference, model, tip, estimate, dt).
    fn approaching() -> (HybridController, RigidState, MotionReference, NominalModel, V3, WrenchEstimate, f64) {
        let (c, x, mut r, m) = setup();
        r.position_w.x += 0.05;
        r.velocity_w.x = 0.2;
        (c, x, r, m, V3::new(0.555, 0.0, 0.0), WrenchEstimate { f_i_b: V3::zeros(), f_d_w: V3::zeros(), tau_d_b: V3::zeros() }, 0.005)
    }

    #[test]
    fn the_approach_to_a_surface_is_capped_at_the_approach_speed() {
        let (mut c, x, r, m, tip, free, dt) = approaching();
        let o = c.step(dt, &x, &r, &wall(), &free, &m, &tip, false);
        assert_eq!(o.phase, Phase::Approach);
        // The position loop's pull along the push is what the capped error and speed give:
        // k_r e_max + k_v v_max, times the mass, with e_max = v_max k_v / k_r and what one
        // step of a body standing still (blocked) added to it (v_max dt).
        let g = c.motion.gains.clone();
        let v = c.gains.approach_speed_mps;
        let expect = m.mass_kg * (g.k_r * (v * g.k_v / g.k_r + v * dt) + g.k_v * v);
        assert!((o.w_m[0] - expect).abs() < 1e-9, "{} vs {expect}", o.w_m[0]);
        // Blocked (the body does not move), the pull grows until it is twice the contact
        // threshold, and no further: a touch that brings no impact is still declared.
        let mut last = o.w_m[0];
        for _ in 0..2000 {
            let o = c.step(dt, &x, &r, &wall(), &free, &m, &tip, false);
            assert!(o.w_m[0] >= last - 1e-12);
            last = o.w_m[0];
        }
        let most = APPROACH_PUSH_FACTOR * c.gains.contact_on_n + m.mass_kg * g.k_v * v;
        assert!((last - most).abs() < 1e-9, "{last} vs {most}");
        // Moving at the approach speed, the error does not grow.
        let (mut c2, mut x2, _, _) = setup();
        x2.velocity_w.x = v;
        let a = c2.step(dt, &x2, &r, &wall(), &free, &m, &tip, false).w_m[0];
        let b = c2.step(dt, &x2, &r, &wall(), &free, &m, &tip, false).w_m[0];
        assert!((a - b).abs() < 1e-9, "{a} {b}");
        let expect = m.mass_kg * g.k_v * v; // k_r e_min + k_v (v_max − v), e_min = v k_v / k_r
        assert!((a - expect).abs() < 1e-9, "{a} vs {expect}");
        // Without the guard the whole error pulls.
        c.gains.approach_speed_mps = 0.0;
        let o = c.step(0.005, &x, &r, &wall(), &free, &m, &tip, false);
        assert!(o.w_m[0] > 5.0 * expect, "{}", o.w_m[0]);
    }

    /// A touch felt but not yet a contact (a tilted or soft surface met slowly), with a plan
    /// that lies at the body: the approach's push builds at the force reference's rate up to
    /// twice the contact threshold, where nothing felt leaves it at the plan's (none).
    #[test]
    fn a_touch_felt_builds_the_approach_push_until_the_contact_is_declared() {
        let (mut c, x, r, m) = setup();
        let (tip, dt) = (V3::new(0.555, 0.0, 0.0), 0.005);
        let free = WrenchEstimate { f_i_b: V3::zeros(), f_d_w: V3::zeros(), tau_d_b: V3::zeros() };
        for _ in 0..40 {
            let o = c.step(dt, &x, &r, &wall(), &free, &m, &tip, false);
            assert!(o.w_m[0].abs() < 1e-9, "nothing felt, the plan at the body: no pull ({})", o.w_m[0]);
        }
        let (mut c, ..) = setup();
        let felt = WrenchEstimate { f_i_b: V3::new(-0.5, 0.0, 0.0), ..free };
        let most = APPROACH_PUSH_FACTOR * c.gains.contact_on_n;
        let (mut last, mut steps) = (0.0, 0);
        while last < most - 1e-9 {
            let o = c.step(dt, &x, &r, &wall(), &felt, &m, &tip, false);
            assert!(!o.in_contact && o.w_m[0] >= last - 1e-12, "{o:?}");
            // The reference's rate, and what the blocked body adds as on any approach (k_r v).
            let rate = c.gains.ref_rate_n_per_s + m.mass_kg * c.motion.gains.k_r * c.gains.approach_speed_mps;
            assert!(steps == 0 || o.w_m[0] - last <= rate * dt + 1e-9, "{} N in a step", o.w_m[0] - last);
            last = o.w_m[0];
            steps += 1;
            assert!(steps < 40, "the push never reached {most} N: {last}");
        }
        for _ in 0..20 {
            assert!((c.step(dt, &x, &r, &wall(), &felt, &m, &tip, false).w_m[0] - most).abs() < 1e-9);
        }
    }

    /// A push through the attitude (a table under a horizontal tool: σ_r) is approached by a
    /// guarded turn about a = χ × p: a plan that overshoots the contact's geometry pushes at
    /// most twice the contact threshold at the tip; a touch felt builds the push there at the
    /// reference's rate; nothing felt, the turn goes on past the plan at the turn's rate
    /// (the plan is the contact's geometry), as far as the translation's creep goes.
    #[test]
    fn a_push_through_the_attitude_is_approached_by_a_guarded_turn() {
        let (_, x, mut r, m) = setup();
        let (tip, dt) = (V3::new(0.555, 0.0, 0.0), 0.005);
        let table = ForceReference { q_wp: Quat::identity(), force_p: V3::new(0.0, 0.0, -3.0), approach: false };
        let free = WrenchEstimate { f_i_b: V3::zeros(), f_d_w: V3::zeros(), tau_d_b: V3::zeros() };
        let at_tip = |o: &HybridOutput| o.w_m[4] / tip.norm(); // pitch torque → push at the tip
        let most = APPROACH_PUSH_FACTOR * ForceGains::default().contact_on_n;
        // The plan pitched 7° nose down, the body level and blocked (it does not turn).
        r.q_wr = Quat::from_axis_angle(&V3::y_axis(), 7f64.to_radians());
        let mut c = HybridController::new(MotionController::new(MotionGains::default()), ForceGains::default());
        let mut peak = 0.0f64;
        for _ in 0..400 {
            let o = c.step(dt, &x, &r, &table, &free, &m, &tip, false);
            assert_eq!(o.phase, Phase::Approach);
            peak = peak.max(at_tip(&o));
        }
        // The turn's rate: the tip at v √(m / m_eff), m_eff = I_a / |r_E|².
        let w_a = c.gains.approach_speed_mps * (m.mass_kg / m.inertia[(1, 1)]).sqrt();
        let damp = m.inertia[(1, 1)] * c.motion.gains.k_omega * w_a / tip.norm();
        assert!(peak > 0.5 * most && peak <= most + damp + 1e-9, "{peak} N at the tip (at most {most} + {damp})");
        let mut bare = HybridController::new(MotionController::new(MotionGains::default()), ForceGains { approach_speed_mps: 0.0, ..ForceGains::default() });
        let o = bare.step(dt, &x, &r, &table, &free, &m, &tip, false);
        assert!(at_tip(&o) > 1.5 * most, "unguarded, the 7° lead pushes {} N", at_tip(&o));
        // The plan level (the tip on the surface), a touch felt: the push builds to the cap.
        r.q_wr = Quat::identity();
        let mut c = HybridController::new(MotionController::new(MotionGains::default()), ForceGains::default());
        let felt = WrenchEstimate { f_i_b: V3::new(0.0, 0.0, 0.5), ..free };
        let mut steps = 0;
        while at_tip(&c.step(dt, &x, &r, &table, &felt, &m, &tip, false)) < 0.99 * most {
            steps += 1;
            assert!(steps < 60, "the push at the tip never reached {most} N");
        }
        // Nothing felt, the plan level (its attitude is the contact's geometry): the turn goes
        // on toward the surface, the reference leading by the lead that balances the rate
        // damping at the turn's rate, and blocked, growing up to the cap.
        let mut c = HybridController::new(MotionController::new(MotionGains::default()), ForceGains::default());
        let g = MotionGains::default();
        let first = at_tip(&c.step(dt, &x, &r, &table, &free, &m, &tip, false));
        let lead_min = w_a * g.k_omega / g.k_att;
        let expect = m.inertia[(1, 1)] * g.k_att * (lead_min + w_a * dt) / tip.norm();
        assert!((first - expect).abs() < 0.02 * expect, "{first} N at the tip, {expect} expected");
        let mut last = first;
        for _ in 0..400 {
            let now = at_tip(&c.step(dt, &x, &r, &table, &free, &m, &tip, false));
            assert!(now >= last - 1e-9 && now <= most + 1e-9, "{now} after {last}");
            last = now;
        }
        assert!(last > 0.99 * most, "{last}");
        // A body already turned past the plan by the whole bound (no surface there): no lead
        // beyond it.
        let mut c = HybridController::new(MotionController::new(MotionGains::default()), ForceGains::default());
        let past = RigidState { q_wb: Quat::from_axis_angle(&V3::y_axis(), c.gains.approach_overrun_m / tip.norm() + 0.01), ..x };
        for _ in 0..50 {
            let o = c.step(dt, &past, &r, &table, &free, &m, &tip, false);
            assert!(at_tip(&o) < 1e-9, "{} N toward the surface past the bound", at_tip(&o));
        }
    }

    /// The way back to a surface a failsafe released: faster while far from where the tip
    /// was, the guarded speed within `reapproach_slow_m` of it, and forgotten at the touch.
    #[test]
    fn the_way_back_to_a_released_surface_is_quicker_until_near_it() {
        let (mut c, x, r, m, tip, free, dt) = approaching();
        let g = c.motion.gains.clone();
        let pull = |v: f64| m.mass_kg * (g.k_r * (v * g.k_v / g.k_r + v * dt) + g.k_v * v);
        // The tip touched 5 cm ahead of where it is now.
        let tip_w = x.position_w + tip;
        c.remember_surface(KnownSurface { tip_w: tip_w + V3::new(0.05, 0.0, 0.0), push_w: V3::x() });
        let o = c.step(dt, &x, &r, &wall(), &free, &m, &tip, false);
        assert_eq!(o.phase, Phase::Approach);
        assert!((o.w_m[0] - pull(c.gains.reapproach_speed_mps)).abs() < 1e-9, "{} vs {}", o.w_m[0], pull(c.gains.reapproach_speed_mps));
        // 1 cm from it: the guarded approach's speed again.
        let (mut c2, x2, _, _) = setup();
        c2.remember_surface(KnownSurface { tip_w: tip_w + V3::new(0.01, 0.0, 0.0), push_w: V3::x() });
        let o = c2.step(dt, &x2, &r, &wall(), &free, &m, &tip, false);
        assert!((o.w_m[0] - pull(c2.gains.approach_speed_mps)).abs() < 1e-9, "{}", o.w_m[0]);
        // The touch forgets it; so does its age.
        let touching = WrenchEstimate { f_i_b: V3::new(-5.0, 0.0, 0.0), ..free };
        for _ in 0..20 {
            c.step(dt, &x, &r, &wall(), &touching, &m, &tip, false);
        }
        assert!(c.in_contact() && c.known.is_none());
        let (mut c3, x3, _, _) = setup();
        c3.remember_surface(KnownSurface { tip_w: tip_w + V3::new(0.05, 0.0, 0.0), push_w: V3::x() });
        for _ in 0..=(KNOWN_SURFACE_S / dt) as usize {
            c3.step(dt, &x3, &r, &wall(), &free, &m, &tip, false);
        }
        assert!(c3.known.is_none(), "{:?}", c3.known);
    }

    #[test]
    fn disturbance_is_rejected() {
        let (mut c, x, r, m) = setup();
        let est = WrenchEstimate { f_i_b: V3::zeros(), f_d_w: V3::new(2.0, 0.0, -1.0), tau_d_b: V3::new(0.0, 0.1, 0.0) };
        let fr = ForceReference { q_wp: Quat::identity(), force_p: V3::zeros(), approach: false };
        let o = c.step(0.005, &x, &r, &fr, &est, &m, &V3::new(0.555, 0.0, 0.0), false);
        assert!((o.w_act[0] + 2.0).abs() < 1e-9 && (o.w_act[2] - (m.mass_kg * 9.81 + 1.0)).abs() < 1e-9);
        assert!((o.w_act[4] + 0.1).abs() < 1e-9);
    }

    /// The plan ends at rest with the tool at it and nothing touched (the wall is deeper than
    /// planned): after the dwell the reference creeps on along the push at the approach's
    /// speed, at most `approach_overrun_m`; found, the surface keeps the shift; a graze lost
    /// creeps on once the loop lets go; no force commanded, the plan is the plan again. While
    /// the plan still moves, nothing creeps.
    #[test]
    fn a_surface_deeper_than_planned_is_crept_up_to_and_found() {
        let (mut c, x, r, m) = setup();
        let (tip, dt) = (V3::new(0.555, 0.0, 0.0), 0.005);
        let free = WrenchEstimate { f_i_b: V3::zeros(), f_d_w: V3::zeros(), tau_d_b: V3::zeros() };
        // The plan moving toward the wall: no creep.
        let mut moving = r;
        moving.velocity_w.x = 0.01;
        moving.position_w.x += 0.001;
        c.step(dt, &x, &moving, &wall(), &free, &m, &tip, false);
        assert_eq!(c.overrun_m(), 0.0);
        // The plan at rest, the body following the crept reference: after the dwell, one
        // second creeps one centimetre, the motion loop pulling toward the wall.
        let mut body = x;
        for _ in 0..(CREEP_DWELL_S / dt) as usize - 1 {
            c.step(dt, &body, &r, &wall(), &free, &m, &tip, false);
        }
        assert_eq!(c.overrun_m(), 0.0, "not before the dwell");
        let mut o = c.step(dt, &body, &r, &wall(), &free, &m, &tip, false);
        for _ in 1..200 {
            body.position_w.x = x.position_w.x + c.overrun_m();
            o = c.step(dt, &body, &r, &wall(), &free, &m, &tip, false);
        }
        assert!((c.overrun_m() - 0.01).abs() <= 2.0 * c.gains.approach_speed_mps * dt, "{}", c.overrun_m());
        assert!(o.w_m[0] > 0.0 && o.phase == Phase::Approach, "{o:?}");
        // A body that does not follow (blocked: a surface found) stops the creep within the
        // guarded approach's largest error, where its push is twice the contact threshold:
        // the reference never runs away from the tool.
        let stuck = c.overrun_m();
        for _ in 0..400 {
            c.step(dt, &x, &r, &wall(), &free, &m, &tip, false);
        }
        let e_cap = APPROACH_PUSH_FACTOR * c.gains.contact_on_n / (m.mass_kg * c.motion.gains.k_r);
        assert!(c.overrun_m() > stuck && c.overrun_m() <= e_cap.max(stuck) + c.gains.approach_speed_mps * dt + 1e-12, "{} after {stuck} (cap {e_cap})", c.overrun_m());
        // Never past the bound.
        for _ in 0..2000 {
            body.position_w.x = x.position_w.x + c.overrun_m();
            c.step(dt, &body, &r, &wall(), &free, &m, &tip, false);
        }
        assert!((c.overrun_m() - c.gains.approach_overrun_m).abs() < 1e-12, "{}", c.overrun_m());
        assert_eq!(c.surfaces_not_found(), 1, "nothing within the bound: said once");
        // Found: the contact keeps the shift; the force released, the plan is the plan.
        let touching = WrenchEstimate { f_i_b: V3::new(-5.0, 0.0, 0.0), ..free };
        for _ in 0..20 {
            c.step(dt, &x, &r, &wall(), &touching, &m, &tip, false);
        }
        assert!(c.in_contact() && c.overrun_m() > 0.0);
        let none = ForceReference { force_p: V3::zeros(), ..wall() };
        for _ in 0..100 {
            c.step(dt, &x, &r, &none, &free, &m, &tip, false);
        }
        assert_eq!(c.overrun_m(), 0.0);
        // A graze: touched after a centimetre, then lost. Through the bounce hold it creeps
        // no more; once the loop has let go (and the dwell passed) it creeps on again.
        let (mut c, ..) = setup();
        let mut body = x;
        let mut creep = |c: &mut HybridController, est: &WrenchEstimate, n: usize| {
            for _ in 0..n {
                body.position_w.x = x.position_w.x + c.overrun_m();
                c.step(dt, &body, &r, &wall(), est, &m, &tip, false);
            }
        };
        creep(&mut c, &free, (CREEP_DWELL_S / dt) as usize + 200);
        creep(&mut c, &touching, 20);
        assert!(c.in_contact());
        let grazed = c.overrun_m();
        let hold = (c.gains.reacquire_s / dt) as usize;
        creep(&mut c, &free, hold);
        assert_eq!(c.overrun_m(), grazed, "held through the bounce");
        creep(&mut c, &free, ((CREEP_DWELL_S + 1.0) / dt) as usize);
        assert!(c.overrun_m() > grazed + 0.005, "{} after {grazed}", c.overrun_m());
        // Off: nothing creeps.
        let (mut c, ..) = setup();
        c.gains.approach_overrun_m = 0.0;
        for _ in 0..200 {
            c.step(dt, &x, &r, &wall(), &free, &m, &tip, false);
        }
        assert_eq!(c.overrun_m(), 0.0);
        // The push turned to another surface: the creep's shift is dropped.
        let (mut c, ..) = setup();
        let mut body = x;
        for _ in 0..200 {
            body.position_w.x = x.position_w.x + c.overrun_m();
            c.step(dt, &body, &r, &wall(), &free, &m, &tip, false);
        }
        assert!(c.overrun_m() > 0.005);
        let table = ForceReference { q_wp: Quat::identity(), force_p: V3::new(0.0, 0.0, -5.0), approach: false };
        for _ in 0..50 {
            c.step(dt, &body, &r, &table, &free, &m, &tip, false);
        }
        assert_eq!(c.overrun_m(), 0.0, "a push turned 90°");
    }

    /// A wall met in free flight, before the plan's approach reached it (the plan runs on at
    /// 0.2 m/s, 5 cm beyond the body): the guard stops the reference the standoff short of
    /// where the body touched, the motion loop pulls back instead of pressing on, and however
    /// deep the plan goes the stop holds; the push then commanded on that wall flies the plan
    /// shifted back by the stop's depth; the plan coming back off the stop ends it. A touch
    /// while leaving a surface is not early, and with the guard off the position loop presses.
    #[test]
    fn a_surface_nearer_than_planned_stops_the_reference_and_shifts_the_plan() {
        let (mut c, x, r, m, tip, free, dt) = approaching();
        let none = ForceReference { force_p: V3::zeros(), approach: true, ..wall() };
        let touching = WrenchEstimate { f_i_b: V3::new(-3.0, 0.0, 0.0), ..free };
        let standoff = c.gains.early_standoff_m;
        let mut o = c.step(dt, &x, &r, &none, &free, &m, &tip, false);
        assert!(o.w_m[0] > 5.0 && c.early_touches() == 0, "free flight toward the wall: {o:?}");
        for _ in 0..((c.gains.contact_on_s / dt) as usize + 2) {
            o = c.step(dt, &x, &r, &none, &touching, &m, &tip, false);
        }
        assert_eq!((c.early_touches(), o.phase), (1, Phase::Free));
        assert!((c.early_shift_m() - (0.05 + standoff)).abs() < 1e-12, "{}", c.early_shift_m());
        // At the stop the position loop pulls the body back by the standoff, at no speed:
        // k_r · standoff, times the mass (the motion loop's integrator is off here).
        let g = c.motion.gains.clone();
        assert!((o.w_m[0] + m.mass_kg * g.k_r * standoff).abs() < 1e-9, "{} vs {}", o.w_m[0], -m.mass_kg * g.k_r * standoff);
        // The plan goes 3 cm deeper: the stop holds.
        let mut deeper = r;
        deeper.position_w.x += 0.03;
        let o = c.step(dt, &x, &deeper, &none, &free, &m, &tip, false);
        assert!((o.w_m[0] + m.mass_kg * g.k_r * standoff).abs() < 1e-9, "{}", o.w_m[0]);
        assert!((c.early_shift_m() - (0.08 + standoff)).abs() < 1e-12);
        // The tool bounces off (nothing felt for 0.1 s): the stop holds.
        for _ in 0..20 {
            c.step(dt, &x, &deeper, &none, &free, &m, &tip, false);
        }
        assert!(!c.in_contact() && (c.early_shift_m() - (0.08 + standoff)).abs() < 1e-12, "{}", c.early_shift_m());
        // The push on that wall commanded: the plan flies shifted back by the stop's depth
        // (its approach starts where it stands), the guarded approach bringing the tool in.
        let shift = c.early_shift_m();
        let mut plan = deeper;
        plan.velocity_w.x = 0.0;
        let o = c.step(dt, &x, &plan, &wall(), &free, &m, &tip, false);
        assert_eq!(o.phase, Phase::Approach);
        assert_eq!(c.early_shift_m(), shift, "kept while pushing on it");
        let mut unshifted = c.clone();
        unshifted.early = None;
        let mut at_stop = plan;
        at_stop.position_w.x -= shift;
        let (a, b) = (c.clone().step(dt, &x, &plan, &wall(), &free, &m, &tip, false), unshifted.step(dt, &x, &at_stop, &wall(), &free, &m, &tip, false));
        assert!((a.w_m[0] - b.w_m[0]).abs() < 1e-9, "the shifted plan is flown: {} vs {}", a.w_m[0], b.w_m[0]);
        // The push over: the rest of the plan (a retract shorter than the shift, 1 cm) is
        // flown shifted back as the push was, the shift fading as it goes back.
        for _ in 0..50 {
            c.step(dt, &x, &plan, &none, &free, &m, &tip, false);
        }
        assert_eq!(c.early_shift_m(), shift, "no step when the push ends");
        let mut retract = plan;
        retract.position_w.x -= 0.01;
        let mut unshifted = c.clone();
        unshifted.early = None;
        // The push's shifted plan stood at the stop here, so the retract is 1 cm behind it: the
        // shift has faded by 1 cm of its 2 shift + 1 cm.
        let mut flown = retract;
        flown.position_w.x -= shift * (1.0 - 0.01 / (2.0 * shift + EARLY_FADE_M));
        let (a, b) = (c.clone().step(dt, &x, &retract, &none, &free, &m, &tip, false), unshifted.step(dt, &x, &flown, &none, &free, &m, &tip, false));
        assert!((a.w_m[0] - b.w_m[0]).abs() < 1e-9, "the retract is flown shifted: {} vs {}", a.w_m[0], b.w_m[0]);
        // The plan far behind the stop: the shift has faded, the guard is done.
        let mut back = plan;
        back.position_w.x -= 3.0 * shift + 0.02;
        c.step(dt, &x, &back, &none, &free, &m, &tip, false);
        assert_eq!(c.early_shift_m(), 0.0);
        // Leaving a surface (Retract) a touch is expected: not early.
        let (mut c, ..) = approaching();
        for _ in 0..40 {
            c.step(dt, &x, &x_ref(&x), &wall(), &WrenchEstimate { f_i_b: V3::new(-5.0, 0.0, 0.0), ..free }, &m, &tip, false);
        }
        assert!(c.in_contact());
        for _ in 0..10 {
            c.step(dt, &x, &x_ref(&x), &none, &touching, &m, &tip, false);
        }
        assert_eq!(c.early_touches(), 0);
        // In free flight with no push planned (a test bench pressing a wall under motion
        // control): the task's own touch.
        let (mut c, ..) = approaching();
        let own = ForceReference { approach: false, ..none };
        for _ in 0..10 {
            c.step(dt, &x, &r, &own, &touching, &m, &tip, false);
        }
        assert_eq!(c.early_touches(), 0);
        // Off: the position loop presses on.
        let (mut c, ..) = approaching();
        c.gains.early_standoff_m = 0.0;
        let mut o = c.step(dt, &x, &r, &none, &touching, &m, &tip, false);
        for _ in 0..10 {
            o = c.step(dt, &x, &r, &none, &touching, &m, &tip, false);
        }
        assert!(o.w_m[0] > 5.0 && c.early_touches() == 0, "{o:?}");
    }

    /// A reference at rest at the body.
    fn x_ref(x: &RigidState) -> MotionReference {
        MotionReference { position_w: x.position_w, q_wr: x.q_wb, velocity_w: V3::zeros(), omega_r: V3::zeros(), accel_w: V3::zeros() }
    }
}
