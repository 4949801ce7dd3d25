//! The log as a scene (issue 17 §1): standard ROS 2 channels beside the `omav_msgs` ones, so
//! that Foxglove's 3D panel, PlotJuggler and any ROS 2 tool show a flight without our message
//! definitions. `/tf` and `/tf_static` (`tf2_msgs/msg/TFMessage`), poses
//! (`geometry_msgs/msg/PoseStamped`), wrenches (`geometry_msgs/msg/WrenchStamped`), the IMU
//! (`sensor_msgs/msg/Imu`) and markers (`visualization_msgs/msg/MarkerArray`), each with its
//! full message definition (ROS 2 Humble's), derived from one of our messages as it is logged.
//!
//! A scene channel carries at most [`SCENE_RATE_HZ`] (the markers that move:
//! [`MARKER_RATE_HZ`]): a 1 kHz topic costs the recorder a tenth of its messages again, not
//! all of them. The frames: `world`; `base_link` (the estimate), `truth/base_link` (the
//! plant's, in simulation), `reference/base_link` (the task's); `ft_sensor` and `tool_tip`
//! under `base_link`; `arm_0`..`arm_5` (the tilt units, thrust along their z) under
//! `base_link`; `workpiece/NAME` (the task's frame, static) and `located/NAME` (where motion
//! capture finds it) under `world`.

use omav_messages::cdr::CdrWriter;
use omav_messages::{ActuatorsCommand, ArmJointState, EstimateState, Message, ReferenceSetpoint, SensorsFt, SensorsImu, SensorsWorkpieces, SimTruth, MAX_LOCATED_WORKPIECES};
use omav_models::math::{quat_from_wxyz, v3, Quat, V3};
use std::any::Any;

/// The most messages a second on one scene channel (the markers that move excepted).
pub const SCENE_RATE_HZ: f64 = 100.0;
/// The most messages a second of the moving markers (the push reference, the safety region).
pub const MARKER_RATE_HZ: f64 = 10.0;
/// The push reference's arrow: its length per newton (m/N).
pub const PUSH_ARROW_M_PER_N: f64 = 0.04;
/// Points of the safety region's circle.
pub const CIRCLE_POINTS: usize = 49;
/// Tilt units of the airframe.
pub const N_ARMS: usize = 6;
/// The most workpieces a scene draws (as many as motion capture locates).
pub const MAX_SCENE_WORKPIECES: usize = MAX_LOCATED_WORKPIECES;

pub const WORLD: &str = "world";
pub const BASE: &str = "base_link";
pub const TRUTH_BASE: &str = "truth/base_link";
pub const REFERENCE_BASE: &str = "reference/base_link";
pub const FT_SENSOR: &str = "ft_sensor";
pub const TOOL_TIP: &str = "tool_tip";
const ARM_FRAMES: [&str; N_ARMS] = ["arm_0", "arm_1", "arm_2", "arm_3", "arm_4", "arm_5"];

/// A workpiece as the scene draws it: the task's frame (z_P its normal) and its half sizes.
#[derive(Debug, Clone, PartialEq)]
pub struct SceneWorkpiece {
    pub name: String,
    pub position_w_m: [f64; 3],
    /// w first.
    pub q_wp: [f64; 4],
    pub half_size_m: [f64; 2],
}

/// What the scene knows of the run before its first message: the workpieces and the
/// airframe's geometry (the vehicle's parameters).
#[derive(Debug, Clone, PartialEq)]
pub struct SceneSetup {
    pub workpieces: Vec<SceneWorkpiece>,
    pub arm_length_m: f64,
    pub first_arm_angle_deg: f64,
    pub rotor_offset_m: f64,
    pub rotor_radius_m: f64,
    pub body_radius_m: f64,
    pub ft_position_b_m: [f64; 3],
}

/// The scene's channels, in [`CHANNELS`]' order.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Channel {
    Tf = 0,
    TfStatic,
    EstimatePose,
    ReferencePose,
    TruthPose,
    FtWrench,
    InteractionWrench,
    DisturbanceWrench,
    TruthContactWrench,
    TruthDisturbanceWrench,
    Imu,
    Markers,
}

/// Scene channels.
pub const N_CHANNELS: usize = 12;
/// Rate slots beyond the channels': `/tf` carries the tool tip (the channel's own slot), the
/// tilt units (the actuator command's, at the control rate) and the located workpieces, each
/// limited on its own so that none starves another.
const ARMS_SLOT: usize = N_CHANNELS;
const LOCATED_SLOT: usize = N_CHANNELS + 1;
/// The contact point's marker (the estimate's, at the moving markers' rate).
const CONTACT_SLOT: usize = N_CHANNELS + 2;
const N_SLOTS: usize = N_CHANNELS + 3;

/// (topic, schema name) of each scene channel, in [`Channel`]'s order. The wrenches are the
/// forces and torques ON the vehicle (docs/conventions.md), as our own channels carry them.
pub const CHANNELS: [(&str, &str); N_CHANNELS] = [
    ("/tf", "tf2_msgs/msg/TFMessage"),
    ("/tf_static", "tf2_msgs/msg/TFMessage"),
    ("/scene/estimate/pose", "geometry_msgs/msg/PoseStamped"),
    ("/scene/reference/pose", "geometry_msgs/msg/PoseStamped"),
    ("/scene/truth/pose", "geometry_msgs/msg/PoseStamped"),
    ("/scene/ft/wrench", "geometry_msgs/msg/WrenchStamped"),
    ("/scene/estimate/interaction_wrench", "geometry_msgs/msg/WrenchStamped"),
    ("/scene/estimate/disturbance_wrench", "geometry_msgs/msg/WrenchStamped"),
    ("/scene/truth/contact_wrench", "geometry_msgs/msg/WrenchStamped"),
    ("/scene/truth/disturbance_wrench", "geometry_msgs/msg/WrenchStamped"),
    ("/scene/imu", "sensor_msgs/msg/Imu"),
    ("/scene/markers", "visualization_msgs/msg/MarkerArray"),
];

const SEP: &str = "================================================================================\n";
const TIME: &str = "MSG: builtin_interfaces/Time\nint32 sec\nuint32 nanosec\n";
const HEADER: &str = "MSG: std_msgs/Header\nbuiltin_interfaces/Time stamp\nstring frame_id\n";
const VECTOR3: &str = "MSG: geometry_msgs/Vector3\nfloat64 x\nfloat64 y\nfloat64 z\n";
const POINT: &str = "MSG: geometry_msgs/Point\nfloat64 x\nfloat64 y\nfloat64 z\n";
const QUATERNION: &str = "MSG: geometry_msgs/Quaternion\nfloat64 x 0\nfloat64 y 0\nfloat64 z 0\nfloat64 w 1\n";
const POSE: &str = "MSG: geometry_msgs/Pose\ngeometry_msgs/Point position\ngeometry_msgs/Quaternion orientation\n";
const TRANSFORM: &str = "MSG: geometry_msgs/Transform\ngeometry_msgs/Vector3 translation\ngeometry_msgs/Quaternion rotation\n";
const TRANSFORM_STAMPED: &str = "MSG: geometry_msgs/TransformStamped\nstd_msgs/Header header\nstring child_frame_id\ngeometry_msgs/Transform transform\n";
const WRENCH: &str = "MSG: geometry_msgs/Wrench\ngeometry_msgs/Vector3 force\ngeometry_msgs/Vector3 torque\n";
const COLOR: &str = "MSG: std_msgs/ColorRGBA\nfloat32 r\nfloat32 g\nfloat32 b\nfloat32 a\n";
const DURATION: &str = "MSG: builtin_interfaces/Duration\nint32 sec\nuint32 nanosec\n";
const COMPRESSED_IMAGE: &str = "MSG: sensor_msgs/CompressedImage\nstd_msgs/Header header\nstring format\nuint8[] data\n";
const UV: &str = "MSG: visualization_msgs/UVCoordinate\nfloat32 u\nfloat32 v\n";
const MESH_FILE: &str = "MSG: visualization_msgs/MeshFile\nstring filename\nuint8[] data\n";
const MARKER: &str = "MSG: visualization_msgs/Marker\n\
int32 ARROW=0\nint32 CUBE=1\nint32 SPHERE=2\nint32 CYLINDER=3\nint32 LINE_STRIP=4\nint32 LINE_LIST=5\n\
int32 CUBE_LIST=6\nint32 SPHERE_LIST=7\nint32 POINTS=8\nint32 TEXT_VIEW_FACING=9\nint32 MESH_RESOURCE=10\n\
int32 TRIANGLE_LIST=11\nint32 ADD=0\nint32 MODIFY=0\nint32 DELETE=2\nint32 DELETEALL=3\n\
std_msgs/Header header\nstring ns\nint32 id\nint32 type\nint32 action\ngeometry_msgs/Pose pose\n\
geometry_msgs/Vector3 scale\nstd_msgs/ColorRGBA color\nbuiltin_interfaces/Duration lifetime\nbool frame_locked\n\
geometry_msgs/Point[] points\nstd_msgs/ColorRGBA[] colors\nstring texture_resource\n\
sensor_msgs/CompressedImage texture\nvisualization_msgs/UVCoordinate[] uv_coordinates\nstring text\n\
string mesh_resource\nvisualization_msgs/MeshFile mesh_file\nbool mesh_use_embedded_materials\n";

/// A definition: the type's own fields, then each type it uses once, after a separator line,
/// as rosbag2 writes them (the `MSG: ` line of the type's own block left out).
fn definition(main: &str, deps: &[&str]) -> String {
    let mut s = main.split_once('\n').map_or(String::new(), |(_, body)| body.to_string());
    for d in deps {
        s.push_str(SEP);
        s.push_str(d);
    }
    s
}

/// The `ros2msg` definition of a scene channel's schema, with every type it uses.
pub fn schema_definition(schema: &str) -> String {
    match schema {
        "tf2_msgs/msg/TFMessage" => definition("MSG: tf2_msgs/TFMessage\ngeometry_msgs/TransformStamped[] transforms\n", &[TRANSFORM_STAMPED, HEADER, TIME, TRANSFORM, VECTOR3, QUATERNION]),
        "geometry_msgs/msg/PoseStamped" => definition("MSG: geometry_msgs/PoseStamped\nstd_msgs/Header header\ngeometry_msgs/Pose pose\n", &[HEADER, TIME, POSE, POINT, QUATERNION]),
        "geometry_msgs/msg/WrenchStamped" => definition("MSG: geometry_msgs/WrenchStamped\nstd_msgs/Header header\ngeometry_msgs/Wrench wrench\n", &[HEADER, TIME, WRENCH, VECTOR3]),
        "sensor_msgs/msg/Imu" => definition(
            "MSG: sensor_msgs/Imu\nstd_msgs/Header header\ngeometry_msgs/Quaternion orientation\nfloat64[9] orientation_covariance\n\
geometry_msgs/Vector3 angular_velocity\nfloat64[9] angular_velocity_covariance\ngeometry_msgs/Vector3 linear_acceleration\n\
float64[9] linear_acceleration_covariance\n",
            &[HEADER, TIME, QUATERNION, VECTOR3],
        ),
        "visualization_msgs/msg/MarkerArray" => definition(
            "MSG: visualization_msgs/MarkerArray\nvisualization_msgs/Marker[] markers\n",
            &[MARKER, HEADER, TIME, POSE, POINT, QUATERNION, VECTOR3, COLOR, DURATION, COMPRESSED_IMAGE, UV, MESH_FILE],
        ),
        _ => String::new(),
    }
}

/// `visualization_msgs/Marker` types and actions used here.
mod marker {
    pub const ARROW: i32 = 0;
    pub const CUBE: i32 = 1;
    pub const SPHERE: i32 = 2;
    pub const CYLINDER: i32 = 3;
    pub const LINE_STRIP: i32 = 4;
    pub const LINE_LIST: i32 = 5;
    pub const ADD: i32 = 0;
    pub const DELETE: i32 = 2;
}

fn time(w: &mut CdrWriter, ns: u64) {
    w.i32((ns / 1_000_000_000) as i32);
    w.u32((ns % 1_000_000_000) as u32);
}

fn header(w: &mut CdrWriter, ns: u64, frame: &str) {
    time(w, ns);
    w.string(frame);
}

fn vec3(w: &mut CdrWriter, v: &V3) {
    w.f64(v.x);
    w.f64(v.y);
    w.f64(v.z);
}

fn quat(w: &mut CdrWriter, q: &Quat) {
    let c = q.coords; // (i, j, k, w)
    w.f64(c.x);
    w.f64(c.y);
    w.f64(c.z);
    w.f64(c.w);
}

fn transform(w: &mut CdrWriter, ns: u64, parent: &str, child: &str, t: &V3, q: &Quat) {
    header(w, ns, parent);
    w.string(child);
    vec3(w, t);
    quat(w, q);
}

fn pose_stamped(buf: &mut Vec<u8>, ns: u64, frame: &str, p: &V3, q: &Quat) {
    let mut w = CdrWriter::new(buf);
    header(&mut w, ns, frame);
    vec3(&mut w, p);
    quat(&mut w, q);
}

fn wrench_stamped(buf: &mut Vec<u8>, ns: u64, frame: &str, f: &V3, t: &V3) {
    let mut w = CdrWriter::new(buf);
    header(&mut w, ns, frame);
    vec3(&mut w, f);
    vec3(&mut w, t);
}

/// One marker: what varies between ours (the rest is empty: no texture, mesh or text).
struct Marker<'a> {
    ns: &'a str,
    id: i32,
    kind: i32,
    action: i32,
    frame: &'a str,
    position: V3,
    orientation: Quat,
    scale: V3,
    rgba: [f32; 4],
    frame_locked: bool,
    points: &'a [V3],
}

fn marker(w: &mut CdrWriter, ns_stamp: u64, m: &Marker) {
    header(w, ns_stamp, m.frame);
    w.string(m.ns);
    w.i32(m.id);
    w.i32(m.kind);
    w.i32(m.action);
    vec3(w, &m.position);
    quat(w, &m.orientation);
    vec3(w, &m.scale);
    for c in m.rgba {
        w.f32(c);
    }
    // lifetime 0: until replaced or deleted
    w.i32(0);
    w.u32(0);
    w.u8(m.frame_locked as u8);
    w.sequence_len(m.points.len());
    for p in m.points {
        vec3(w, p);
    }
    w.sequence_len(0); // colors
    w.string(""); // texture_resource
    header(w, 0, ""); // texture: header, format, data
    w.string("");
    w.sequence_len(0);
    w.sequence_len(0); // uv_coordinates
    w.string(""); // text
    w.string(""); // mesh_resource
    w.string(""); // mesh_file: filename, data
    w.sequence_len(0);
    w.u8(0); // mesh_use_embedded_materials
}

/// A scene message ready to write: its channel, log time and CDR bytes (in the scene's
/// buffer).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Derived {
    pub channel: Channel,
    pub log_ns: u64,
    pub bytes: (usize, usize),
}

/// Derives the scene's messages from ours as they are logged.
pub struct Scene {
    setup: SceneSetup,
    /// The most messages a second on a channel.
    rate_hz: f64,
    /// When each rate slot last carried a message (log time), for its rate limit.
    last_ns: [Option<u64>; N_SLOTS],
    statics_done: bool,
    /// The tool tip (body) from the arm's joint state, else the reference's tip target.
    tip_b: V3,
    /// The estimate's pose, for the push arrow's foot.
    estimate: Option<(V3, Quat)>,
    /// The arm frames' fixed part: each tilt unit's position and the yaw of its axis.
    arm_pos_b: [V3; N_ARMS],
    arm_yaw: [Quat; N_ARMS],
    names: Vec<String>,
    bytes: Vec<u8>,
    scratch: Vec<u8>,
    out: Vec<Derived>,
    circle: Vec<V3>,
}

impl Scene {
    /// A scene of `setup` (at most [`MAX_SCENE_WORKPIECES`] workpieces are drawn), each
    /// channel at most at [`SCENE_RATE_HZ`]: the log's.
    pub fn new(setup: SceneSetup) -> Self {
        Self::with_rate(setup, SCENE_RATE_HZ)
    }

    /// The same at most at `rate_hz` a channel (a live viewer's; the moving markers stay at
    /// [`MARKER_RATE_HZ`] or below it).
    pub fn with_rate(mut setup: SceneSetup, rate_hz: f64) -> Self {
        setup.workpieces.truncate(MAX_SCENE_WORKPIECES);
        let mut arm_pos_b = [V3::zeros(); N_ARMS];
        let mut arm_yaw = [Quat::identity(); N_ARMS];
        for i in 0..N_ARMS {
            let th = (setup.first_arm_angle_deg + 60.0 * i as f64).to_radians();
            arm_pos_b[i] = V3::new(th.cos(), th.sin(), 0.0) * setup.arm_length_m;
            arm_yaw[i] = Quat::from_axis_angle(&V3::z_axis(), th);
        }
        let names = setup.workpieces.iter().map(|w| format!("workpiece/{}", w.name)).chain(setup.workpieces.iter().map(|w| format!("located/{}", w.name))).collect();
        Self {
            setup,
            rate_hz: rate_hz.max(1e-3),
            last_ns: [None; N_SLOTS],
            statics_done: false,
            tip_b: V3::zeros(),
            estimate: None,
            arm_pos_b,
            arm_yaw,
            names,
            bytes: Vec::with_capacity(1 << 16),
            scratch: Vec::with_capacity(1 << 12),
            out: Vec::with_capacity(4 * N_CHANNELS),
            circle: Vec::with_capacity(CIRCLE_POINTS),
        }
    }

    /// Gives the static transforms and markers again with the next message: for a live
    /// viewer, whose clients come and go (a log has them once, at its start).
    pub fn repeat_statics(&mut self) {
        self.statics_done = false;
    }

    /// The `k`-th message the last [`Scene::derive`] gave, with its bytes.
    pub fn derived(&self, k: usize) -> (Derived, &[u8]) {
        let d = self.out[k];
        (d, &self.bytes[d.bytes.0..d.bytes.1])
    }

    /// Whether `channel` may carry a message at `log_ns` (its rate limit), and if so books it.
    fn due(&mut self, channel: Channel, log_ns: u64, rate_hz: f64) -> bool {
        self.due_slot(channel as usize, log_ns, rate_hz)
    }

    /// The same for a rate slot: a channel's, or one of [`ARMS_SLOT`], [`LOCATED_SLOT`].
    fn due_slot(&mut self, slot: usize, log_ns: u64, rate_hz: f64) -> bool {
        let period = (1e9 / rate_hz) as u64;
        let last = &mut self.last_ns[slot];
        if last.is_some_and(|l| log_ns < l.saturating_add(period) && log_ns >= l) {
            return false;
        }
        *last = Some(log_ns);
        true
    }

    fn push(&mut self, channel: Channel, log_ns: u64) {
        let start = self.bytes.len();
        self.bytes.extend_from_slice(&self.scratch);
        self.out.push(Derived { channel, log_ns, bytes: (start, self.bytes.len()) });
    }

    /// How many scene messages `msg` (logged at `log_ns`) gives, each then read with
    /// [`Scene::derived`] until the next call. The first call also gives the static transforms
    /// and markers.
    pub fn derive<M: Message>(&mut self, msg: &M, log_ns: u64) -> usize {
        self.out.clear();
        self.bytes.clear();
        let stamp = msg.header().stamp_ns;
        if !self.statics_done {
            self.statics_done = true;
            self.statics(stamp, log_ns);
        }
        let any = msg as &dyn Any;
        if let Some(e) = any.downcast_ref::<EstimateState>() {
            let (p, q) = (v3(&e.position_w_m), quat_from_wxyz(&e.q_wb));
            self.estimate = Some((p, q));
            if self.due_slot(CONTACT_SLOT, log_ns, MARKER_RATE_HZ.min(self.rate_hz)) {
                self.contact_point_marker(stamp, log_ns, e);
            }
            if self.due(Channel::EstimatePose, log_ns, self.rate_hz) {
                self.tf(stamp, log_ns, &[(WORLD, BASE, p, q)]);
                pose_stamped(&mut self.scratch, stamp, WORLD, &p, &q);
                self.push(Channel::EstimatePose, log_ns);
                wrench_stamped(&mut self.scratch, stamp, BASE, &v3(&e.force_i_b_n), &V3::zeros());
                self.push(Channel::InteractionWrench, log_ns);
                wrench_stamped(&mut self.scratch, stamp, BASE, &(q.inverse() * v3(&e.force_d_w_n)), &v3(&e.torque_d_b_nm));
                self.push(Channel::DisturbanceWrench, log_ns);
            }
        } else if let Some(t) = any.downcast_ref::<SimTruth>() {
            if self.due(Channel::TruthPose, log_ns, self.rate_hz) {
                let (p, q) = (v3(&t.position_w_m), quat_from_wxyz(&t.q_wb));
                self.tf(stamp, log_ns, &[(WORLD, TRUTH_BASE, p, q)]);
                pose_stamped(&mut self.scratch, stamp, WORLD, &p, &q);
                self.push(Channel::TruthPose, log_ns);
                wrench_stamped(&mut self.scratch, stamp, TRUTH_BASE, &v3(&t.contact_force_b_n), &V3::zeros());
                self.push(Channel::TruthContactWrench, log_ns);
                wrench_stamped(&mut self.scratch, stamp, TRUTH_BASE, &(q.inverse() * v3(&t.disturbance_force_w_n)), &v3(&t.disturbance_torque_b_nm));
                self.push(Channel::TruthDisturbanceWrench, log_ns);
            }
        } else if let Some(r) = any.downcast_ref::<ReferenceSetpoint>() {
            if self.tip_b == V3::zeros() {
                self.tip_b = v3(&r.tip_target_b_m);
            }
            let (p, q) = (v3(&r.position_w_m), quat_from_wxyz(&r.q_wb));
            if self.due(Channel::ReferencePose, log_ns, self.rate_hz) {
                self.tf(stamp, log_ns, &[(WORLD, REFERENCE_BASE, p, q)]);
                pose_stamped(&mut self.scratch, stamp, WORLD, &p, &q);
                self.push(Channel::ReferencePose, log_ns);
            }
            if self.due(Channel::Markers, log_ns, MARKER_RATE_HZ.min(self.rate_hz)) {
                self.moving_markers(stamp, log_ns, r);
            }
        } else if let Some(j) = any.downcast_ref::<ArmJointState>() {
            self.tip_b = v3(&j.tip_b_m);
            if self.due(Channel::Tf, log_ns, self.rate_hz) {
                self.tf(stamp, log_ns, &[(BASE, TOOL_TIP, self.tip_b, Quat::identity())]);
            }
        } else if let Some(f) = any.downcast_ref::<SensorsFt>() {
            if self.due(Channel::FtWrench, log_ns, self.rate_hz) {
                wrench_stamped(&mut self.scratch, stamp, FT_SENSOR, &v3(&f.force_b_n), &v3(&f.torque_b_nm));
                self.push(Channel::FtWrench, log_ns);
            }
        } else if let Some(i) = any.downcast_ref::<SensorsImu>() {
            if self.due(Channel::Imu, log_ns, self.rate_hz) {
                let mut w = CdrWriter::new(&mut self.scratch);
                header(&mut w, stamp, BASE);
                quat(&mut w, &Quat::identity());
                // No orientation from this IMU: -1 in the covariance's first element (REP 145).
                w.f64(-1.0);
                for _ in 0..8 {
                    w.f64(0.0);
                }
                vec3(&mut w, &v3(&i.omega_b_radps));
                for _ in 0..9 {
                    w.f64(0.0);
                }
                vec3(&mut w, &v3(&i.accel_b_mps2));
                for _ in 0..9 {
                    w.f64(0.0);
                }
                self.push(Channel::Imu, log_ns);
            }
        } else if let Some(a) = any.downcast_ref::<ActuatorsCommand>() {
            if self.due_slot(ARMS_SLOT, log_ns, self.rate_hz) {
                let mut frames = [(BASE, "", V3::zeros(), Quat::identity()); N_ARMS];
                for (k, f) in frames.iter_mut().enumerate() {
                    *f = (BASE, ARM_FRAMES[k], self.arm_pos_b[k], self.arm_yaw[k] * Quat::from_axis_angle(&V3::x_axis(), a.tilt_rad[k]));
                }
                self.tf(stamp, log_ns, &frames);
            }
        } else if let Some(s) = any.downcast_ref::<SensorsWorkpieces>() {
            if self.due_slot(LOCATED_SLOT, log_ns, self.rate_hz) {
                let n = self.setup.workpieces.len().min(s.count as usize);
                let names = std::mem::take(&mut self.names);
                let mut frames = [(WORLD, "", V3::zeros(), Quat::identity()); MAX_SCENE_WORKPIECES];
                let mut k = 0;
                for i in (0..n).filter(|i| s.located_mask & (1 << i) != 0) {
                    frames[k] = (WORLD, names[self.setup.workpieces.len() + i].as_str(), v3(&s.poses[i].position_w_m), quat_from_wxyz(&s.poses[i].q_wp));
                    k += 1;
                }
                if k > 0 {
                    self.tf(stamp, log_ns, &frames[..k]);
                }
                self.names = names;
            }
        }
        self.out.len()
    }

    /// A `/tf` message of `frames` (parent, child, translation, rotation).
    fn tf(&mut self, stamp: u64, log_ns: u64, frames: &[(&str, &str, V3, Quat)]) {
        let mut w = CdrWriter::new(&mut self.scratch);
        w.sequence_len(frames.len());
        for (parent, child, t, q) in frames {
            transform(&mut w, stamp, parent, child, t, q);
        }
        self.push(Channel::Tf, log_ns);
    }

    /// `/tf_static` and the markers that never move: the workpieces, the airframe.
    fn statics(&mut self, stamp: u64, log_ns: u64) {
        let names = std::mem::take(&mut self.names);
        let mut frames: Vec<(&str, &str, V3, Quat)> = self.setup.workpieces.iter().enumerate().map(|(i, w)| (WORLD, names[i].as_str(), v3(&w.position_w_m), quat_from_wxyz(&w.q_wp))).collect();
        frames.push((BASE, FT_SENSOR, v3(&self.setup.ft_position_b_m), Quat::identity()));
        {
            let mut w = CdrWriter::new(&mut self.scratch);
            w.sequence_len(frames.len());
            for (parent, child, t, q) in &frames {
                transform(&mut w, stamp, parent, child, t, q);
            }
        }
        self.push(Channel::TfStatic, log_ns);

        let (g, ws) = (&self.setup, &self.setup.workpieces);
        let n_markers = ws.len() + 2 + 2 * N_ARMS;
        let arms: Vec<V3> = self.arm_pos_b.iter().flat_map(|p| [V3::zeros(), *p]).collect();
        {
            let mut w = CdrWriter::new(&mut self.scratch);
            w.sequence_len(n_markers);
            for (i, wp) in ws.iter().enumerate() {
                // The surface is z_P = 0: the box lies under it.
                let m = Marker {
                    ns: "workpieces",
                    id: i as i32,
                    kind: marker::CUBE,
                    action: marker::ADD,
                    frame: &names[i],
                    position: V3::new(0.0, 0.0, -0.01),
                    orientation: Quat::identity(),
                    scale: V3::new(2.0 * wp.half_size_m[0], 2.0 * wp.half_size_m[1], 0.02),
                    rgba: [0.6, 0.55, 0.45, 0.8],
                    frame_locked: true,
                    points: &[],
                };
                marker(&mut w, stamp, &m);
            }
            let body = Marker {
                ns: "vehicle",
                id: 0,
                kind: marker::SPHERE,
                action: marker::ADD,
                frame: BASE,
                position: V3::zeros(),
                orientation: Quat::identity(),
                scale: V3::repeat(2.0 * g.body_radius_m),
                rgba: [0.2, 0.2, 0.25, 1.0],
                frame_locked: true,
                points: &[],
            };
            marker(&mut w, stamp, &body);
            let arm_lines = Marker {
                ns: "vehicle",
                id: 1,
                kind: marker::LINE_LIST,
                action: marker::ADD,
                frame: BASE,
                position: V3::zeros(),
                orientation: Quat::identity(),
                scale: V3::new(0.015, 0.0, 0.0),
                rgba: [0.3, 0.3, 0.3, 1.0],
                frame_locked: true,
                points: &arms,
            };
            marker(&mut w, stamp, &arm_lines);
            for (k, frame) in ARM_FRAMES.iter().enumerate() {
                for (j, side) in [1.0, -1.0].iter().enumerate() {
                    let disc = Marker {
                        ns: "rotors",
                        id: (2 * k + j) as i32,
                        kind: marker::CYLINDER,
                        action: marker::ADD,
                        frame,
                        position: V3::new(0.0, 0.0, side * g.rotor_offset_m),
                        orientation: Quat::identity(),
                        scale: V3::new(2.0 * g.rotor_radius_m, 2.0 * g.rotor_radius_m, 0.004),
                        rgba: [0.1, 0.4, 0.9, 0.35],
                        frame_locked: true,
                        points: &[],
                    };
                    marker(&mut w, stamp, &disc);
                }
            }
        }
        self.push(Channel::Markers, log_ns);
        self.names = names;
    }

    /// The estimated contact point (issue 18 §1) as a sphere in the body frame, sized by its
    /// standard deviation (at least 1 cm): green on the tool's tip, red off it; deleted while
    /// nothing is located.
    fn contact_point_marker(&mut self, stamp: u64, log_ns: u64, e: &EstimateState) {
        use omav_messages::contact_point as cp;
        let rgba = if e.contact_point_state == cp::OFF_TIP { [0.95, 0.1, 0.1, 0.9] } else { [0.1, 0.85, 0.2, 0.9] };
        let m = Marker {
            ns: "contact_point",
            id: 0,
            kind: marker::SPHERE,
            action: if e.contact_point_state == cp::NONE { marker::DELETE } else { marker::ADD },
            frame: BASE,
            position: v3(&e.contact_point_b_m),
            orientation: Quat::identity(),
            scale: V3::repeat((2.0 * e.contact_point_sigma_m).max(0.01)),
            rgba,
            frame_locked: true,
            points: &[],
        };
        let mut w = CdrWriter::new(&mut self.scratch);
        w.sequence_len(1);
        marker(&mut w, stamp, &m);
        self.push(Channel::Markers, log_ns);
    }

    /// The push reference as an arrow from the tool tip (world), and the safety region
    /// (§3.1.3: the circle about the body with the tip's radius, in the plane of the tool axis
    /// and the push).
    fn moving_markers(&mut self, stamp: u64, log_ns: u64, r: &ReferenceSetpoint) {
        let f_w = quat_from_wxyz(&r.workpiece_q_wp) * v3(&r.force_ref_p_n);
        let (p, q) = self.estimate.unwrap_or((v3(&r.position_w_m), quat_from_wxyz(&r.q_wb)));
        let tip_w = p + q * self.tip_b;
        let arrow_pts = [tip_w, tip_w + f_w * PUSH_ARROW_M_PER_N];
        let pushing = f_w.norm() > 1e-6;
        let radius = self.tip_b.norm();
        self.circle.clear();
        if radius > 1e-6 {
            let chi = self.tip_b / radius;
            let push_b = q.inverse() * f_w;
            // The plane of χ and the push; with no push (or one along χ), of χ and the body's
            // z axis (or x, for a tool along z).
            let other = [push_b, V3::z(), V3::x()].into_iter().map(|v| v - chi * v.dot(&chi)).find(|v| v.norm() > 1e-3).unwrap_or(V3::y());
            let u = other.normalize();
            for k in 0..CIRCLE_POINTS {
                let a = std::f64::consts::TAU * k as f64 / (CIRCLE_POINTS - 1) as f64;
                self.circle.push((chi * a.cos() + u * a.sin()) * radius);
            }
        }
        let circle = std::mem::take(&mut self.circle);
        {
            let mut w = CdrWriter::new(&mut self.scratch);
            w.sequence_len(2);
            let arrow = Marker {
                ns: "push_reference",
                id: 0,
                kind: marker::ARROW,
                action: if pushing { marker::ADD } else { marker::DELETE },
                frame: WORLD,
                position: V3::zeros(),
                orientation: Quat::identity(),
                scale: V3::new(0.01, 0.02, 0.03),
                rgba: [0.9, 0.2, 0.1, 1.0],
                frame_locked: false,
                points: if pushing { &arrow_pts } else { &[] },
            };
            marker(&mut w, stamp, &arrow);
            let region = Marker {
                ns: "safety_region",
                id: 0,
                kind: marker::LINE_STRIP,
                action: if circle.is_empty() { marker::DELETE } else { marker::ADD },
                frame: BASE,
                position: V3::zeros(),
                orientation: Quat::identity(),
                scale: V3::new(0.005, 0.0, 0.0),
                rgba: [0.1, 0.8, 0.3, 0.8],
                frame_locked: true,
                points: &circle,
            };
            marker(&mut w, stamp, &region);
        }
        self.circle = circle;
        self.push(Channel::Markers, log_ns);
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use omav_messages::Header;

    fn setup() -> SceneSetup {
        SceneSetup {
            workpieces: vec![SceneWorkpiece { name: "wall".into(), position_w_m: [1.5, 0.0, 1.0], q_wp: [1.0, 0.0, 0.0, 0.0], half_size_m: [0.5, 0.4] }],
            arm_length_m: 0.3,
            first_arm_angle_deg: 30.0,
            rotor_offset_m: 0.06,
            rotor_radius_m: 0.12,
            body_radius_m: 0.1,
            ft_position_b_m: [0.16, 0.0, 0.0],
        }
    }

    fn at(ns: u64) -> Header {
        Header { seq: 1, stamp_ns: ns, origin_ns: 0, publish_ns: ns }
    }

    /// Little-endian reads of a CDR buffer, aligned from after the encapsulation header.
    struct Rd<'a>(&'a [u8], usize);
    impl Rd<'_> {
        fn take(&mut self, n: usize) -> &[u8] {
            self.1 += (n - self.1 % n) % n;
            let s = &self.0[4 + self.1..4 + self.1 + n];
            self.1 += n;
            s
        }
        fn u32(&mut self) -> u32 {
            u32::from_le_bytes(self.take(4).try_into().unwrap())
        }
        fn f64(&mut self) -> f64 {
            f64::from_le_bytes(self.take(8).try_into().unwrap())
        }
        fn string(&mut self) -> String {
            let n = self.u32() as usize;
            let s = &self.0[4 + self.1..4 + self.1 + n];
            self.1 += n;
            assert_eq!(s[n - 1], 0, "a CDR string ends in NUL");
            String::from_utf8(s[..n - 1].to_vec()).unwrap()
        }
    }

    #[test]
    fn each_channel_is_rate_limited_and_the_statics_come_once_at_the_start() {
        let mut s = Scene::new(setup());
        let mut per = [0usize; N_CHANNELS];
        // One second of estimates at 1 kHz.
        for k in 0..1000u64 {
            let e = EstimateState { header: at(k * 1_000_000), q_wb: [1.0, 0.0, 0.0, 0.0], position_w_m: [0.1, 0.2, 1.0], ..Default::default() };
            for i in 0..s.derive(&e, e.header.publish_ns) {
                per[s.derived(i).0.channel as usize] += 1;
            }
        }
        assert_eq!(per[Channel::TfStatic as usize], 1);
        assert_eq!(per[Channel::Markers as usize], 1 + MARKER_RATE_HZ as usize, "the static markers, then the contact point's");
        for c in [Channel::EstimatePose, Channel::InteractionWrench, Channel::DisturbanceWrench, Channel::Tf] {
            assert_eq!(per[c as usize], SCENE_RATE_HZ as usize, "{c:?}");
        }
    }

    #[test]
    fn a_pose_is_stamped_framed_and_placed_as_the_estimate_says() {
        let mut s = Scene::new(setup());
        let e = EstimateState { header: Header { seq: 1, stamp_ns: 3_250_000_000, origin_ns: 0, publish_ns: 7 }, q_wb: [0.0, 1.0, 0.0, 0.0], position_w_m: [0.1, -0.2, 1.5], ..Default::default() };
        let n = s.derive(&e, 7);
        let (_, bytes) = (0..n).map(|i| s.derived(i)).find(|(d, _)| d.channel == Channel::EstimatePose).unwrap();
        let mut r = Rd(bytes, 0);
        assert_eq!((r.u32(), r.u32()), (3, 250_000_000), "stamp: the message's own, (sec, nanosec)");
        assert_eq!(r.string(), WORLD);
        assert_eq!([r.f64(), r.f64(), r.f64()], [0.1, -0.2, 1.5]);
        assert_eq!([r.f64(), r.f64(), r.f64(), r.f64()], [1.0, 0.0, 0.0, 0.0], "x, y, z, w: ROS order, from our w-first");
        assert_eq!(4 + r.1, bytes.len());
    }

    #[test]
    fn the_push_arrow_is_drawn_while_a_force_is_commanded_and_deleted_after() {
        let mut s = Scene::new(setup());
        let mut actions = Vec::new();
        for (k, f) in [(0u64, 0.0), (200, 5.0), (400, 0.0)] {
            let r = ReferenceSetpoint {
                header: at(k * 1_000_000),
                q_wb: [1.0, 0.0, 0.0, 0.0],
                workpiece_q_wp: [1.0, 0.0, 0.0, 0.0],
                force_ref_p_n: [0.0, 0.0, -f],
                tip_target_b_m: [0.5, 0.0, 0.0],
                ..Default::default()
            };
            let n = s.derive(&r, r.header.publish_ns);
            let (_, bytes) = (0..n).rev().map(|i| s.derived(i)).find(|(d, _)| d.channel == Channel::Markers).unwrap();
            // The moving markers' array: its first marker is the arrow; read its action.
            let mut rd = Rd(bytes, 0);
            assert_eq!(rd.u32(), 2, "arrow and safety region");
            rd.u32();
            rd.u32();
            rd.string();
            assert_eq!(rd.string(), "push_reference");
            rd.u32();
            assert_eq!(rd.u32() as i32, marker::ARROW);
            actions.push(rd.u32() as i32);
        }
        assert_eq!(actions, [marker::DELETE, marker::ADD, marker::DELETE]);
    }
}
