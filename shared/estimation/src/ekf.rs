//! The unified EKF of paper §4 (eq. 38–74) in error-state form.
//!
//! Nominal state x = [r_W, q_WB, v_W, ω_B, f_i (B), f_d (W), τ_d (B), b_g, b_a]; the error
//! state δx has 27 components [δr, δθ, δv, δω, δf_i, δf_d, δτ_d, δb_g, δb_a] with a
//! multiplicative attitude error, q = q̂ ⊗ Exp(δθ) (body-frame perturbation), so the quaternion
//! stays unit and the covariance is 27×27 rather than 28×28 with a singular direction.
//! The paper's 21 states are the first seven blocks; b_g and b_a (the gyro's and the
//! accelerometer's biases, IMU frame = body) are our extension for a real IMU, whose biases
//! are on at power-on and drift with temperature (issue 15 point 4, docs/estimation.md).
//!
//! Process model (eq. 38–51), discretised with one explicit Euler step of the control period
//! and an exact quaternion step:
//!   r' = r + v dt
//!   v' = v + dt [ (R (f_act + f_i) + f_d) / m + g_W ]
//!   q' = q ⊗ Exp(ω dt)
//!   ω' = ω + dt I⁻¹ (τ_act − c × f_act + (r_E − c) × f_i + τ_d − ω × I ω)
//!   f_i' = f_i, f_d' = f_d, τ_d' = τ_d, b_g' = b_g, b_a' = b_a (random walks)
//! The rotational equation is written about the COG c (the actuation wrench is about the body
//! origin, hence −c × f_act): this is eq. 47 with the COG term derived from first principles
//! rather than taken from the paper's loosely signed −m r_COG × g_B (docs/estimation.md).
//! [`Ekf::transition`] is the exact Jacobian of this discrete map (tested against central
//! differences).
//!
//! Measurements (eq. 53–60): mocap position and attitude, mocap velocity, gyro body rate
//! (h = ω + b_g), the accelerometer when it is used (its model plus b_a), and the
//! pre-compensated FT force and torque, h = [f_i, (r_E − p_FT) × f_i]. Updates use the
//! Joseph form (in its exact O(N²M) form for the optimal gain); P is symmetrised after every step. A measurement is rejected and counted when
//! it is non-finite, when its stamp predates the state history, or when its normalised
//! innovation fails the chi-square gate.
//!
//! Time rule (multi-rate): the filter predicts at the control rate and keeps its estimate at
//! each of the last [`HISTORY`] prediction times. A measurement stamped at or before the
//! filter's time is compared with the stored estimate nearest its stamp, and the correction
//! is applied to the current state (and to the stored ones). A measurement stamped after the
//! filter's time is first predicted up to. One older than the history window is rejected as
//! `too_old` and counted: never silently dropped.

use nalgebra::{SMatrix, SVector};
use omav_models::math::{skew, Quat, M3, V3};
use omav_models::Wrench;

/// Error-state dimension.
pub const N: usize = 27;
pub type Cov = SMatrix<f64, N, N>;
pub type ErrVec = SVector<f64, N>;

/// Estimates kept for delayed measurements: 4 control periods (20 ms at 200 Hz), well beyond
/// the 5 ms mocap latency plus scheduling jitter. Each correction is applied to every stored
/// estimate too, so a late measurement never re-applies an innovation already absorbed.
pub const HISTORY: usize = 4;

// Offsets of the error-state blocks.
pub const IR: usize = 0;
pub const ITH: usize = 3;
pub const IV: usize = 6;
pub const IW: usize = 9;
pub const IFI: usize = 12;
pub const IFD: usize = 15;
pub const ITD: usize = 18;
pub const IBG: usize = 21;
pub const IBA: usize = 24;

/// The nominal state.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct State {
    pub r: V3,
    pub q: Quat,
    pub v: V3,
    pub w: V3,
    pub f_i: V3,
    pub f_d: V3,
    pub tau_d: V3,
    /// Gyro bias (rad/s) and accelerometer bias (m/s²), IMU frame (= body).
    pub b_g: V3,
    pub b_a: V3,
}

impl State {
    /// x ⊞ δx.
    pub fn plus(&self, d: &ErrVec) -> State {
        self.plus_turned(d, &exp_q(&V3::new(d[ITH], d[ITH + 1], d[ITH + 2])))
    }

    /// [`Self::plus`] with the attitude part's exp(δθ) given: an update applies one δx to the
    /// state and to each of its history's, one exp for all.
    fn plus_turned(&self, d: &ErrVec, dq: &Quat) -> State {
        let b = |i: usize| V3::new(d[i], d[i + 1], d[i + 2]);
        State {
            r: self.r + b(IR),
            q: self.q * dq,
            v: self.v + b(IV),
            w: self.w + b(IW),
            f_i: self.f_i + b(IFI),
            f_d: self.f_d + b(IFD),
            tau_d: self.tau_d + b(ITD),
            b_g: self.b_g + b(IBG),
            b_a: self.b_a + b(IBA),
        }
    }

    /// x ⊟ y: the error δx with y ⊞ δx = x.
    pub fn minus(&self, y: &State) -> ErrVec {
        let mut d = ErrVec::zeros();
        let mut put = |i: usize, v: V3| d.fixed_rows_mut::<3>(i).copy_from(&v);
        put(IR, self.r - y.r);
        put(ITH, (y.q.inverse() * self.q).scaled_axis());
        put(IV, self.v - y.v);
        put(IW, self.w - y.w);
        put(IFI, self.f_i - y.f_i);
        put(IFD, self.f_d - y.f_d);
        put(ITD, self.tau_d - y.tau_d);
        put(IBG, self.b_g - y.b_g);
        put(IBA, self.b_a - y.b_a);
        d
    }
}

/// The nominal model the filter predicts with.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct EkfModel {
    pub mass_kg: f64,
    /// Inertia about the COG.
    pub inertia: M3,
    pub cog_b: V3,
    /// Tool tip r_E (eq. 49) and FT origin, body frame.
    pub tip_b: V3,
    pub ft_pos_b: V3,
}

/// Noise densities and initial uncertainty (`deploy/params/ekf.toml`, documented there).
#[derive(Debug, Clone, PartialEq, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct EkfNoise {
    pub thrust_n: f64,
    pub torque_nm: f64,
    pub f_i_rw: f64,
    pub f_d_rw: f64,
    pub tau_d_rw: f64,
    /// The IMU biases' random walks (rad/s and m/s² per √s): the drift the plant's sensors
    /// have (`sensors.toml`), which the filter must follow.
    pub gyro_bias_rw: f64,
    pub accel_bias_rw: f64,
    pub pos_m: f64,
    pub att_rad: f64,
    pub vel_mps: f64,
    pub gyro_radps: f64,
    /// Accelerometer noise (m/s²); 0 leaves the accelerometer out (the paper's set).
    pub accel_mps2: f64,
    pub ft_force_n: f64,
    pub ft_torque_nm: f64,
    pub init_pos_m: f64,
    pub init_att_rad: f64,
    pub init_vel_mps: f64,
    pub init_rate_radps: f64,
    pub init_force_n: f64,
    pub init_torque_nm: f64,
    /// The biases' initial uncertainty (their power-on spread; the filter starts at zero).
    pub init_gyro_bias_radps: f64,
    pub init_accel_bias_mps2: f64,
    /// Chi-square gates on the normalised innovation (per update, its own dimension).
    pub gate_motion: f64,
    pub gate_ft: f64,
}

/// Why a measurement was not used.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum UpdateRejection {
    NonFinite,
    /// Stamped before the oldest stored prediction.
    TooOld,
    /// Failed the chi-square gate.
    Gated,
    /// The innovation covariance was not invertible (should not happen with R > 0).
    Singular,
}

/// Counts of used and rejected measurements, and NIS statistics.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct EkfStats {
    pub updates: u64,
    pub non_finite: u64,
    pub too_old: u64,
    pub gated: u64,
    /// Sum of NIS / dimension over accepted updates (mean ≈ 1 when consistent).
    pub nis_per_dof_sum: f64,
}

impl EkfStats {
    pub fn rejected(&self) -> u64 {
        self.non_finite + self.too_old + self.gated
    }
}

#[derive(Debug, Clone, Copy)]
struct Past {
    t_ns: u64,
    x: State,
}

/// The filter.
#[derive(Debug, Clone)]
pub struct Ekf {
    pub x: State,
    pub p: Cov,
    pub t_ns: u64,
    pub model: EkfModel,
    pub noise: EkfNoise,
    pub stats: EkfStats,
    history: [Option<Past>; HISTORY],
    head: usize,
}

/// Exp of a rotation vector as a unit quaternion. Below 0.01 rad (every filter correction and
/// prediction step) a series exact to round-off replaces sin, cos and the normalisation.
fn exp_q(v: &V3) -> Quat {
    let t2 = v.norm_squared();
    if t2 < 1e-4 {
        let c = 1.0 - t2 / 8.0 + t2 * t2 / 384.0;
        let s = 0.5 - t2 / 48.0 + t2 * t2 / 3840.0;
        Quat::new_unchecked(nalgebra::Quaternion::new(c, v.x * s, v.y * s, v.z * s))
    } else {
        Quat::from_scaled_axis(*v)
    }
}

/// P ← (P + Pᵀ)/2 in place.
fn symmetrise(p: &mut Cov) {
    for i in 0..N {
        for j in (i + 1)..N {
            let m = 0.5 * (p[(i, j)] + p[(j, i)]);
            p[(i, j)] = m;
            p[(j, i)] = m;
        }
    }
}

fn jr(phi: &V3) -> M3 {
    // Right Jacobian of SO(3).
    let th = phi.norm();
    let k = skew(phi);
    if th < 1e-6 {
        return M3::identity() - k * 0.5 + k * k / 6.0;
    }
    M3::identity() - k * ((1.0 - th.cos()) / (th * th)) + k * k * ((th - th.sin()) / (th * th * th))
}

impl Ekf {
    /// Starts from a first pose and body rate, with no interaction and no disturbance (the
    /// paper's initialisation assumption).
    pub fn new(t_ns: u64, r: V3, q: Quat, w: V3, model: EkfModel, noise: EkfNoise) -> Self {
        let x = State { r, q, v: V3::zeros(), w, f_i: V3::zeros(), f_d: V3::zeros(), tau_d: V3::zeros(), b_g: V3::zeros(), b_a: V3::zeros() };
        let mut d = ErrVec::zeros();
        let n = &noise;
        for (i, s) in [
            (IR, n.init_pos_m),
            (ITH, n.init_att_rad),
            (IV, n.init_vel_mps),
            (IW, n.init_rate_radps),
            (IFI, n.init_force_n),
            (IFD, n.init_force_n),
            (ITD, n.init_torque_nm),
            (IBG, n.init_gyro_bias_radps),
            (IBA, n.init_accel_bias_mps2),
        ] {
            for k in 0..3 {
                d[i + k] = s * s;
            }
        }
        let mut e = Self { x, p: Cov::from_diagonal(&d), t_ns, model, noise, stats: EkfStats::default(), history: [None; HISTORY], head: 0 };
        e.remember();
        e
    }

    fn remember(&mut self) {
        self.head = (self.head + 1) % HISTORY;
        self.history[self.head] = Some(Past { t_ns: self.t_ns, x: self.x });
    }

    /// The stored estimate nearest a stamp, or None when the stamp predates them all (by
    /// more than half a period).
    fn past(&self, t_ns: u64) -> Option<State> {
        let mut best: Option<Past> = None;
        let mut oldest = u64::MAX;
        for p in self.history.iter().flatten() {
            oldest = oldest.min(p.t_ns);
            if best.is_none_or(|b| p.t_ns.abs_diff(t_ns) < b.t_ns.abs_diff(t_ns)) {
                best = Some(*p);
            }
        }
        let period = self.history.iter().flatten().map(|p| self.t_ns - p.t_ns).filter(|d| *d > 0).min().unwrap_or(0);
        if t_ns + period / 2 < oldest {
            return None;
        }
        best.map(|p| p.x)
    }

    /// The continuous dynamics' accelerations for a state and input.
    fn accel(&self, x: &State, u: &Wrench) -> (V3, V3) {
        let m = &self.model;
        let f_act = V3::new(u[0], u[1], u[2]);
        let t_act = V3::new(u[3], u[4], u[5]);
        let a = (x.q * (f_act + x.f_i) + x.f_d) / m.mass_kg + omav_models::math::g_w();
        let iw = m.inertia * x.w;
        let tau = t_act - m.cog_b.cross(&f_act) + (m.tip_b - m.cog_b).cross(&x.f_i) + x.tau_d - x.w.cross(&iw);
        let inv = m.inertia.try_inverse().unwrap_or_else(M3::identity);
        (a, inv * tau)
    }

    /// The discrete process model: one step of `dt` with input wrench `u` (body, about the
    /// body origin).
    pub fn propagate(&self, x: &State, u: &Wrench, dt: f64) -> State {
        let (a, alpha) = self.accel(x, u);
        State { r: x.r + x.v * dt, q: x.q * exp_q(&(x.w * dt)), v: x.v + a * dt, w: x.w + alpha * dt, ..*x }
    }

    /// The transition F = I + Σ blocks: each (row, column, 3×3 block) of F − I. Nine blocks
    /// instead of a dense 21×21 product keep the covariance prediction cheap.
    pub fn transition_blocks(&self, x: &State, u: &Wrench, dt: f64) -> [(usize, usize, M3); 9] {
        let m = &self.model;
        let rot = *x.q.to_rotation_matrix().matrix();
        let f_act = V3::new(u[0], u[1], u[2]);
        let inv = m.inertia.try_inverse().unwrap_or_else(M3::identity);
        let phi = x.w * dt;
        let iw = m.inertia * x.w;
        [
            (IR, IV, M3::identity() * dt),
            (IV, ITH, -rot * skew(&(f_act + x.f_i)) * (dt / m.mass_kg)),
            (IV, IFI, rot * (dt / m.mass_kg)),
            (IV, IFD, M3::identity() * (dt / m.mass_kg)),
            (ITH, ITH, Quat::from_scaled_axis(phi).to_rotation_matrix().matrix().transpose() - M3::identity()),
            (ITH, IW, jr(&phi) * dt),
            (IW, IW, -inv * (skew(&x.w) * m.inertia - skew(&iw)) * dt),
            (IW, IFI, inv * skew(&(m.tip_b - m.cog_b)) * dt),
            (IW, ITD, inv * dt),
        ]
    }

    /// ∂(propagate(x ⊞ δ) ⊟ propagate(x))/∂δ at δ = 0: the exact Jacobian of [`propagate`].
    pub fn transition(&self, x: &State, u: &Wrench, dt: f64) -> Cov {
        let mut f = Cov::identity();
        for (r, c, b) in self.transition_blocks(x, u, dt) {
            let mut v = f.fixed_view_mut::<3, 3>(r, c);
            v += b;
        }
        f
    }

    /// Discrete process noise for a step of `dt` (densities × dt), added to P where it is
    /// nonzero (two 3×3 blocks and five diagonals of the 27×27).
    fn add_process_noise(&mut self, dt: f64) {
        let m = &self.model;
        let n = &self.noise;
        // At the state before the step, as the transition's Jacobian is.
        let rot = *self.x.q.to_rotation_matrix().matrix();
        let inv = m.inertia.try_inverse().unwrap_or_else(M3::identity);
        // Thrust noise in the body frame enters δv through R/m; torque noise δω through I⁻¹.
        let gv = rot / m.mass_kg;
        let p = &mut self.p;
        let mut v = p.fixed_view_mut::<3, 3>(IV, IV);
        v += gv * gv.transpose() * (n.thrust_n.powi(2) * dt);
        let mut w = p.fixed_view_mut::<3, 3>(IW, IW);
        w += inv * inv.transpose() * (n.torque_nm.powi(2) * dt);
        for k in 0..3 {
            p[(IFI + k, IFI + k)] += n.f_i_rw.powi(2) * dt;
            p[(IFD + k, IFD + k)] += n.f_d_rw.powi(2) * dt;
            p[(ITD + k, ITD + k)] += n.tau_d_rw.powi(2) * dt;
            p[(IBG + k, IBG + k)] += n.gyro_bias_rw.powi(2) * dt;
            p[(IBA + k, IBA + k)] += n.accel_bias_rw.powi(2) * dt;
        }
    }

    /// Predicts to `t_ns` with the input wrench `u` held (eq. 64–65).
    pub fn predict(&mut self, t_ns: u64, u: &Wrench) {
        if t_ns <= self.t_ns {
            return;
        }
        let dt = (t_ns - self.t_ns) as f64 * 1e-9;
        let g = self.transition_blocks(&self.x, u, dt);
        // F P Fᵀ with F = I + G, G's 3×3 blocks b at (r, c), on whole columns of the
        // column-major P (contiguous, so each block's product vectorises): B = P Fᵀ adds
        // P[:, c] bᵀ to B[:, r]; Bᵀ = F P (P symmetric); F P Fᵀ = (F P) Fᵀ the same way.
        let mut pf = self.p;
        for (r, c, b) in &g {
            pf.fixed_columns_mut::<3>(*r).gemm(1.0, &self.p.fixed_columns::<3>(*c), &b.transpose(), 1.0);
        }
        let fp = pf.transpose();
        self.p = fp;
        for (r, c, b) in &g {
            self.p.fixed_columns_mut::<3>(*r).gemm(1.0, &fp.fixed_columns::<3>(*c), &b.transpose(), 1.0);
        }
        self.add_process_noise(dt);
        symmetrise(&mut self.p);
        self.x = self.propagate(&self.x, u, dt);
        self.t_ns = t_ns;
        self.remember();
    }

    /// The update for a measurement whose Jacobian is nonzero only in the 3 error-state
    /// columns from `col`: H = [0 … B … 0] with B (M×3). Every measurement of this filter has
    /// that shape (pose is applied as position, then attitude), so HP is B times three rows of
    /// P and the whole update costs O(N² M).
    /// `r` is the measurement covariance; `extra_nis` and `extra_dof` add a part of the
    /// normalised innovation that carries no information on the state (see [`Ekf::update_ft`])
    /// to the gate and the statistics.
    #[allow(clippy::too_many_arguments)]
    fn update<const M: usize>(&mut self, y: &SVector<f64, M>, col: usize, b: &SMatrix<f64, M, 3>, r: &SMatrix<f64, M, M>, gate: f64, extra_nis: f64, extra_dof: usize) -> Result<f64, UpdateRejection> {
        self.update_blocks(y, &[(col, *b)], r, gate, extra_nis, extra_dof)
    }

    /// The update for H made of 3-column blocks: H = Σ [0 … B_j (at column c_j) … 0].
    #[allow(clippy::too_many_arguments)]
    fn update_blocks<const M: usize>(
        &mut self,
        y: &SVector<f64, M>,
        blocks: &[(usize, SMatrix<f64, M, 3>)],
        r: &SMatrix<f64, M, M>,
        gate: f64,
        extra_nis: f64,
        extra_dof: usize,
    ) -> Result<f64, UpdateRejection> {
        if !y.iter().all(|v| v.is_finite()) || !extra_nis.is_finite() {
            self.stats.non_finite += 1;
            return Err(UpdateRejection::NonFinite);
        }
        let mut hp = SMatrix::<f64, M, N>::zeros(); // H P
        for (c, b) in blocks {
            hp.gemm(1.0, b, &self.p.fixed_rows::<3>(*c), 1.0);
        }
        let mut s = *r; // H P Hᵀ + R
        for (c, b) in blocks {
            s.gemm(1.0, &hp.fixed_columns::<3>(*c), &b.transpose(), 1.0);
        }
        let s_inv = s.try_inverse().ok_or(UpdateRejection::Singular)?;
        let nis = (y.transpose() * s_inv * y)[(0, 0)] + extra_nis;
        if !(nis <= gate) {
            self.stats.gated += 1;
            return Err(UpdateRejection::Gated);
        }
        let k = hp.transpose() * s_inv; // P Hᵀ S⁻¹ (P symmetric)
        let dx = k * y;
        let dq = exp_q(&V3::new(dx[ITH], dx[ITH + 1], dx[ITH + 2]));
        self.x = self.x.plus_turned(&dx, &dq);
        for p in self.history.iter_mut().flatten() {
            p.x = p.x.plus_turned(&dx, &dq);
        }
        // With this optimal gain the Joseph form (I − KH)P(I − KH)ᵀ + KRKᵀ equals P − K HP
        // exactly (K S Kᵀ = K HP). Positive definiteness is checked by the tests over long
        // runs.
        // K HP = HPᵀ S⁻¹ HP is symmetric: form its upper triangle only and mirror it, which
        // halves the work and keeps P exactly symmetric. (Column-wise sweeps of the
        // column-major P, summed in registers or axpy'd per measurement row, measured slower
        // in `cargo bench -p omav-estimation --bench ekf_step`: 9.2 and 7.7 µs against 7.1.)
        for i in 0..N {
            for j in i..N {
                let mut acc = 0.0;
                for m in 0..M {
                    acc += k[(i, m)] * hp[(m, j)];
                }
                let v = self.p[(i, j)] - acc;
                self.p[(i, j)] = v;
                self.p[(j, i)] = v;
            }
        }
        self.stats.updates += 1;
        self.stats.nis_per_dof_sum += nis / (M + extra_dof) as f64;
        Ok(nis)
    }

    /// The state a measurement stamped at `stamp_ns` is compared with (the time rule).
    fn reference_state(&mut self, stamp_ns: u64, u: &Wrench) -> Result<State, UpdateRejection> {
        if stamp_ns > self.t_ns {
            self.predict(stamp_ns, u);
            return Ok(self.x);
        }
        match self.past(stamp_ns) {
            Some(x) => Ok(x),
            None => {
                self.stats.too_old += 1;
                Err(UpdateRejection::TooOld)
            }
        }
    }

    /// Mocap pose (eq. 54–55): position and attitude.
    pub fn update_pose(&mut self, stamp_ns: u64, r: &V3, q: &Quat, u: &Wrench) -> Result<f64, UpdateRejection> {
        let xr = self.reference_state(stamp_ns, u)?;
        let n = &self.noise;
        let (sp, sa, g) = (M3::identity() * n.pos_m.powi(2), M3::identity() * n.att_rad.powi(2), n.gate_motion);
        // Position and attitude noises are independent: two sequential 3-D updates equal the
        // joint 6-D one. The attitude residual is taken after the position update moved the
        // stored estimates.
        let nis_p = self.update(&(r - xr.r), IR, &M3::identity(), &sp, g, 0.0, 0)?;
        let xa = self.past(stamp_ns).unwrap_or(self.x);
        let nis_a = self.update(&(xa.q.inverse() * q).scaled_axis(), ITH, &M3::identity(), &sa, g, 0.0, 0)?;
        Ok(nis_p + nis_a)
    }

    /// Mocap velocity (eq. 56).
    pub fn update_velocity(&mut self, stamp_ns: u64, v: &V3, u: &Wrench) -> Result<f64, UpdateRejection> {
        let xr = self.reference_state(stamp_ns, u)?;
        let s = M3::identity() * self.noise.vel_mps.powi(2);
        let g = self.noise.gate_motion;
        self.update(&(v - xr.v), IV, &M3::identity(), &s, g, 0.0, 0)
    }

    /// Gyro body rate (eq. 57, with the gyro's bias: h = ω + b_g).
    pub fn update_gyro(&mut self, stamp_ns: u64, w: &V3, u: &Wrench) -> Result<f64, UpdateRejection> {
        let xr = self.reference_state(stamp_ns, u)?;
        let s = M3::identity() * self.noise.gyro_radps.powi(2);
        let g = self.noise.gate_motion;
        self.update_blocks(&(w - xr.w - xr.b_g), &[(IW, M3::identity()), (IBG, M3::identity())], &s, g, 0.0, 0)
    }

    /// The accelerometer's model (an extension of eq. 53, see docs/estimation.md): the
    /// specific force at the body origin plus the sensor's bias,
    /// h = (f_act + f_i + R_WBᵀ f_d) / m + b_a, body frame.
    pub fn accel_model(&self, x: &State, u: &Wrench) -> V3 {
        (V3::new(u[0], u[1], u[2]) + x.f_i + x.q.inverse() * x.f_d) / self.model.mass_kg + x.b_a
    }

    /// Its Jacobian blocks: δθ → [R_WBᵀ f_d]× / m, δf_i → I / m, δf_d → R_WBᵀ / m, δb_a → I.
    pub fn accel_blocks(&self, x: &State) -> [(usize, M3); 4] {
        let m = self.model.mass_kg;
        let rt = *x.q.inverse().to_rotation_matrix().matrix();
        [(ITH, skew(&(rt * x.f_d)) / m), (IFI, M3::identity() / m), (IFD, rt / m), (IBA, M3::identity())]
    }

    /// Accelerometer specific force (body frame, m/s²). Off unless `accel_mps2` > 0. Its
    /// bias b_a is told from f_d only through the dynamics (the mocap sees f_d, not b_a), so
    /// it is found slowly: 30 s of hover take it to 85 % (the unit test below).
    pub fn update_accel(&mut self, stamp_ns: u64, s_b: &V3, u: &Wrench) -> Result<f64, UpdateRejection> {
        let xr = self.reference_state(stamp_ns, u)?;
        let y = s_b - self.accel_model(&xr, u);
        let r = M3::identity() * self.noise.accel_mps2.powi(2);
        let g = self.noise.gate_motion;
        let blocks = self.accel_blocks(&xr);
        self.update_blocks(&y, &blocks, &r, g, 0.0, 0)
    }

    /// The FT measurement model h(x) = [f_i, (r_E − p_FT) × f_i] (eq. 60).
    pub fn ft_model(&self, x: &State) -> SVector<f64, 6> {
        let lever = self.model.tip_b - self.model.ft_pos_b;
        let t = lever.cross(&x.f_i);
        SVector::<f64, 6>::from_column_slice(&[x.f_i.x, x.f_i.y, x.f_i.z, t.x, t.y, t.z])
    }

    /// The nonzero block of the FT Jacobian (columns of δf_i): [I; [r_E − p_FT]×].
    pub fn ft_block(&self) -> SMatrix<f64, 6, 3> {
        let lever = self.model.tip_b - self.model.ft_pos_b;
        let mut b = SMatrix::<f64, 6, 3>::zeros();
        b.fixed_view_mut::<3, 3>(0, 0).copy_from(&M3::identity());
        b.fixed_view_mut::<3, 3>(3, 0).copy_from(&skew(&lever));
        b
    }

    /// The full FT Jacobian (6×21), for tests.
    pub fn ft_jacobian(&self) -> SMatrix<f64, 6, N> {
        let mut h = SMatrix::<f64, 6, N>::zeros();
        h.fixed_view_mut::<6, 3>(0, IFI).copy_from(&self.ft_block());
        h
    }

    /// The pre-compensated FT wrench (eq. 58–60): bias, arm gravity and inertia removed.
    ///
    /// The six readings depend on the state only through f_i (z = B f_i + ν, B = [I; [l]×]),
    /// so they are first reduced to their sufficient statistic, the weighted least-squares
    /// force f̂ = W⁻¹ Bᵀ R⁻¹ z with covariance W⁻¹, W = Bᵀ R⁻¹ B: a 3-D update that gives
    /// exactly the 6-D update's state and covariance at half the cost. The part of z that B
    /// cannot explain, (z − B f̂)ᵀ R⁻¹ (z − B f̂), still counts in the gate and the NIS.
    pub fn update_ft(&mut self, stamp_ns: u64, z: &Wrench, u: &Wrench) -> Result<f64, UpdateRejection> {
        let xr = self.reference_state(stamp_ns, u)?;
        let n = &self.noise;
        let (wf, wt) = (1.0 / n.ft_force_n.powi(2), 1.0 / n.ft_torque_nm.powi(2));
        let l = skew(&(self.model.tip_b - self.model.ft_pos_b));
        let zf = V3::new(z[0], z[1], z[2]);
        let zt = V3::new(z[3], z[4], z[5]);
        let w = M3::identity() * wf + l.transpose() * l * wt;
        let cov = w.try_inverse().ok_or(UpdateRejection::Singular)?;
        let f_hat = cov * (zf * wf + l.transpose() * zt * wt);
        let perp = (zf - f_hat).norm_squared() * wf + (zt - l * f_hat).norm_squared() * wt;
        let g = self.noise.gate_ft;
        self.update(&(f_hat - xr.f_i), IFI, &M3::identity(), &cov, g, perp, 3)
    }

    /// The stored estimates, for corrections applied outside an update.
    pub fn history_mut(&mut self) -> impl Iterator<Item = &mut State> {
        self.history.iter_mut().flatten().map(|p| &mut p.x)
    }

    /// Holds f_i at its prior (zero, the initial covariance, uncorrelated), in the state and
    /// its history: before the FT sensor's first sample nothing observes the interaction
    /// force apart from the disturbance, and what the accelerometer feels on the legs would
    /// otherwise be booked as one.
    pub fn hold_interaction_prior(&mut self) {
        self.x.f_i = V3::zeros();
        for p in self.history_mut() {
            p.f_i = V3::zeros();
        }
        let s2 = self.noise.init_force_n.powi(2);
        for k in 0..3 {
            for j in 0..N {
                self.p[(IFI + k, j)] = 0.0;
                self.p[(j, IFI + k)] = 0.0;
            }
            self.p[(IFI + k, IFI + k)] = s2;
        }
    }

    /// Inflates the covariance (a sensor lost: the estimate is trusted less as it ages).
    pub fn inflate(&mut self, factor: f64) {
        self.p *= factor;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn noise() -> EkfNoise {
        let text = std::fs::read_to_string(concat!(env!("CARGO_MANIFEST_DIR"), "/../../deploy/params/ekf.toml")).unwrap();
        let p: crate::EstimationParams = omav_models::params::parse_toml(&text, std::path::Path::new("ekf.toml")).unwrap();
        p.ekf
    }

    fn model() -> EkfModel {
        EkfModel {
            mass_kg: 4.34,
            inertia: M3::new(0.08, 0.001, -0.002, 0.001, 0.09, 0.003, -0.002, 0.003, 0.16),
            cog_b: V3::new(0.014, -0.003, 0.002),
            tip_b: V3::new(0.555, 0.0, 0.0),
            ft_pos_b: V3::new(0.16, 0.0, 0.0),
        }
    }

    fn state() -> State {
        State {
            r: V3::new(0.3, -0.2, 1.1),
            q: Quat::from_euler_angles(0.2, -0.3, 0.7),
            v: V3::new(0.4, 0.1, -0.2),
            w: V3::new(0.8, -0.5, 1.2),
            f_i: V3::new(-3.0, 0.5, 0.2),
            f_d: V3::new(1.0, -2.0, 0.7),
            tau_d: V3::new(0.1, 0.05, -0.2),
            b_g: V3::new(0.003, -0.002, 0.001),
            b_a: V3::new(-0.05, 0.08, 0.02),
        }
    }

    fn rel_err<const R: usize, const C: usize>(a: &SMatrix<f64, R, C>, b: &SMatrix<f64, R, C>) -> f64 {
        (a - b).amax() / b.amax()
    }

    #[test]
    fn series_exp_matches_the_exact_one() {
        for v in [V3::new(1e-3, -2e-3, 5e-4), V3::new(0.007, 0.0, -0.007), V3::new(1e-9, 0.0, 0.0)] {
            let a = exp_q(&v);
            let b = Quat::from_scaled_axis(v);
            assert!((a.coords - b.coords).norm() < 1e-15, "{v:?}");
            assert!((a.norm() - 1.0).abs() < 1e-15);
        }
    }

    #[test]
    fn process_jacobian_matches_central_differences() {
        let e = Ekf::new(0, V3::zeros(), Quat::identity(), V3::zeros(), model(), noise());
        let x = state();
        let u = Wrench::new(1.0, -0.5, 43.0, 0.2, -0.1, 0.05);
        for dt in [0.005, 0.02] {
            let f = e.transition(&x, &u, dt);
            let x1 = e.propagate(&x, &u, dt);
            let h = 1e-6;
            let mut num = Cov::zeros();
            for j in 0..N {
                let mut d = ErrVec::zeros();
                d[j] = h;
                let p = e.propagate(&x.plus(&d), &u, dt).minus(&x1);
                let m = e.propagate(&x.plus(&-d), &u, dt).minus(&x1);
                num.set_column(j, &((p - m) / (2.0 * h)));
            }
            let r = rel_err(&f, &num);
            assert!(r < 1e-6, "dt {dt}: relative error {r}");
        }
    }

    #[test]
    fn measurement_jacobians_match_central_differences() {
        let e = Ekf::new(0, V3::zeros(), Quat::identity(), V3::zeros(), model(), noise());
        let x = state();
        let h = 1e-6;
        // FT: h(x) = [f_i, lever × f_i].
        let hf = e.ft_jacobian();
        let mut num = SMatrix::<f64, 6, N>::zeros();
        for j in 0..N {
            let mut d = ErrVec::zeros();
            d[j] = h;
            num.set_column(j, &((e.ft_model(&x.plus(&d)) - e.ft_model(&x.plus(&-d))) / (2.0 * h)));
        }
        assert!(rel_err(&hf, &num) < 1e-6);
        // Pose: the residual Log(q̂⁻¹ q) of a perturbed state, against H = [I, I].
        let mut num = SMatrix::<f64, 6, N>::zeros();
        let pose = |s: &State| {
            let a = (x.q.inverse() * s.q).scaled_axis();
            SVector::<f64, 6>::from_column_slice(&[s.r.x, s.r.y, s.r.z, a.x, a.y, a.z])
        };
        for j in 0..N {
            let mut d = ErrVec::zeros();
            d[j] = h;
            num.set_column(j, &((pose(&x.plus(&d)) - pose(&x.plus(&-d))) / (2.0 * h)));
        }
        let mut hp = SMatrix::<f64, 6, N>::zeros();
        hp.fixed_view_mut::<3, 3>(0, IR).copy_from(&M3::identity());
        hp.fixed_view_mut::<3, 3>(3, ITH).copy_from(&M3::identity());
        assert!(rel_err(&hp, &num) < 1e-6);
        // Gyro: h(x) = ω + b_g, against H = [I at δω, I at δb_g].
        let mut num = SMatrix::<f64, 3, N>::zeros();
        for j in 0..N {
            let mut d = ErrVec::zeros();
            d[j] = h;
            let (a, b) = (x.plus(&d), x.plus(&-d));
            num.set_column(j, &((a.w + a.b_g - b.w - b.b_g) / (2.0 * h)));
        }
        let mut hg = SMatrix::<f64, 3, N>::zeros();
        hg.fixed_view_mut::<3, 3>(0, IW).copy_from(&M3::identity());
        hg.fixed_view_mut::<3, 3>(0, IBG).copy_from(&M3::identity());
        assert!(rel_err(&hg, &num) < 1e-6);
    }

    #[test]
    fn accelerometer_jacobian_matches_central_differences() {
        let e = Ekf::new(0, V3::zeros(), Quat::identity(), V3::zeros(), model(), noise());
        let x = state();
        let u = Wrench::new(1.0, -0.5, 43.0, 0.2, -0.1, 0.05);
        let mut h = SMatrix::<f64, 3, N>::zeros();
        for (c, b) in e.accel_blocks(&x) {
            h.fixed_view_mut::<3, 3>(0, c).copy_from(&b);
        }
        let d = 1e-6;
        let mut num = SMatrix::<f64, 3, N>::zeros();
        for j in 0..N {
            let mut dx = ErrVec::zeros();
            dx[j] = d;
            num.set_column(j, &((e.accel_model(&x.plus(&dx), &u) - e.accel_model(&x.plus(&-dx), &u)) / (2.0 * d)));
        }
        assert!(rel_err(&h, &num) < 1e-6, "{}", rel_err(&h, &num));
    }

    /// Issue 15 point 4: hovering, a gyro that reads a bias against a mocap that sees no
    /// rotation: booked as the gyro's bias within seconds, not as a rate. An accelerometer
    /// that reads a bias (at its 1 mg prior) against a hover the mocap holds still: the mocap
    /// sees f_d, not b_a, so in 30 s the filter moves b_a only a few per cent of the way
    /// (5.6 % when written) and the rest shows as f_d, m b_a at most; b_a is never pushed away.
    #[test]
    fn the_imu_biases_are_found_and_not_booked_as_motion_or_disturbance() {
        let m = model();
        let q0 = Quat::from_euler_angles(0.02, -0.01, 0.3);
        let mut e = Ekf::new(0, V3::new(0.0, 0.0, 1.0), q0, V3::zeros(), m, noise());
        // The thrust that holds the tilted vehicle still: m g up, in body axes.
        let spec = -(q0.inverse() * omav_models::math::g_w());
        let up = spec * m.mass_kg;
        let hover = Wrench::new(up.x, up.y, up.z, 0.0, 0.0, 0.0);
        let (bg, ba) = (V3::new(0.004, -0.003, 0.002), V3::new(0.008, -0.012, 0.005));
        let mut t = 0;
        for k in 0..6000u64 {
            t += 5_000_000;
            e.predict(t, &hover);
            e.update_gyro(t, &bg, &hover).unwrap();
            e.update_accel(t, &(spec + ba), &hover).unwrap();
            e.update_ft(t, &Wrench::zeros(), &hover).unwrap();
            if k % 2 == 0 {
                e.update_pose(t, &V3::new(0.0, 0.0, 1.0), &q0, &hover).unwrap();
                e.update_velocity(t, &V3::zeros(), &hover).unwrap();
            }
        }
        assert!((e.x.b_g - bg).norm() < 2e-4, "gyro bias {:?} against {bg:?}", e.x.b_g);
        let found = 1.0 - (e.x.b_a - ba).norm() / ba.norm();
        assert!(found > 0.0 && found < 1.0, "accelerometer bias {:?} against {ba:?}", e.x.b_a);
        assert!(e.x.w.norm() < 2e-4, "no rate: {:?}", e.x.w);
        // What of b_a is not found shows as f_d (m times it), and never as f_i.
        assert!(e.x.f_d.norm() < 1.05 * m.mass_kg * ba.norm() && e.x.f_i.norm() < 0.01, "no force: {:?} {:?}", e.x.f_d, e.x.f_i);
    }

    #[test]
    fn reduced_ft_update_equals_the_full_six_dimensional_one() {
        let mut e = Ekf::new(0, V3::new(0.0, 0.0, 1.0), Quat::identity(), V3::zeros(), model(), noise());
        let u = Wrench::new(0.0, 0.0, 42.0, 0.0, 0.0, 0.0);
        e.predict(5_000_000, &u);
        let _ = e.update_gyro(5_000_000, &V3::new(0.01, 0.0, 0.0), &u);
        let (x0, p0) = (e.x, e.p);
        let z = Wrench::new(-3.0, 0.4, 0.1, 0.01, -0.05, 0.02);
        // The textbook 6-D update with the dense Jacobian.
        let h = e.ft_jacobian();
        let n = &e.noise;
        let r = SMatrix::<f64, 6, 6>::from_diagonal(&SVector::<f64, 6>::from_column_slice(&[
            n.ft_force_n.powi(2),
            n.ft_force_n.powi(2),
            n.ft_force_n.powi(2),
            n.ft_torque_nm.powi(2),
            n.ft_torque_nm.powi(2),
            n.ft_torque_nm.powi(2),
        ]));
        let s = h * p0 * h.transpose() + r;
        let k = p0 * h.transpose() * s.try_inverse().unwrap();
        let y = z - e.ft_model(&x0);
        let x1 = x0.plus(&(k * y));
        let p1 = (Cov::identity() - k * h) * p0;
        let nis6 = (y.transpose() * s.try_inverse().unwrap() * y)[(0, 0)];
        let nis = e.update_ft(5_000_000, &z, &u).unwrap();
        assert!((e.x.f_i - x1.f_i).norm() < 1e-10, "{:?} vs {:?}", e.x.f_i, x1.f_i);
        assert!(e.x.minus(&x1).norm() < 1e-10);
        assert!((e.p - p1).amax() / p1.amax() < 1e-9);
        assert!((nis - nis6).abs() < 1e-8 * nis6.max(1.0), "{nis} vs {nis6}");
    }

    #[test]
    fn covariance_stays_symmetric_positive_definite() {
        let mut e = Ekf::new(0, V3::new(0.0, 0.0, 1.0), Quat::identity(), V3::zeros(), model(), noise());
        let u = Wrench::new(0.0, 0.0, 4.34 * 9.81, 0.0, 0.0, 0.0);
        let mut t = 0;
        for k in 0..4000u64 {
            t += 5_000_000;
            e.predict(t, &u);
            let _ = e.update_gyro(t, &V3::zeros(), &u);
            let _ = e.update_ft(t, &Wrench::new(-2.0, 0.0, 0.0, 0.0, 0.0, 0.0), &u);
            if k % 2 == 0 {
                let _ = e.update_pose(t - 5_000_000, &V3::new(0.0, 0.0, 1.0), &Quat::identity(), &u);
                let _ = e.update_velocity(t, &V3::zeros(), &u);
            }
        }
        assert_eq!(e.p, e.p.transpose());
        let eig = e.p.symmetric_eigenvalues();
        assert!(eig.iter().all(|v| *v > 0.0), "{eig:?}");
        assert!((e.x.f_i.x + 2.0).abs() < 0.01);
    }

    #[test]
    fn non_finite_too_old_and_gated_are_counted() {
        let mut e = Ekf::new(1_000_000_000, V3::new(0.0, 0.0, 1.0), Quat::identity(), V3::zeros(), model(), noise());
        let u = Wrench::new(0.0, 0.0, 4.34 * 9.81, 0.0, 0.0, 0.0);
        assert_eq!(e.update_gyro(1_000_000_000, &V3::new(f64::NAN, 0.0, 0.0), &u), Err(UpdateRejection::NonFinite));
        for k in 1..20 {
            e.predict(1_000_000_000 + k * 5_000_000, &u);
        }
        assert_eq!(e.update_gyro(1_000_000_000, &V3::zeros(), &u), Err(UpdateRejection::TooOld));
        let t = e.t_ns;
        assert_eq!(e.update_pose(t, &V3::new(5.0, 0.0, 1.0), &Quat::identity(), &u), Err(UpdateRejection::Gated));
        assert_eq!((e.stats.non_finite, e.stats.too_old, e.stats.gated), (1, 1, 1));
        assert!(e.update_gyro(t, &V3::zeros(), &u).is_ok());
    }
}
