//! Real-time mode: the plant ticks on CLOCK_MONOTONIC at its rate and stamps each raw frame's
//! `origin_ns` with the monotonic time it left; every other service reacts to what arrives,
//! without acknowledgements. The plant measures the end-to-end latency on each actuator frame
//! it receives: now − the origin of the newest sample behind it.

use crate::{drain, tick_time, Source, write_counters, Acks, Out, ServiceArgs, ServiceError, ServiceId, IDLE_INTERVAL, READY_TICK, TOPIC_QOS};
use omav_estimation::Meas;
use omav_wire::ethercat::Reading;
use omav_experiment::flight::{self, BridgeCore, ControllerCore, EkfCore, Freshness, TrajectoryCore};
use omav_experiment::{control_period, joint_state, plant_config, plant_control_inputs, Resolved};
use omav_messages::topics as t;
use omav_messages::*;
use omav_models::Arm;
use omav_plant::Plant;
use omav_runtime::{monotonic_ns, run_loop, LoopEnd, Ports};

/// The plant's wake-up interval: ticks start up to this late (an actuator frame wakes it at
/// once, so the latency it measures is not held up by its own sleep).
const PLANT_INTERVAL: core::time::Duration = core::time::Duration::from_micros(100);
/// The controller takes its estimate for lost past this silence (ns): two control periods
/// and a margin for the real-time jitter.
pub const ESTIMATE_TIMEOUT_NS: u64 = 12_000_000;
/// ... and its setpoint.
pub const SETPOINT_TIMEOUT_NS: u64 = 12_000_000;
/// The bridge takes the controller for lost past this silence (ns), then asks the flight
/// controller to hold: three control periods.
pub const CONTROL_TIMEOUT_NS: u64 = 15_000_000;
/// How often the controller and the bridge wake without an event to check their inputs'
/// age: a fifth of the failsafe's 20 ms bound.
const CONTROL_WATCH_INTERVAL: core::time::Duration = core::time::Duration::from_millis(2);
const BRIDGE_WATCH_INTERVAL: core::time::Duration = core::time::Duration::from_millis(2);
/// Below this much time to the next tick the plant sleeps rather than return to its WaitSet
/// (0: it always returns, so an arriving frame is seen at once).
const SPIN_NS: u64 = 0;

/// Latencies in 1 µs buckets up to 100 ms (one more bucket holds everything slower),
/// allocated once.
pub struct Histogram {
    counts: Vec<u32>,
    pub max_us: u64,
    pub n: u64,
}

impl Histogram {
    pub const BUCKETS: usize = 100_000;

    pub fn new() -> Self {
        Self { counts: vec![0; Self::BUCKETS + 1], max_us: 0, n: 0 }
    }

    pub fn add_ns(&mut self, ns: u64) {
        let us = ns / 1000;
        self.counts[(us as usize).min(Self::BUCKETS)] += 1;
        self.max_us = self.max_us.max(us);
        self.n += 1;
    }

    /// The q-quantile (µs), 0 when empty.
    pub fn quantile_us(&self, q: f64) -> u64 {
        if self.n == 0 {
            return 0;
        }
        let target = ((self.n as f64) * q).ceil().max(1.0) as u64;
        let mut acc = 0u64;
        for (i, c) in self.counts.iter().enumerate() {
            acc += *c as u64;
            if acc >= target {
                return i as u64;
            }
        }
        self.max_us
    }

    /// The counts per 1 µs bucket up to the largest sample (for plotting).
    pub fn buckets(&self) -> &[u32] {
        &self.counts[..=(self.max_us as usize).min(Self::BUCKETS)]
    }

    pub fn json(&self) -> serde_json::Value {
        serde_json::json!({"p50": self.quantile_us(0.5), "p90": self.quantile_us(0.9), "p99": self.quantile_us(0.99), "p999": self.quantile_us(0.999), "max": self.max_us, "samples": self.n})
    }
}

impl Default for Histogram {
    fn default() -> Self {
        Self::new()
    }
}

fn ports(args: &ServiceArgs, me: &str) -> Result<Ports, ServiceError> {
    Ok(Ports::new(&format!("omav-{me}"), &args.namespace)?)
}

/// Readiness until the first clock: the plant starts when every service is connected.
fn poke(seen: bool, acks: &mut Acks) -> Result<(), omav_runtime::RuntimeError> {
    if !seen {
        acks.ack(READY_TICK)?;
    }
    Ok(())
}

pub fn plant(res: &Resolved, args: &ServiceArgs) -> Result<LoopEnd, ServiceError> {
    let me = "plant";
    let p = ports(args, me)?;
    let wake = p.wake_listener(me)?;
    let mut plant = Plant::new(&plant_config(res, args.seed)).map_err(ServiceError::Plant)?;
    let mut o_clock = Out::new(&p, &t::SIM_CLOCK, &TOPIC_QOS, false, me)?;
    let mut o_ft = Out::new(&p, &t::HW_FT, &TOPIC_QOS, false, me)?;
    let mut o_imu = Out::new(&p, &t::HW_IMU, &TOPIC_QOS, false, me)?;
    let mut o_mocap = Out::new(&p, &t::HW_MOCAP, &TOPIC_QOS, false, me)?;
    let mut o_truth = Out::new(&p, &t::SIM_TRUTH, &TOPIC_QOS, false, me)?;
    let mut o_js = Out::new(&p, &t::ARM_JOINT_STATE, &TOPIC_QOS, false, me)?;
    let mut s_ack = p.subscriber(&t::SIM_ACK, &crate::ACK_QOS)?;
    let mut s_hw = p.subscriber(&t::HW_ACTUATORS, &TOPIC_QOS)?;
    let mut s_sp = p.subscriber(&t::REFERENCE_SETPOINT, &TOPIC_QOS)?;
    // sim-wire: the flight controller's MAVLink endpoint replaces hw/imu and hw/actuators.
    let wired = crate::wire::wired(&args.source);
    let fc_link = if wired { Some(crate::wire::bind_local()?) } else { None };
    if let Some(l) = &fc_link {
        crate::wire::publish_addr(&args.run_dir, crate::wire::FC_MAVLINK, l.local_addr()?)?;
    }
    let mut mav = crate::wire::MavEndpoint::new(crate::wire::COMP_FC);
    // ... the Rokubi on its EtherCAT wire replaces hw/ft ...
    let (ecat_link, ecat_raw, mut ecat) = match (wired, &args.ethercat_interface) {
        (true, Some(iface)) => {
            let raw = omav_runtime::RawLink::open(iface, omav_wire::ethercat::ETHERTYPE).map_err(|e| ServiceError::Wire(format!("EtherCAT on {iface}: {e} (a raw socket needs CAP_NET_RAW)")))?;
            (None, Some(raw), Some(crate::wire::EthercatWire::new(4711)))
        }
        (true, None) => {
            let (l, w) = crate::wire::EthercatWire::start(&args.run_dir, 4711)?;
            (Some(l), None, Some(w))
        }
        _ => (None, None, None),
    };
    // ... and the motion-capture system's NatNet server replaces hw/mocap.
    let mut natnet = if wired { Some(crate::wire::NatNetServer::start(&args.run_dir)?) } else { None };
    let mut imu_peer: Option<std::net::SocketAddr> = None;
    let (mut hb_at, mut hb_mode, mut wire_rejections, mut arm_commands) = (0u64, u8::MAX, 0u64, 0u64);
    let arm = Arm::new(&res.arm);
    let period = control_period(res);
    let dt_ns = (1e9 / res.plant.integration.rate_hz).round() as u64;
    let duration_s = args.duration_s.unwrap_or(res.scenario.duration_s);
    let n = (duration_s * res.plant.integration.rate_hz).round() as u64;
    let schedule = res.scenario.virtual_disturbance.clone();
    let all_ready = (1u32 << ServiceId::FtDriver as u32) | (1 << ServiceId::ImuDriver as u32) | (1 << ServiceId::MocapDriver as u32) | (1 << ServiceId::Ekf as u32) | (1 << ServiceId::Trajectory as u32) | (1 << ServiceId::Controller as u32) | (1 << ServiceId::Bridge as u32) | (1 << ServiceId::Recorder as u32) | (1 << ServiceId::Collector as u32);
    let mut ready = 0u32;
    let mut hist = Histogram::new();
    let (mut k, mut t0, mut late_ticks, mut arm_rejections) = (0u64, None::<u64>, 0u64, 0u64);
    let mut sp_last: Option<ReferenceSetpoint> = None;
    // The NatNet command socket is read at each wake-up (its requests are rare); only the
    // flight controller's link wakes the plant.
    let links: Vec<&omav_runtime::UdpLink> = fc_link.iter().chain(ecat_link.iter()).collect();
    let end = omav_runtime::run_loop_io_raw(&wake, &links, ecat_raw.as_ref(), PLANT_INTERVAL, || {
        if let Some(n) = natnet.as_mut() {
            n.serve()?;
        }
        if let (Some(w), Some(l)) = (ecat.as_mut(), ecat_link.as_ref()) {
            w.serve(l)?;
        }
        if let (Some(w), Some(r)) = (ecat.as_mut(), ecat_raw.as_ref()) {
            w.serve_raw(r)?;
        }
        drain(&mut s_ack, |a| {
            if a.tick == READY_TICK {
                ready |= 1 << a.service
            }
        })?;
        if ready & all_ready != all_ready {
            return Ok(true);
        }
        let start = *t0.get_or_insert_with(monotonic_ns);
        // What arrived: the latest actuator frame is applied at the next tick.
        drain(&mut s_hw, |h| {
            // Armed frames the flight controller flies only: before the estimator runs there is
            // no sample behind them, and a failsafe frame answers no sample.
            if h.armed == 1 && h.fc_mode == fc::OFFBOARD {
                hist.add_ns(monotonic_ns().saturating_sub(h.header.origin_ns));
            }
            plant.set_actuators(&h);
        })?;
        if let Some(link) = &fc_link {
            while let Some((h, m, from)) = mav.recv(link)? {
                if let Some(a) = omav_wire::mavlink::actuators_from_mavlink(&m) {
                    // The same checks the topic's subscriber makes: a NaN never reaches the rotors.
                    if a.validate().is_err() {
                        wire_rejections += 1;
                        continue;
                    }
                    if a.armed == 1 && a.fc_mode == fc::OFFBOARD {
                        hist.add_ns(monotonic_ns().saturating_sub(a.header.origin_ns));
                    }
                    plant.set_actuators(&a);
                } else if let Some((mode, off)) = omav_wire::mavlink::fc_command_mode(&m) {
                    plant.fc_command(mode, &off);
                } else if matches!(m, omav_wire::mavlink::MavMessage::OMAV_FC_COMMAND(_)) {
                    arm_commands += 1; // arming travels in the setpoint's `armed`; counted
                } else if h.component_id == crate::wire::COMP_IMU_DRIVER {
                    imu_peer = Some(from); // its heartbeat: where the telemetry goes
                }
            }
        }
        drain(&mut s_sp, |s| sp_last = Some(s))?;
        loop {
            let due = start + k * dt_ns;
            let now = monotonic_ns();
            if now < due {
                if due - now > SPIN_NS {
                    return Ok(true);
                }
                std::thread::sleep(core::time::Duration::from_nanos(due - now));
            } else if now > due + dt_ns {
                late_ticks += 1;
            }
            let out = plant.outputs();
            let stamp = out.clock.header.stamp_ns;
            let origin = monotonic_ns();
            let with_origin = |mut h: Header| {
                h.origin_ns = origin;
                h
            };
            if let Some(mut m) = out.ft {
                m.header = with_origin(m.header);
                match ecat.as_mut() {
                    Some(w) => w.set_reading(&m),
                    None => o_ft.send(m)?,
                }
            }
            if let Some(mut m) = out.imu {
                m.header = with_origin(m.header);
                match (&fc_link, imu_peer) {
                    (Some(link), Some(to)) => mav.send(link, &omav_wire::mavlink::imu_to_mavlink(&m), to),
                    (Some(_), None) => {} // no companion has said where yet
                    (None, _) => o_imu.send(m)?,
                }
            }
            if let (Some(link), Some(to)) = (&fc_link, imu_peer) {
                // The flight controller's heartbeat: at 10 Hz, and at once when its mode changes.
                if plant.fc.mode != hb_mode || origin.saturating_sub(hb_at) >= 100_000_000 {
                    hb_mode = plant.fc.mode;
                    hb_at = origin;
                    mav.send(link, &omav_wire::mavlink::heartbeat(plant.fc.mode, true), to);
                }
            }
            if let Some(mut m) = out.mocap {
                m.header = with_origin(m.header);
                match natnet.as_mut() {
                    Some(n) => n.send(&m, origin),
                    None => o_mocap.send(m)?,
                }
            }
            let mut tr = out.truth;
            tr.header = with_origin(tr.header);
            o_truth.send(tr)?;
            if k % period == 0 {
                let mut js = joint_state(&plant, k / period + 1, stamp);
                js.header = with_origin(js.header);
                o_js.send(js)?;
                let (d_v, tau_v) = flight::virtual_at(&schedule, tick_time(res, k));
                if let Some(sp) = &sp_last {
                    arm_rejections += plant_control_inputs(&mut plant, &arm, sp, &d_v, &tau_v) as u64;
                }
            }
            let mut c = out.clock;
            c.header = with_origin(c.header);
            o_clock.send(c)?;
            plant.advance();
            k += 1;
            if k >= n {
                return Ok(false);
            }
            if monotonic_ns() < start + k * dt_ns {
                return Ok(true);
            }
        }
    })?;
    let truth = plant.outputs().truth;
    write_counters(args, me, serde_json::json!({"arm_rejections": arm_rejections, "ticks": k, "late_ticks": late_ticks, "latency_e2e_us": hist.json(), "collisions": truth.collisions, "fc_offboard_losses": plant.fc.offboard_losses, "mavlink": if wired { mav.json() } else { serde_json::Value::Null }, "wire_rejections": wire_rejections, "fc_arm_commands": arm_commands, "natnet": natnet.as_ref().map(|n| serde_json::json!({"frames_sent": n.frames_sent, "request_errors": n.errors})), "ethercat_subdevice": ecat.as_ref().map(|w| crate::wire::subdevice_json(&w.device))}))?;
    Ok(end)
}

macro_rules! rt_driver {
    ($fn_name:ident, $name:literal, $id:expr, $core:ty, $hw_topic:expr, $s_topic:expr) => {
        pub fn $fn_name(_res: &Resolved, args: &ServiceArgs) -> Result<LoopEnd, ServiceError> {
            let me = $name;
            let p = ports(args, me)?;
            let wake = p.wake_listener(me)?;
            let mut core = <$core>::default();
            let mut s_clock = p.subscriber(&t::SIM_CLOCK, &TOPIC_QOS)?;
            let mut s_hw = p.subscriber(&$hw_topic, &TOPIC_QOS)?;
            let mut out = Out::new(&p, &$s_topic, &TOPIC_QOS, false, me)?;
            let mut acks = Acks::new(&p, $id, me)?;
            let (mut seen, mut now, mut rejections) = (false, 0u64, 0u64);
            let end = run_loop(&wake, IDLE_INTERVAL, || {
                poke(seen, &mut acks)?;
                drain(&mut s_clock, |c| {
                    seen = true;
                    now = now.max(c.header.stamp_ns);
                })?;
                while let Some(hw) = Source::next_frame(&mut s_hw)? {
                    match core.step(&hw, now.max(hw.header.stamp_ns)) {
                        Ok(mut s) => {
                            // The sample entered the stack when the plant sent it.
                            s.header.origin_ns = hw.header.origin_ns;
                            out.send(s)?
                        }
                        Err(_) => rejections += 1,
                    }
                }
                Ok(true)
            })?;
            write_counters(args, me, serde_json::json!({"rejections": rejections}))?;
            Ok(end)
        }
    };
}

rt_driver!(ft_driver, "ft-driver", ServiceId::FtDriver, omav_drivers::FtDriver, t::HW_FT, t::SENSORS_FT);
rt_driver!(imu_driver, "imu-driver", ServiceId::ImuDriver, omav_drivers::ImuDriver, t::HW_IMU, t::SENSORS_IMU);
rt_driver!(mocap_driver, "mocap-driver", ServiceId::MocapDriver, omav_drivers::MocapDriver, t::HW_MOCAP, t::SENSORS_MOCAP);

pub fn ekf(res: &Resolved, args: &ServiceArgs) -> Result<LoopEnd, ServiceError> {
    let me = "ekf";
    let p = ports(args, me)?;
    let wake = p.wake_listener(me)?;
    let mut core = EkfCore::new(res);
    let mut s_clock = p.subscriber(&t::SIM_CLOCK, &TOPIC_QOS)?;
    let mut s_ft = p.subscriber(&t::SENSORS_FT, &TOPIC_QOS)?;
    let mut s_imu = p.subscriber(&t::SENSORS_IMU, &TOPIC_QOS)?;
    let mut s_mocap = p.subscriber(&t::SENSORS_MOCAP, &TOPIC_QOS)?;
    let mut s_js = p.subscriber(&t::ARM_JOINT_STATE, &TOPIC_QOS)?;
    let mut s_cw = p.subscriber(&t::CONTROL_WRENCH, &TOPIC_QOS)?;
    let mut o_est = Out::new(&p, &t::ESTIMATE_STATE, &TOPIC_QOS, false, me)?;
    let mut acks = Acks::new(&p, ServiceId::Ekf, me)?;
    let period = control_period(res);
    let mut seen = false;
    // The flight's calibration, kept in the run directory: a restarted EKF re-initialises
    // from the current sensors but cannot redo the tare or the thrust calibration in the air.
    let cal_path = args.run_dir.join("ekf-calibration.json");
    let mut cal_saved = false;
    if args.restart > 0 {
        if let Some(c) = std::fs::read_to_string(&cal_path).ok().and_then(|t| serde_json::from_str::<omav_estimation::service::Calibration>(&t).ok()) {
            core.est.restore(&c);
            cal_saved = true;
        }
    }
    let mut save_cal = |core: &EkfCore| {
        if !cal_saved {
            if let Some(c) = core.est.calibration() {
                cal_saved = true;
                if let Ok(t) = serde_json::to_string(&c) {
                    let _ = std::fs::write(&cal_path, t);
                }
            }
        }
    };
    // A control tick's step waits for that tick's FT sample (one driver hop behind the
    // clock), at most FT_WAIT_NS: stepping without it would make every command answer a
    // sample a millisecond old.
    const FT_WAIT_NS: u64 = 400_000;
    let (mut last_ft_stamp, mut due): (u64, Option<(u64, u64)>) = (0, None);
    let end = run_loop(&wake, IDLE_INTERVAL, || {
        poke(seen, &mut acks)?;
        drain(&mut s_cw, |w| core.on_wrench(&w))?;
        drain(&mut s_ft, |m| {
            last_ft_stamp = last_ft_stamp.max(m.header.stamp_ns);
            core.push(Meas::Ft(m))
        })?;
        drain(&mut s_imu, |m| core.push(Meas::Imu(m)))?;
        drain(&mut s_mocap, |m| core.push(Meas::Mocap(m)))?;
        drain(&mut s_js, |j| core.on_joint_state(&j))?;
        while let Some(c) = s_clock.receive()? {
            seen = true;
            if c.tick % period == 0 {
                if let Some((stamp, _)) = due.take() {
                    // A newer tick came before the sample: step the old one now.
                    if let Some(e) = core.step(stamp) {
                        o_est.send(e)?;
                        save_cal(&core);
                    }
                }
                due = Some((c.header.stamp_ns, monotonic_ns() + FT_WAIT_NS));
            }
        }
        if let Some((stamp, by)) = due {
            if last_ft_stamp >= stamp || monotonic_ns() >= by {
                due = None;
                if let Some(e) = core.step(stamp) {
                    o_est.send(e)?;
                    save_cal(&core);
                }
            }
        }
        Ok(true)
    })?;
    let rejected = core.est.ekf.as_ref().map(|e| e.stats.rejected()).unwrap_or(0) + core.est.stats.invalid + core.est.stats.overflow;
    write_counters(args, me, serde_json::json!({"rejected": rejected}))?;
    Ok(end)
}

pub fn trajectory(res: &Resolved, args: &ServiceArgs) -> Result<LoopEnd, ServiceError> {
    let me = "trajectory";
    let p = ports(args, me)?;
    let wake = p.wake_listener(me)?;
    let mut core = TrajectoryCore::new(res);
    let mut s_clock = p.subscriber(&t::SIM_CLOCK, &TOPIC_QOS)?;
    let mut o_sp = Out::new(&p, &t::REFERENCE_SETPOINT, &TOPIC_QOS, false, me)?;
    let mut o_arm = Out::new(&p, &t::ARM_COMMAND, &TOPIC_QOS, false, me)?;
    let mut acks = Acks::new(&p, ServiceId::Trajectory, me)?;
    let moving_arm = !matches!(Arm::new(&res.arm).kind, omav_models::ArmKind::Stick(_));
    let period = control_period(res);
    let mut seen = false;
    let end = run_loop(&wake, IDLE_INTERVAL, || {
        poke(seen, &mut acks)?;
        while let Some(c) = s_clock.receive()? {
            seen = true;
            if c.tick % period == 0 {
                let (mut spm, _) = core.step(tick_time(res, c.tick), c.header.stamp_ns);
                spm.header.origin_ns = c.header.origin_ns;
                o_sp.send(spm)?;
                if moving_arm {
                    o_arm.send(ArmCommand { header: spm.header, tip_target_b_m: spm.tip_target_b_m })?;
                }
            }
        }
        Ok(true)
    })?;
    Ok(end)
}

pub fn controller(res: &Resolved, args: &ServiceArgs) -> Result<LoopEnd, ServiceError> {
    let me = "controller";
    let p = ports(args, me)?;
    let wake = p.wake_listener(me)?;
    let mut core = ControllerCore::new(res);
    let mut s_est = p.subscriber(&t::ESTIMATE_STATE, &TOPIC_QOS)?;
    let mut s_sp = p.subscriber(&t::REFERENCE_SETPOINT, &TOPIC_QOS)?;
    let mut s_truth = p.subscriber(&t::SIM_TRUTH, &TOPIC_QOS)?;
    let mut s_js = p.subscriber(&t::ARM_JOINT_STATE, &TOPIC_QOS)?;
    let mut s_mode = p.subscriber(&t::SYSTEM_MODE, &TOPIC_QOS)?;
    let mut o_cw = Out::new(&p, &t::CONTROL_WRENCH, &TOPIC_QOS, false, me)?;
    let mut acks = Acks::new(&p, ServiceId::Controller, me)?;
    let (mut est, mut truth, mut sp): (Option<EstimateState>, Option<SimTruth>, Option<ReferenceSetpoint>) = (None, None, None);
    let period_ns = (1e9 / res.scenario.control_rate_hz).round() as u64;
    let mut last_stamp = u64::MAX;
    // Arrival times (monotonic) of the newest estimate and setpoint, and of the last step.
    let (mut est_at, mut sp_at, mut stepped_at) = (None::<u64>, None::<u64>, 0u64);
    let mut supervisor_lost = 0u32;
    let end = run_loop(&wake, CONTROL_WATCH_INTERVAL, || {
        poke(sp.is_some(), &mut acks)?;
        let now = monotonic_ns();
        let mut new_sp = false;
        drain(&mut s_sp, |s| {
            sp = Some(s);
            new_sp = true;
            sp_at = Some(now);
        })?;
        let mut new_est = None;
        drain(&mut s_est, |e| new_est = Some(e))?;
        drain(&mut s_truth, |x| truth = Some(x))?;
        drain(&mut s_js, |j| core.on_joint_state(&j))?;
        let mut mode_changed = false;
        drain(&mut s_mode, |m| {
            mode_changed |= m.reason != supervisor_lost;
            supervisor_lost = m.reason;
        })?;
        if new_est.is_some() {
            est = new_est;
            est_at = Some(now);
        }
        let fresh = Freshness {
            now_mono_ns: now,
            estimate_stale: est_at.is_some_and(|a| now.saturating_sub(a) > ESTIMATE_TIMEOUT_NS),
            setpoint_stale: sp_at.is_some_and(|a| now.saturating_sub(a) > SETPOINT_TIMEOUT_NS),
            supervisor_lost,
        };
        // A new estimate triggers the step; before the estimator runs, the setpoint does. With
        // the estimate lost, the setpoint, a change of mode, or a control period of silence
        // does (the failsafe must act without it).
        let est_lost = fresh.estimate_stale || supervisor_lost & omav_messages::lost::ESTIMATE != 0;
        let silent = now.saturating_sub(stepped_at) >= period_ns;
        let trigger = match (&new_est, est.is_none() && new_sp) {
            (Some(e), _) if !est_lost => Some(e.header.stamp_ns),
            (None, true) => sp.map(|s| s.header.stamp_ns),
            _ if est.is_some() && (est_lost || fresh.setpoint_stale) && (new_sp || mode_changed || silent) => Some(if last_stamp == u64::MAX { 0 } else { last_stamp + period_ns }),
            _ => None,
        };
        if let (Some(stamp), Some(s)) = (trigger, sp.as_ref()) {
            if stamp != last_stamp {
                last_stamp = stamp;
                stepped_at = now;
                let (cw, _) = core.step_guarded(stamp, est.as_ref(), truth.as_ref(), s, &fresh);
                o_cw.send(cw)?;
            }
        }
        Ok(true)
    })?;
    Ok(end)
}

pub fn bridge(res: &Resolved, args: &ServiceArgs) -> Result<LoopEnd, ServiceError> {
    let me = "actuator-bridge";
    let p = ports(args, me)?;
    let wake = p.wake_listener(me)?;
    let mut core = BridgeCore::new(res);
    let mut s_cw = p.subscriber(&t::CONTROL_WRENCH, &TOPIC_QOS)?;
    let mut s_mode = p.subscriber(&t::SYSTEM_MODE, &TOPIC_QOS)?;
    let wired = crate::wire::wired(&args.source);
    // sim-wire: the frames go to the flight controller as MAVLink, not on hw/actuators.
    let mut o_hw = if wired { None } else { Some(Out::new(&p, &t::HW_ACTUATORS, &TOPIC_QOS, false, me)?) };
    let fc_link = if wired { Some((crate::wire::bind_local()?, crate::wire::wait_addr(&args.run_dir, crate::wire::FC_MAVLINK)?)) } else { None };
    let mut mav = crate::wire::MavEndpoint::new(crate::wire::COMP_BRIDGE);
    let mut asked: (u8, u8) = (u8::MAX, u8::MAX);
    let mut send_hw = |hw: HwActuators, mav: &mut crate::wire::MavEndpoint| -> Result<(), omav_runtime::RuntimeError> {
        match (&mut o_hw, &fc_link) {
            (Some(o), _) => o.send(hw)?,
            (None, Some((link, fc))) => {
                // An arming or failsafe command on each change of what is asked, then the frame.
                if (hw.armed, hw.fc_mode) != asked {
                    asked = (hw.armed, hw.fc_mode);
                    mav.send(link, &omav_wire::mavlink::fc_command(hw.header.stamp_ns, hw.armed == 1, hw.fc_mode, &hw.hold_offset_w_m), *fc);
                }
                let mut h = hw;
                h.header.publish_ns = monotonic_ns();
                mav.send(link, &omav_wire::mavlink::actuators_to_mavlink(&h), *fc);
            }
            (None, None) => {}
        }
        Ok(())
    };
    let mut o_cmd = Out::new(&p, &t::ACTUATORS_COMMAND, &TOPIC_QOS, false, me)?;
    let mut acks = Acks::new(&p, ServiceId::Bridge, me)?;
    let dt_ns = (1e9 / res.plant.integration.rate_hz).round() as u64;
    let period_ns = (1e9 / res.scenario.control_rate_hz).round() as u64;
    let mut seen = false;
    let mut supervisor_lost = 0u32;
    // The newest wrench's stamp and arrival (monotonic), and the last failsafe frame sent.
    let (mut last_stamp, mut last_at, mut failsafe_at) = (0u64, None::<u64>, 0u64);
    let end = run_loop(&wake, BRIDGE_WATCH_INTERVAL, || {
        poke(seen, &mut acks)?;
        let mut controller_lost_news = false;
        drain(&mut s_mode, |m| {
            controller_lost_news |= m.reason & omav_messages::lost::CONTROL != 0 && supervisor_lost & omav_messages::lost::CONTROL == 0;
            supervisor_lost = m.reason;
        })?;
        let now = monotonic_ns();
        let mut got = false;
        while let Some(cw) = s_cw.receive()? {
            seen = true;
            got = true;
            last_stamp = cw.header.stamp_ns;
            last_at = Some(now);
            let tick = cw.header.stamp_ns / dt_ns;
            let b = core.step_guarded(tick_time(res, tick), cw.header.stamp_ns, &cw, supervisor_lost);
            if let Some(hw) = b.hw {
                send_hw(hw, &mut mav)?;
            }
            o_cmd.send(b.command)?;
        }
        // The controller silent past its timeout, or the supervisor says it is gone: the
        // flight controller holds, frame by frame at the control rate. No supervisor needed.
        if let (false, Some(at)) = (got, last_at) {
            let silent = now.saturating_sub(at);
            if (silent > CONTROL_TIMEOUT_NS || controller_lost_news) && now.saturating_sub(failsafe_at) >= period_ns.min(silent) {
                failsafe_at = now;
                let stamp = last_stamp + silent;
                if let Some(b) = core.timeout(tick_time(res, stamp / dt_ns), stamp, supervisor_lost) {
                    if let Some(hw) = b.hw {
                        send_hw(hw, &mut mav)?;
                    }
                    o_cmd.send(b.command)?;
                }
            }
        }
        Ok(true)
    })?;
    drop(send_hw);
    write_counters(args, me, serde_json::json!({"rejections": core.rejections, "mavlink": if wired { mav.json() } else { serde_json::Value::Null }}))?;
    Ok(end)
}

/// `imu-driver` on the wire: HIGHRES_IMU and the flight controller's heartbeat from its
/// MAVLink endpoint, through the same driver core as the topic's frames. Its own heartbeat
/// (1 Hz) tells the flight controller where to send.
pub fn imu_driver_wire(_res: &Resolved, args: &ServiceArgs) -> Result<LoopEnd, ServiceError> {
    let me = "imu-driver";
    let p = ports(args, me)?;
    let wake = p.wake_listener(me)?;
    let mut core = omav_drivers::ImuDriver::default();
    let mut s_clock = p.subscriber(&t::SIM_CLOCK, &TOPIC_QOS)?;
    let mut out = Out::new(&p, &t::SENSORS_IMU, &TOPIC_QOS, false, me)?;
    let mut acks = Acks::new(&p, ServiceId::ImuDriver, me)?;
    let link = crate::wire::bind_local()?;
    let fc = crate::wire::wait_addr(&args.run_dir, crate::wire::FC_MAVLINK)?;
    let mut mav = crate::wire::MavEndpoint::new(crate::wire::COMP_IMU_DRIVER);
    let mut link_out = LinkOut::new(&p, omav_messages::link::MAVLINK_FC, me)?;
    let hb = omav_wire::mavlink::companion_heartbeat();
    mav.send(&link, &hb, fc);
    let (mut seen, mut now, mut rejections, mut hb_at, mut fc_mode) = (false, 0u64, 0u64, monotonic_ns(), fc::OFFBOARD);
    let end = omav_runtime::run_loop_io(&wake, &[&link], IDLE_INTERVAL, || {
        poke(seen, &mut acks)?;
        drain(&mut s_clock, |c| {
            seen = true;
            now = now.max(c.header.stamp_ns);
        })?;
        let t = monotonic_ns();
        if t.saturating_sub(hb_at) >= 1_000_000_000 {
            hb_at = t;
            mav.send(&link, &hb, fc);
        }
        let st = mav.stats;
        link_out.report(if st.frames > 0 { omav_messages::link::UP } else { omav_messages::link::CONNECTING }, st.frames, st.errors(), st.frames_lost, 0)?;
        while let Some((_, m, _)) = mav.recv(&link)? {
            if let Some(mode) = omav_wire::mavlink::fc_mode_of(&m) {
                fc_mode = mode;
            } else if let Some(mut hw) = omav_wire::mavlink::imu_from_mavlink(&m, fc_mode) {
                // The sample entered the stack when this driver received it.
                hw.header.origin_ns = monotonic_ns();
                match core.step(&hw, now.max(hw.header.stamp_ns)) {
                    Ok(mut s) => {
                        s.header.origin_ns = hw.header.origin_ns;
                        out.send(s)?
                    }
                    Err(_) => rejections += 1,
                }
            }
        }
        Ok(true)
    })?;
    write_counters(args, me, serde_json::json!({"rejections": rejections, "mavlink": mav.json()}))?;
    Ok(end)
}

/// `mocap-driver` on the wire: a NatNet 4.1 client. It connects (NAT_CONNECT, again each
/// second until the server answers), asks for the model description to find the vehicle's
/// rigid body by name, then converts that body's frames through the same driver core as the
/// topic's. Gaps, stale frames and untracked or missing bodies are counted, never passed on.
pub fn mocap_driver_wire(_res: &Resolved, args: &ServiceArgs) -> Result<LoopEnd, ServiceError> {
    use omav_wire::natnet as nn;
    let me = "mocap-driver";
    let p = ports(args, me)?;
    let wake = p.wake_listener(me)?;
    let mut core = omav_drivers::MocapDriver::default();
    let mut s_clock = p.subscriber(&t::SIM_CLOCK, &TOPIC_QOS)?;
    let mut out = Out::new(&p, &t::SENSORS_MOCAP, &TOPIC_QOS, false, me)?;
    let mut acks = Acks::new(&p, ServiceId::MocapDriver, me)?;
    let link = crate::wire::bind_local()?;
    let server = crate::wire::wait_addr(&args.run_dir, crate::wire::NATNET)?;
    let mut buf = Vec::with_capacity(512);
    let mut rx = vec![0u8; nn::MAX_PACKET];
    let mut stats = nn::StreamStats::default();
    let mut link_out = LinkOut::new(&p, omav_messages::link::NATNET_MOCAP, me)?;
    let (mut seen, mut now, mut rejections, mut asked_at, mut body) = (false, 0u64, 0u64, 0u64, None::<i32>);
    let mut connected = false;
    let io = |e: std::io::Error| omav_runtime::RuntimeError::Io { topic: "natnet", reason: e.to_string() };
    let end = omav_runtime::run_loop_io(&wake, &[&link], IDLE_INTERVAL, || {
        poke(seen, &mut acks)?;
        drain(&mut s_clock, |c| {
            seen = true;
            now = now.max(c.header.stamp_ns);
        })?;
        let st = stats;
        link_out.report(if body.is_some() { omav_messages::link::UP } else { omav_messages::link::CONNECTING }, st.frames, st.errors + st.stale + st.untracked + st.missing_body, st.frames_lost, 0)?;
        let t = monotonic_ns();
        if body.is_none() && t.saturating_sub(asked_at) >= 1_000_000_000 {
            asked_at = t;
            if connected {
                buf.clear();
                buf.extend_from_slice(&nn::NAT_REQUEST_MODELDEF.to_le_bytes());
                buf.extend_from_slice(&[0, 0]);
            } else {
                nn::encode_connect(&mut buf);
            }
            let _ = link.send_to(&buf, server);
        }
        while let Some((n, _)) = link.try_recv(&mut rx).map_err(io)? {
            let d = &rx[..n];
            match nn::split(d).map(|(id, _)| id) {
                Ok(nn::NAT_SERVERINFO) if nn::decode_serverinfo(d).is_ok() => {
                    connected = true;
                    asked_at = 0; // ask for the model at once
                }
                Ok(nn::NAT_MODELDEF) => {
                    if let Ok(bodies) = nn::decode_modeldef(d) {
                        body = bodies.iter().find(|(_, name)| name == crate::wire::MOCAP_BODY_NAME).map(|(id, _)| *id);
                    }
                }
                Ok(nn::NAT_FRAMEOFDATA) => {
                    let Some(id) = body else { continue };
                    if let Some(mut hw) = stats.receive(d, id) {
                        hw.header.origin_ns = monotonic_ns();
                        match core.step(&hw, now.max(hw.header.stamp_ns)) {
                            Ok(mut s) => {
                                s.header.origin_ns = hw.header.origin_ns;
                                out.send(s)?
                            }
                            Err(_) => rejections += 1,
                        }
                    }
                }
                _ => stats.errors += 1,
            }
        }
        Ok(true)
    })?;
    let s = stats;
    write_counters(args, me, serde_json::json!({"rejections": rejections, "natnet": {"connected": connected, "body_found": body.is_some(), "frames": s.frames, "gaps": s.gaps, "frames_lost": s.frames_lost, "stale": s.stale, "untracked": s.untracked, "missing_body": s.missing_body, "errors": s.errors}}))?;
    Ok(end)
}

/// A wire driver's `system/link` publisher, at most every 100 ms.
struct LinkOut {
    out: Out<LinkStatus>,
    link: u8,
    at: u64,
}

impl LinkOut {
    fn new(p: &Ports, link: u8, me: &str) -> Result<Self, ServiceError> {
        Ok(Self { out: Out::new(p, &t::SYSTEM_LINK, &crate::LINK_QOS, false, me)?, link, at: 0 })
    }

    fn report(&mut self, state: u8, frames: u64, errors: u64, lost: u64, wkc_errors: u64) -> Result<(), omav_runtime::RuntimeError> {
        let now = monotonic_ns();
        if now.saturating_sub(self.at) < 100_000_000 {
            return Ok(());
        }
        self.at = now;
        let c = |v: u64| v.min(u32::MAX as u64) as u32;
        self.out.send(LinkStatus { header: Header { seq: 0, stamp_ns: now, origin_ns: now, publish_ns: now }, link: self.link, state, frames, errors: c(errors), lost: c(lost), wkc_errors: c(wkc_errors) })
    }
}

/// `ft-driver` on the wire: the Rokubi over EtherCAT through ethercrab
/// (`crate::ethercat_master`). One sample per simulated tick goes out, stamped with the tick;
/// a lost cycle, a working counter other than 3, or a sensor error bit is counted and the
/// sample dropped; a saturated sample goes out marked saturated (the EKF skips it).
pub fn ft_driver_wire(_res: &Resolved, args: &ServiceArgs) -> Result<LoopEnd, ServiceError> {
    use crate::ethercat_master::{Cycle, EXPECTED_WKC, VOID};
    let me = "ft-driver";
    let p = ports(args, me)?;
    let wake = p.wake_listener(me)?;
    let mut core = omav_drivers::FtDriver::default();
    let mut s_clock = p.subscriber(&t::SIM_CLOCK, &TOPIC_QOS)?;
    let mut out = Out::new(&p, &t::SENSORS_FT, &TOPIC_QOS, false, me)?;
    let mut acks = Acks::new(&p, ServiceId::FtDriver, me)?;
    let transport = match &args.ethercat_interface {
        Some(i) => crate::ethercat_master::Transport::Interface(i.clone()),
        None => crate::ethercat_master::Transport::Udp(crate::wire::wait_addr(&args.run_dir, crate::wire::ETHERCAT)?),
    };
    let cycles = crate::ethercat_master::start(transport)?;
    let mut link_out = LinkOut::new(&p, omav_messages::link::ETHERCAT_FT, me)?;
    let (mut seen, mut now, mut last_sent, mut rejections) = (false, 0u64, 0u64, 0u64);
    let (mut op, mut ident, mut n_cycles, mut lost, mut wkc_errors, mut sensor_errors, mut saturated, mut failed) = (false, (0u32, 0u32, 0u32), 0u64, 0u64, 0u64, 0u64, 0u64, None::<&str>);
    let mut newest: Option<Reading> = None;
    let (mut rate_hz, mut tare) = (0i16, [0f32; 6]);
    let end = run_loop(&wake, IDLE_INTERVAL, || {
        poke(seen, &mut acks)?;
        drain(&mut s_clock, |c| {
            seen = true;
            now = now.max(c.header.stamp_ns);
        })?;
        while let Ok(c) = cycles.try_recv() {
            match c {
                Cycle::Op { vendor, product, serial, rate_hz: r, tare: t } => {
                    op = true;
                    ident = (vendor, product, serial);
                    rate_hz = r;
                    tare = t;
                }
                Cycle::Data { reading, wkc } => {
                    n_cycles += 1;
                    if wkc != EXPECTED_WKC {
                        wkc_errors += 1;
                    } else if reading.warnings_errors_fatals & VOID != 0 {
                        sensor_errors += 1;
                    } else {
                        newest = Some(reading);
                    }
                }
                Cycle::Lost => lost += 1,
                Cycle::Failed(why) => failed = Some(why),
            }
        }
        let state = if op { omav_messages::link::UP } else if failed.is_some() { omav_messages::link::DOWN } else { omav_messages::link::CONNECTING };
        link_out.report(state, n_cycles, sensor_errors, lost, wkc_errors)?;
        // One sample per tick: the newest cycle's.
        if let (Some(r), true) = (newest.take(), now > last_sent) {
            last_sent = now;
            let d = |v: &[f32; 3]| [v[0] as f64, v[1] as f64, v[2] as f64];
            if r.force_torque_saturated != 0 {
                saturated += 1;
            }
            let origin = monotonic_ns();
            let hw = HwFt { header: Header { seq: 0, stamp_ns: now, origin_ns: origin, publish_ns: origin }, force_s_n: d(&r.force_n), torque_s_nm: d(&r.torque_nm), status: r.warnings_errors_fatals, saturated: (r.force_torque_saturated != 0) as u8 };
            match core.step(&hw, now) {
                Ok(mut s) => {
                    s.header.origin_ns = origin;
                    out.send(s)?
                }
                Err(_) => rejections += 1,
            }
        }
        Ok(true)
    })?;
    write_counters(args, me, serde_json::json!({"rejections": rejections, "ethercat": {"op": op, "rate_hz": rate_hz, "tare": tare, "vendor": ident.0, "product": ident.1, "serial": ident.2, "cycles": n_cycles, "lost": lost, "wkc_errors": wkc_errors, "sensor_errors": sensor_errors, "saturated": saturated, "failed": failed}}))?;
    Ok(end)
}
