//! Typed parameters, loaded from TOML files under `deploy/params/`.
//!
//! Every struct has a `Default` holding the defaults of DESIGN.md §5, and a file must still
//! give every key: a missing key, an unknown key or an out-of-range value is a [`ParamError`]
//! that names the file and the dotted key. Nothing is silently defaulted from a file.

use serde::de::DeserializeOwned;
use serde::Deserialize;
use std::fmt;
use std::path::{Path, PathBuf};

/// A parameter or configuration file that could not be used.
#[derive(Debug, Clone, PartialEq)]
pub struct ParamError {
    /// The file, as given.
    pub file: PathBuf,
    /// The dotted key (`rotor.k_f`), or empty when the whole file is at fault.
    pub key: String,
    pub kind: ParamErrorKind,
}

/// What was wrong.
#[derive(Debug, Clone, PartialEq)]
pub enum ParamErrorKind {
    /// The file could not be read.
    Io(String),
    /// TOML syntax, a missing or unknown key, or a value of the wrong type.
    Parse(String),
    /// The value is outside its allowed range; the string says which range.
    OutOfRange(String),
}

impl fmt::Display for ParamError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let file = self.file.display();
        let at = if self.key.is_empty() { String::new() } else { format!(": key `{}`", self.key) };
        match &self.kind {
            ParamErrorKind::Io(e) => write!(f, "{file}: cannot read: {e}"),
            ParamErrorKind::Parse(e) => write!(f, "{file}{at}: {e}"),
            ParamErrorKind::OutOfRange(e) => write!(f, "{file}{at}: {e}"),
        }
    }
}

impl std::error::Error for ParamError {}

/// A range violation found by [`Check::check`]: the dotted key and what is allowed.
#[derive(Debug, Clone, PartialEq)]
pub struct KeyError {
    pub key: String,
    pub msg: String,
}

impl KeyError {
    /// Prefixes the key with the enclosing table's name.
    pub fn within(mut self, table: &str) -> Self {
        self.key = if self.key.is_empty() { table.to_string() } else { format!("{table}.{}", self.key) };
        self
    }
}

/// Range checks run once after parsing, before anything uses the values.
pub trait Check {
    fn check(&self) -> Result<(), KeyError>;
}

/// `v > 0` and finite.
pub fn positive(key: &str, v: f64) -> Result<(), KeyError> {
    if v.is_finite() && v > 0.0 {
        Ok(())
    } else {
        Err(KeyError { key: key.into(), msg: format!("must be a finite number > 0 (got {v})") })
    }
}

/// `lo <= v <= hi` and finite.
pub fn within(key: &str, v: f64, lo: f64, hi: f64) -> Result<(), KeyError> {
    if v.is_finite() && v >= lo && v <= hi {
        Ok(())
    } else {
        Err(KeyError { key: key.into(), msg: format!("must be within [{lo}, {hi}] (got {v})") })
    }
}

/// Every element finite and within `[lo, hi]`.
pub fn all_within(key: &str, v: &[f64], lo: f64, hi: f64) -> Result<(), KeyError> {
    for (i, x) in v.iter().enumerate() {
        within(&format!("{key}[{i}]"), *x, lo, hi)?;
    }
    Ok(())
}

/// Parses TOML text into `T` (reporting the dotted path of a bad key), then runs its checks.
pub fn parse_toml<T: DeserializeOwned + Check>(text: &str, file: &Path) -> Result<T, ParamError> {
    let de = toml::Deserializer::parse(text).map_err(|e| ParamError { file: file.to_path_buf(), key: String::new(), kind: ParamErrorKind::Parse(e.to_string().trim().to_string()) })?;
    let v: T = serde_path_to_error::deserialize(de).map_err(|e| {
        let path = e.path().to_string();
        ParamError { file: file.to_path_buf(), key: if path == "." { String::new() } else { path }, kind: ParamErrorKind::Parse(e.into_inner().message().trim().to_string()) }
    })?;
    v.check().map_err(|k| ParamError { file: file.to_path_buf(), key: k.key, kind: ParamErrorKind::OutOfRange(k.msg) })?;
    Ok(v)
}

/// Reads and parses a TOML file.
pub fn load_toml<T: DeserializeOwned + Check>(file: &Path) -> Result<T, ParamError> {
    let text = std::fs::read_to_string(file).map_err(|e| ParamError { file: file.to_path_buf(), key: String::new(), kind: ParamErrorKind::Io(e.to_string()) })?;
    parse_toml(&text, file)
}

// ---------------------------------------------------------------------------------------------
// The vehicle
// ---------------------------------------------------------------------------------------------

/// The airframe: everything but the FT sensor and the arm (DESIGN.md §5, ETH `omav.xacro`).
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct VehicleParams {
    pub body: BodyParams,
    pub rotor: RotorParams,
    pub tilt: TiltParams,
    pub geometry: GeometryParams,
}

#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct BodyParams {
    /// Core mass without tilt units and rotors (kg).
    pub core_mass_kg: f64,
    pub tilt_unit_mass_kg: f64,
    pub rotor_mass_kg: f64,
    /// Principal inertia of the airframe (core, tilt units, rotors) about its centre (kg m²).
    pub inertia_kg_m2: [f64; 3],
}

#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RotorParams {
    /// Thrust T = k_f ω² (N / (rad/s)²).
    pub k_f: f64,
    /// Drag torque = c T about the rotor axis, upper and lower rotor of a pair (m).
    pub drag_upper_m: f64,
    pub drag_lower_m: f64,
    pub max_speed_radps: f64,
    /// Idle speed while armed (rad/s).
    pub min_speed_radps: f64,
    /// First-order lag spinning up and down (s).
    pub tau_up_s: f64,
    pub tau_down_s: f64,
}

#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TiltParams {
    /// First-order servo time constant (s).
    pub tau_s: f64,
    /// Servo rate limit (rad/s; physical ≤ 8).
    pub max_rate_radps: f64,
    /// Mechanical range ±limit (rad).
    pub limit_rad: f64,
}

#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct GeometryParams {
    /// Distance from the body origin to each tilt unit (m).
    pub arm_length_m: f64,
    /// Angle of arm 0 from x_B about z_B; the others follow every 60° (deg).
    pub first_arm_angle_deg: f64,
    /// Coaxial rotors sit this far above and below the arm axis, along the thrust axis (m).
    pub rotor_offset_m: f64,
    /// Radius of a rotor disc, for collision checks (m).
    pub rotor_radius_m: f64,
    /// Radius of the sphere that stands for the core body, for collision checks (m).
    pub body_radius_m: f64,
    /// Landing-leg feet in the body frame (m): they rest on the ground; on a workpiece they
    /// are a collision.
    pub leg_feet_b_m: [[f64; 3]; 4],
}

impl Default for VehicleParams {
    fn default() -> Self {
        Self {
            body: BodyParams { core_mass_kg: 2.30, tilt_unit_mass_kg: 0.277, rotor_mass_kg: 0.0065, inertia_kg_m2: [0.0784, 0.0818, 0.1534] },
            rotor: RotorParams { k_f: 7.2e-6, drag_upper_m: 0.015, drag_lower_m: 0.005, max_speed_radps: 1700.0, min_speed_radps: 100.0, tau_up_s: 0.0125, tau_down_s: 0.025 },
            tilt: TiltParams { tau_s: 0.02, max_rate_radps: 8.0, limit_rad: 3.1 },
            geometry: GeometryParams {
                arm_length_m: 0.30,
                first_arm_angle_deg: 30.0,
                rotor_offset_m: 0.06,
                rotor_radius_m: 0.0635,
                body_radius_m: 0.10,
                leg_feet_b_m: [[0.15, 0.15, -0.20], [-0.15, 0.15, -0.20], [-0.15, -0.15, -0.20], [0.15, -0.15, -0.20]],
            },
        }
    }
}

impl VehicleParams {
    /// Airframe mass: core + 6 tilt units + 12 rotors (kg).
    pub fn airframe_mass_kg(&self) -> f64 {
        self.body.core_mass_kg + 6.0 * self.body.tilt_unit_mass_kg + 12.0 * self.body.rotor_mass_kg
    }
}

impl Check for VehicleParams {
    fn check(&self) -> Result<(), KeyError> {
        let b = &self.body;
        positive("core_mass_kg", b.core_mass_kg).map_err(|e| e.within("body"))?;
        within("tilt_unit_mass_kg", b.tilt_unit_mass_kg, 0.0, 10.0).map_err(|e| e.within("body"))?;
        within("rotor_mass_kg", b.rotor_mass_kg, 0.0, 1.0).map_err(|e| e.within("body"))?;
        all_within("inertia_kg_m2", &b.inertia_kg_m2, 1e-6, 100.0).map_err(|e| e.within("body"))?;
        let r = &self.rotor;
        let t = |e: KeyError| e.within("rotor");
        positive("k_f", r.k_f).map_err(t)?;
        within("drag_upper_m", r.drag_upper_m, 0.0, 1.0).map_err(t)?;
        within("drag_lower_m", r.drag_lower_m, 0.0, 1.0).map_err(t)?;
        positive("max_speed_radps", r.max_speed_radps).map_err(t)?;
        within("min_speed_radps", r.min_speed_radps, 0.0, r.max_speed_radps).map_err(t)?;
        positive("tau_up_s", r.tau_up_s).map_err(t)?;
        positive("tau_down_s", r.tau_down_s).map_err(t)?;
        let tl = |e: KeyError| e.within("tilt");
        positive("tau_s", self.tilt.tau_s).map_err(tl)?;
        within("max_rate_radps", self.tilt.max_rate_radps, 1e-3, 100.0).map_err(tl)?;
        within("limit_rad", self.tilt.limit_rad, 0.1, std::f64::consts::PI).map_err(tl)?;
        let g = &self.geometry;
        let gm = |e: KeyError| e.within("geometry");
        within("arm_length_m", g.arm_length_m, 0.01, 5.0).map_err(gm)?;
        within("first_arm_angle_deg", g.first_arm_angle_deg, -360.0, 360.0).map_err(gm)?;
        within("rotor_offset_m", g.rotor_offset_m, 0.0, 1.0).map_err(gm)?;
        within("rotor_radius_m", g.rotor_radius_m, 0.0, 1.0).map_err(gm)?;
        within("body_radius_m", g.body_radius_m, 0.0, 2.0).map_err(gm)?;
        for (i, f) in g.leg_feet_b_m.iter().enumerate() {
            all_within(&format!("leg_feet_b_m[{i}]"), f, -2.0, 2.0).map_err(gm)?;
        }
        Ok(())
    }
}

// ---------------------------------------------------------------------------------------------
// Arms
// ---------------------------------------------------------------------------------------------

/// The FT sensor's mounting, shared by both arms: the sensor sits between body and arm.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct MountParams {
    pub ft_mass_kg: f64,
    /// Sensor origin in the body frame; its axes are the body axes (m).
    pub ft_position_b_m: [f64; 3],
}

/// A homogeneous rigid stick from the sensor to the tool tip.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct StickParams {
    pub mass_kg: f64,
    /// Unit direction of the stick in the body frame (the leading axis χ).
    pub direction_b: [f64; 3],
    /// Tool tip distance from the body origin along the direction (m).
    pub tip_distance_m: f64,
}

/// A 3-DOF delta arm (Clavel), base plane parallel to the body x-y plane, pointing down.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DeltaParams {
    /// Centre of the base (motor) plane in the body frame (m).
    pub base_position_b_m: [f64; 3],
    pub base_radius_m: f64,
    pub effector_radius_m: f64,
    pub upper_arm_m: f64,
    pub lower_arm_m: f64,
    /// Tool tip below the effector centre (m).
    pub tool_length_m: f64,
    /// Mass that does not move with the joints (base, motors), at the base centre (kg).
    pub static_mass_kg: f64,
    /// Each of the 3 upper links (kg), its COG at mid-link.
    pub upper_link_mass_kg: f64,
    /// Each of the 3 lower parallelograms (kg), COG at mid-link.
    pub lower_link_mass_kg: f64,
    /// Effector plate and tool (kg), at the effector centre.
    pub effector_mass_kg: f64,
    pub joint_min_rad: f64,
    pub joint_max_rad: f64,
    /// Joint position servo: first-order time constant and rate limit.
    pub servo_tau_s: f64,
    pub servo_max_rate_radps: f64,
}

/// Which arm is fitted, with its parameters (file `deploy/params/arm_*.toml`).
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ArmParams {
    pub mount: MountParams,
    #[serde(default)]
    pub stick: Option<StickParams>,
    #[serde(default)]
    pub delta: Option<DeltaParams>,
}

impl ArmParams {
    pub fn default_stick() -> Self {
        Self {
            mount: MountParams { ft_mass_kg: 0.23, ft_position_b_m: [0.16, 0.0, 0.0] },
            stick: Some(StickParams { mass_kg: 0.0725, direction_b: [1.0, 0.0, 0.0], tip_distance_m: 0.555 }),
            delta: None,
        }
    }

    pub fn default_delta() -> Self {
        Self {
            mount: MountParams { ft_mass_kg: 0.23, ft_position_b_m: [0.0, 0.0, -0.08] },
            stick: None,
            delta: Some(DeltaParams {
                base_position_b_m: [0.0, 0.0, -0.12],
                base_radius_m: 0.07,
                effector_radius_m: 0.035,
                upper_arm_m: 0.12,
                lower_arm_m: 0.25,
                tool_length_m: 0.06,
                static_mass_kg: 0.44,
                upper_link_mass_kg: 0.04,
                lower_link_mass_kg: 0.03,
                effector_mass_kg: 0.07,
                joint_min_rad: -0.8,
                joint_max_rad: 1.5,
                servo_tau_s: 0.03,
                servo_max_rate_radps: 4.0,
            }),
        }
    }
}

impl Check for ArmParams {
    fn check(&self) -> Result<(), KeyError> {
        let m = |e: KeyError| e.within("mount");
        within("ft_mass_kg", self.mount.ft_mass_kg, 0.0, 5.0).map_err(m)?;
        all_within("ft_position_b_m", &self.mount.ft_position_b_m, -2.0, 2.0).map_err(m)?;
        match (&self.stick, &self.delta) {
            (Some(_), Some(_)) | (None, None) => return Err(KeyError { key: String::new(), msg: "exactly one of the tables [stick] and [delta] must be given".into() }),
            (Some(s), None) => {
                let t = |e: KeyError| e.within("stick");
                positive("mass_kg", s.mass_kg).map_err(t)?;
                all_within("direction_b", &s.direction_b, -1.0, 1.0).map_err(t)?;
                let n = s.direction_b.iter().map(|v| v * v).sum::<f64>().sqrt();
                within("direction_b (norm)", n, 1.0 - 1e-9, 1.0 + 1e-9).map_err(t)?;
                within("tip_distance_m", s.tip_distance_m, 0.01, 3.0).map_err(t)?;
                let p = &self.mount.ft_position_b_m;
                let along: f64 = (0..3).map(|i| p[i] * s.direction_b[i]).sum();
                if along >= s.tip_distance_m {
                    return Err(KeyError { key: "stick.tip_distance_m".into(), msg: format!("must lie beyond the FT sensor ({along} m along the stick)") });
                }
            }
            (None, Some(d)) => {
                let t = |e: KeyError| e.within("delta");
                all_within("base_position_b_m", &d.base_position_b_m, -2.0, 2.0).map_err(t)?;
                positive("base_radius_m", d.base_radius_m).map_err(t)?;
                positive("effector_radius_m", d.effector_radius_m).map_err(t)?;
                positive("upper_arm_m", d.upper_arm_m).map_err(t)?;
                positive("lower_arm_m", d.lower_arm_m).map_err(t)?;
                within("tool_length_m", d.tool_length_m, 0.0, 2.0).map_err(t)?;
                within("static_mass_kg", d.static_mass_kg, 0.0, 10.0).map_err(t)?;
                within("upper_link_mass_kg", d.upper_link_mass_kg, 0.0, 5.0).map_err(t)?;
                within("lower_link_mass_kg", d.lower_link_mass_kg, 0.0, 5.0).map_err(t)?;
                within("effector_mass_kg", d.effector_mass_kg, 0.0, 5.0).map_err(t)?;
                within("joint_min_rad", d.joint_min_rad, -3.2, 3.2).map_err(t)?;
                within("joint_max_rad", d.joint_max_rad, d.joint_min_rad, 3.2).map_err(t)?;
                positive("servo_tau_s", d.servo_tau_s).map_err(t)?;
                positive("servo_max_rate_radps", d.servo_max_rate_radps).map_err(t)?;
                if d.lower_arm_m <= d.upper_arm_m {
                    return Err(KeyError { key: "delta.lower_arm_m".into(), msg: "must be longer than upper_arm_m for a reachable workspace".into() });
                }
            }
        }
        Ok(())
    }
}

// ---------------------------------------------------------------------------------------------
// Sensors
// ---------------------------------------------------------------------------------------------

/// Sensor rates, noise, latency and limits (file `deploy/params/sensors.toml`).
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SensorParams {
    pub mocap: MocapParams,
    pub imu: ImuParams,
    pub ft: FtParams,
    pub arm: ArmEncoderParams,
}

/// The arm's joint encoders (file `sensors.toml`, `[arm]`).
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ArmEncoderParams {
    /// Counts per revolution of each joint's encoder: the reading is the joint angle rounded
    /// to a count (4096: a 12-bit servo encoder, 0.088°).
    pub encoder_counts_per_rev: u32,
}

impl ArmEncoderParams {
    /// One count (rad).
    pub fn resolution_rad(&self) -> f64 {
        std::f64::consts::TAU / self.encoder_counts_per_rev as f64
    }
}

#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct MocapParams {
    pub rate_hz: f64,
    pub position_sigma_m: f64,
    pub attitude_sigma_deg: f64,
    pub latency_s: f64,
}

#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ImuParams {
    pub rate_hz: f64,
    pub gyro_sigma_radps: f64,
    pub accel_sigma_mps2: f64,
    /// Gyro bias at power-on, drawn per axis from N(0, σ²) (rad/s).
    pub gyro_bias_sigma_radps: f64,
    /// The gyro bias's random walk (rad/s per √s): its drift over a flight (temperature).
    pub gyro_bias_rw_radps_sqrt_s: f64,
    /// Accelerometer bias at power-on, drawn per axis from N(0, σ²) (m/s²).
    pub accel_bias_sigma_mps2: f64,
    /// The accelerometer bias's random walk (m/s² per √s).
    pub accel_bias_rw_mps2_sqrt_s: f64,
}

#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FtParams {
    pub rate_hz: f64,
    pub force_sigma_n: f64,
    pub torque_sigma_nm: f64,
    /// Bias at power-on, drawn per axis uniformly within ±this (N, N m).
    pub force_bias_max_n: f64,
    pub torque_bias_max_nm: f64,
    /// The bias's random walk per axis (N and N m per √s): the strain gauges' thermal drift
    /// over minutes, which a tare before take-off does not remove.
    pub force_bias_rw_n_sqrt_s: f64,
    pub torque_bias_rw_nm_sqrt_s: f64,
    /// Measurement range ±this per axis: beyond it the channel saturates (N, N m).
    pub force_range_n: f64,
    pub torque_range_nm: f64,
}

impl Default for SensorParams {
    fn default() -> Self {
        Self {
            mocap: MocapParams { rate_hz: 100.0, position_sigma_m: 0.0005, attitude_sigma_deg: 0.1, latency_s: 0.005 },
            imu: ImuParams {
                rate_hz: 500.0,
                gyro_sigma_radps: 0.005,
                accel_sigma_mps2: 0.05,
                gyro_bias_sigma_radps: 0.0035,
                gyro_bias_rw_radps_sqrt_s: 5.0e-5,
                accel_bias_sigma_mps2: 0.01,
                accel_bias_rw_mps2_sqrt_s: 4.0e-4,
            },
            ft: FtParams {
                rate_hz: 1000.0,
                force_sigma_n: 0.1,
                torque_sigma_nm: 0.005,
                force_bias_max_n: 2.0,
                torque_bias_max_nm: 0.1,
                force_bias_rw_n_sqrt_s: 0.013,
                torque_bias_rw_nm_sqrt_s: 6.5e-4,
                force_range_n: 200.0,
                torque_range_nm: 8.0,
            },
            arm: ArmEncoderParams { encoder_counts_per_rev: 4096 },
        }
    }
}

impl Check for SensorParams {
    fn check(&self) -> Result<(), KeyError> {
        let m = |e: KeyError| e.within("mocap");
        within("rate_hz", self.mocap.rate_hz, 1.0, 1000.0).map_err(m)?;
        within("position_sigma_m", self.mocap.position_sigma_m, 0.0, 1.0).map_err(m)?;
        within("attitude_sigma_deg", self.mocap.attitude_sigma_deg, 0.0, 10.0).map_err(m)?;
        within("latency_s", self.mocap.latency_s, 0.0, 0.5).map_err(m)?;
        let i = |e: KeyError| e.within("imu");
        within("rate_hz", self.imu.rate_hz, 1.0, 1000.0).map_err(i)?;
        within("gyro_sigma_radps", self.imu.gyro_sigma_radps, 0.0, 1.0).map_err(i)?;
        within("accel_sigma_mps2", self.imu.accel_sigma_mps2, 0.0, 10.0).map_err(i)?;
        within("gyro_bias_sigma_radps", self.imu.gyro_bias_sigma_radps, 0.0, 1.0).map_err(i)?;
        within("gyro_bias_rw_radps_sqrt_s", self.imu.gyro_bias_rw_radps_sqrt_s, 0.0, 0.1).map_err(i)?;
        within("accel_bias_sigma_mps2", self.imu.accel_bias_sigma_mps2, 0.0, 5.0).map_err(i)?;
        within("accel_bias_rw_mps2_sqrt_s", self.imu.accel_bias_rw_mps2_sqrt_s, 0.0, 1.0).map_err(i)?;
        let f = |e: KeyError| e.within("ft");
        within("rate_hz", self.ft.rate_hz, 1.0, 1000.0).map_err(f)?;
        within("force_sigma_n", self.ft.force_sigma_n, 0.0, 10.0).map_err(f)?;
        within("torque_sigma_nm", self.ft.torque_sigma_nm, 0.0, 1.0).map_err(f)?;
        within("force_bias_max_n", self.ft.force_bias_max_n, 0.0, 100.0).map_err(f)?;
        within("torque_bias_max_nm", self.ft.torque_bias_max_nm, 0.0, 10.0).map_err(f)?;
        within("force_bias_rw_n_sqrt_s", self.ft.force_bias_rw_n_sqrt_s, 0.0, 1.0).map_err(f)?;
        within("torque_bias_rw_nm_sqrt_s", self.ft.torque_bias_rw_nm_sqrt_s, 0.0, 0.1).map_err(f)?;
        positive("force_range_n", self.ft.force_range_n).map_err(f)?;
        positive("torque_range_nm", self.ft.torque_range_nm).map_err(f)?;
        if !(16..=1 << 24).contains(&self.arm.encoder_counts_per_rev) {
            return Err(KeyError { key: "arm.encoder_counts_per_rev".into(), msg: format!("16..=2^24 counts (got {})", self.arm.encoder_counts_per_rev) });
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn vehicle_toml() -> String {
        std::fs::read_to_string(concat!(env!("CARGO_MANIFEST_DIR"), "/../../deploy/params/vehicle.toml")).unwrap()
    }

    #[test]
    fn shipped_files_equal_the_defaults() {
        let root = Path::new(concat!(env!("CARGO_MANIFEST_DIR"), "/../../deploy/params"));
        let v: VehicleParams = load_toml(&root.join("vehicle.toml")).unwrap();
        assert_eq!(v, VehicleParams::default());
        assert!((v.airframe_mass_kg() - 4.04).abs() < 1e-12);
        let s: SensorParams = load_toml(&root.join("sensors.toml")).unwrap();
        assert_eq!(s, SensorParams::default());
        let a: ArmParams = load_toml(&root.join("arm_stick.toml")).unwrap();
        assert_eq!(a, ArmParams::default_stick());
        let d: ArmParams = load_toml(&root.join("arm_delta.toml")).unwrap();
        assert_eq!(d, ArmParams::default_delta());
    }

    #[test]
    fn unknown_key_is_named_with_the_file() {
        let t = vehicle_toml().replace("k_f =", "k_ff =");
        let e = parse_toml::<VehicleParams>(&t, Path::new("vehicle.toml")).unwrap_err();
        let msg = e.to_string();
        assert!(msg.starts_with("vehicle.toml"), "{msg}");
        assert!(msg.contains("k_ff"), "{msg}");
        assert_eq!(e.key, "rotor.k_ff");
    }

    #[test]
    fn missing_key_is_named() {
        let t: String = vehicle_toml().lines().filter(|l| !l.starts_with("tau_down_s")).collect::<Vec<_>>().join("\n");
        let e = parse_toml::<VehicleParams>(&t, Path::new("v.toml")).unwrap_err();
        assert!(e.to_string().contains("tau_down_s"), "{e}");
    }

    #[test]
    fn out_of_range_value_is_named() {
        let t = vehicle_toml().replace("k_f = 7.2e-6", "k_f = -1.0");
        let e = parse_toml::<VehicleParams>(&t, Path::new("v.toml")).unwrap_err();
        assert_eq!(e.key, "rotor.k_f");
        assert!(matches!(e.kind, ParamErrorKind::OutOfRange(_)));
        assert!(e.to_string().contains("v.toml: key `rotor.k_f`"), "{e}");
    }

    #[test]
    fn wrong_type_and_missing_file_are_errors() {
        let t = vehicle_toml().replace("k_f = 7.2e-6", "k_f = \"fast\"");
        let e = parse_toml::<VehicleParams>(&t, Path::new("v.toml")).unwrap_err();
        assert_eq!(e.key, "rotor.k_f");
        let e = load_toml::<VehicleParams>(Path::new("/nonexistent/v.toml")).unwrap_err();
        assert!(matches!(e.kind, ParamErrorKind::Io(_)));
    }

    #[test]
    fn arm_file_needs_exactly_one_arm() {
        let mut a = ArmParams::default_stick();
        a.delta = ArmParams::default_delta().delta;
        assert!(a.check().is_err());
    }
}
