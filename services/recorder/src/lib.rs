//! `recorder`: every topic the set publishes to MCAP, with the encoding `omav experiment
//! --log` uses (ROS 2 schemas, CDR, zstd chunks). Its one decision: a tick is acknowledged
//! once its clock is logged, and the clock is drained last (everything of its tick was sent
//! before it). A restarted recorder starts a new file, so the first one stays whole. The
//! open chunk is closed and written out every [`FLUSH_PERIOD_NS`]: a recorder killed mid-run
//! loses at most that much (`omav log recover` makes the rest an indexed file again). A file
//! holds at most [`SEGMENT_PERIOD_NS`] of the run, then the next one starts: an MCAP
//! writer keeps its summary's chunk index in memory until the file is finished (≈ 1 kB per
//! chunk, 2 chunks a second: 8 MB an hour, a recorder's RSS growing by a third), and a
//! finished file is safe from whatever happens next.

use omav_experiment::Resolved;
use omav_kit::{drain, open, Acks, Ready, Service, ServiceArgs, ServiceError, IDLE_INTERVAL};
use omav_messages::topics as t;
use omav_runtime::{run_loop, LoopEnd};
use std::os::unix::fs::OpenOptionsExt;

/// How often the open chunk is closed and written out (ns of monotonic time).
pub const FLUSH_PERIOD_NS: u64 = 500_000_000;

/// Large blocks (each file's zstd context, ≈ 1.6 MB, and its chunk buffers) always from
/// their own mappings, returned to the kernel when freed. With glibc's default sliding
/// threshold, the first freed context moved the threshold above its size, the next ones came
/// from the heap, and each file's left a hole its successor's small allocations fragmented:
/// in the soak the recorder's RSS grew by one context (1.6 MB) at each new file.
fn fixed_mmap_threshold() {
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    {
        const THRESHOLD_BYTES: i32 = 256 * 1024;
        // SAFETY: mallopt only sets the allocator's tuning and is thread-safe (glibc takes
        // the arenas' locks); called before this process's loop allocates anything large.
        let ok = unsafe { libc::mallopt(libc::M_MMAP_THRESHOLD, THRESHOLD_BYTES) };
        if ok != 1 {
            tracing::warn!("mallopt(M_MMAP_THRESHOLD) refused: the allocator's default threshold stays");
        }
    }
}

/// How much of the run one file holds (ns of monotonic time), then the next one starts.
pub const SEGMENT_PERIOD_NS: u64 = 300_000_000_000;

/// A log file's name: `run.mcap`, a restarted recorder's `run.R.mcap`, and a later segment
/// of either `run[.R].segK.mcap`.
pub fn log_file_name(restart: u32, segment: u32) -> String {
    match (restart, segment) {
        (0, 0) => "run.mcap".into(),
        (r, 0) => format!("run.{r}.mcap"),
        (0, k) => format!("run.seg{k}.mcap"),
        (r, k) => format!("run.{r}.seg{k}.mcap"),
    }
}

/// The (restart, segment) of a log file's name, if it is one ([`log_file_name`]); the
/// order of a run's files is theirs.
pub fn parse_log_file_name(name: &str) -> Option<(u32, u32)> {
    let rest = name.strip_prefix("run")?.strip_suffix(".mcap")?;
    let (rest, segment) = match rest.rsplit_once(".seg") {
        Some((r, k)) => (r, k.parse().ok().filter(|k| *k > 0)?),
        None => (rest, 0),
    };
    let restart = match rest {
        "" => 0,
        r => r.strip_prefix('.')?.parse().ok().filter(|r| *r > 0)?,
    };
    Some((restart, segment))
}

/// A new log file with the run's metadata. A new file only, never through a symlink: a
/// planted file or link at the path is refused.
fn open_log(res: &Resolved, args: &ServiceArgs, segment: u32) -> Result<omav_log::McapLog<std::io::BufWriter<std::fs::File>>, ServiceError> {
    let path = args.run_dir.join(log_file_name(args.restart, segment));
    let f = std::fs::OpenOptions::new().write(true).create_new(true).mode(0o600).custom_flags(libc::O_NOFOLLOW).open(&path).map_err(|source| ServiceError::File { path: path.clone(), source })?;
    let log_err = |e: omav_log::LogError| ServiceError::core(Service::Recorder, e);
    let mut mcap = omav_log::McapLog::with_scene(std::io::BufWriter::new(f), omav_experiment::scene_setup(res)).map_err(log_err)?;
    for (name, pairs) in omav_experiment::run_metadata(res, args.seed, "process set") {
        mcap.metadata(&name, pairs).map_err(log_err)?;
    }
    Ok(mcap)
}

/// `recorder`: every topic to MCAP, with the encoding `omav experiment --log` uses.
pub fn run(res: &Resolved, args: &ServiceArgs) -> Result<LoopEnd, ServiceError> {
    let me = Service::Recorder.name();
    fixed_mmap_threshold();
    let (p, wake) = open(args, me)?;
    // A restarted recorder starts a new file: the first one stays whole.
    let log_err = |e: omav_log::LogError| ServiceError::core(Service::Recorder, e);
    let mut mcap = open_log(res, args, 0)?;
    let (mut segment, mut segment_at) = (0u32, omav_runtime::monotonic_ns());
    macro_rules! sub {
        ($c:expr, $ty:ty) => {
            p.subscriber(&$c, omav_kit::qos_of($c.name))?
        };
    }
    // One subscriber per topic the set publishes (the acks are the lockstep's, not data).
    let mut s_clock = sub!(t::SIM_CLOCK, SimClock);
    let mut s_hw_ft = sub!(t::HW_FT, HwFt);
    let mut s_hw_imu = sub!(t::HW_IMU, HwImu);
    let mut s_hw_mocap = sub!(t::HW_MOCAP, HwMocap);
    let mut s_hw_act = sub!(t::HW_ACTUATORS, HwActuators);
    let mut s_ft = sub!(t::SENSORS_FT, SensorsFt);
    let mut s_imu = sub!(t::SENSORS_IMU, SensorsImu);
    let mut s_mocap = sub!(t::SENSORS_MOCAP, SensorsMocap);
    let mut s_workpieces = sub!(t::SENSORS_WORKPIECES, SensorsWorkpieces);
    let mut s_js = sub!(t::ARM_JOINT_STATE, ArmJointState);
    let mut s_arm = sub!(t::ARM_COMMAND, ArmCommand);
    let mut s_sp = sub!(t::REFERENCE_SETPOINT, ReferenceSetpoint);
    let mut s_est = sub!(t::ESTIMATE_STATE, EstimateState);
    let mut s_cw = sub!(t::CONTROL_WRENCH, ControlWrench);
    let mut s_cmd = sub!(t::ACTUATORS_COMMAND, ActuatorsCommand);
    let mut s_mode = sub!(t::SYSTEM_MODE, SystemMode);
    let mut s_health = sub!(t::SYSTEM_HEALTH, SystemHealth);
    let mut s_link = sub!(t::SYSTEM_LINK, LinkStatus);
    let mut s_truth = sub!(t::SIM_TRUTH, SimTruth);
    let mut acks = Acks::new(&p, Service::Recorder.id(), me)?;
    let mut ready = Ready::default();
    let mut first_err = None;
    let mut pending_ack: Option<u64> = None;
    let mut flushed_at = omav_runtime::monotonic_ns();
    let mut body = |mcap: &mut omav_log::McapLog<_>| -> Result<bool, omav_runtime::RuntimeError> {
        ready.poke(&mut acks)?;
        macro_rules! rec {
            ($s:expr, $topic:expr) => {
                drain(&mut $s, |m| {
                    if let Err(e) = mcap.log(&$topic, &m) {
                        first_err.get_or_insert(e);
                    }
                })?;
            };
        }
        rec!(s_hw_ft, t::HW_FT);
        rec!(s_hw_imu, t::HW_IMU);
        rec!(s_hw_mocap, t::HW_MOCAP);
        rec!(s_ft, t::SENSORS_FT);
        rec!(s_imu, t::SENSORS_IMU);
        rec!(s_mocap, t::SENSORS_MOCAP);
        rec!(s_workpieces, t::SENSORS_WORKPIECES);
        rec!(s_truth, t::SIM_TRUTH);
        rec!(s_mode, t::SYSTEM_MODE);
        rec!(s_health, t::SYSTEM_HEALTH);
        rec!(s_link, t::SYSTEM_LINK);
        rec!(s_js, t::ARM_JOINT_STATE);
        rec!(s_est, t::ESTIMATE_STATE);
        rec!(s_sp, t::REFERENCE_SETPOINT);
        rec!(s_arm, t::ARM_COMMAND);
        rec!(s_cw, t::CONTROL_WRENCH);
        rec!(s_hw_act, t::HW_ACTUATORS);
        rec!(s_cmd, t::ACTUATORS_COMMAND);
        // The clock last: everything of its tick was sent before it.
        drain(&mut s_clock, |c| {
            if let Err(e) = mcap.log(&t::SIM_CLOCK, &c) {
                first_err.get_or_insert(e);
            }
            pending_ack = Some(c.tick);
        })?;
        if let Some(k) = pending_ack.take() {
            ready.seen = true;
            acks.ack(k)?;
        }
        let now = omav_runtime::monotonic_ns();
        if now.saturating_sub(flushed_at) >= FLUSH_PERIOD_NS {
            flushed_at = now;
            if let Err(e) = mcap.flush() {
                first_err.get_or_insert(e);
            }
        }
        if now.saturating_sub(segment_at) >= SEGMENT_PERIOD_NS {
            segment_at = now;
            // The next file first: if it cannot be made, this one goes on (nothing lost;
            // tried again a period later).
            match open_log(res, args, segment + 1) {
                Ok(next) => {
                    segment += 1;
                    tracing::info!(segment, "log segment started");
                    if let Err(e) = std::mem::replace(mcap, next).finish() {
                        first_err.get_or_insert(e);
                    }
                }
                Err(e) => tracing::error!(error = %e, "cannot start the next log segment: the current file goes on"),
            }
        }
        Ok(true)
    };
    let end = run_loop(&wake, IDLE_INTERVAL, || body(&mut mcap))?;
    // Whatever arrived after the last wake.
    body(&mut mcap)?;
    if let Some(e) = first_err {
        return Err(log_err(e));
    }
    mcap.finish().map_err(log_err)?;
    Ok(end)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn log_file_names_round_trip_and_strangers_are_not_logs() {
        for r in 0..3 {
            for k in 0..3 {
                assert_eq!(parse_log_file_name(&log_file_name(r, k)), Some((r, k)), "{}", log_file_name(r, k));
            }
        }
        for bad in ["run.0.mcap", "run.seg0.mcap", "run.x.mcap", "run.recovered.mcap", "run.mcap.tmp", "walk.mcap", "run..mcap", "run.1.seg.mcap"] {
            assert_eq!(parse_log_file_name(bad), None, "{bad}");
        }
        let mut names: Vec<_> = [(1, 0), (0, 2), (0, 0), (1, 1), (0, 1)].iter().map(|(r, k)| log_file_name(*r, *k)).collect();
        names.sort_by_key(|n| parse_log_file_name(n));
        assert_eq!(names, ["run.mcap", "run.seg1.mcap", "run.seg2.mcap", "run.1.mcap", "run.1.seg1.mcap"]);
    }
}
