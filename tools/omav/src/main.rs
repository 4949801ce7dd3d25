//! `omav`: the one command of the flight stack. `omav experiment` runs a scenario in one
//! process, in lockstep, and reports its figures; later subcommands bring up the process set
//! (`up`), run one service (`service`), and the latency, fault and log tools. `omav plot`
//! draws a logged run's figures.

use anyhow::{Context, Result};
use clap::{Parser, Subcommand};
use std::io::BufWriter;
use std::path::{Path, PathBuf};

mod bench;
mod ctl;
mod force_loop;
mod hil;
mod latency;
mod plot;
mod preflight;
mod remote;
mod svg;
mod up;
mod view;

#[derive(Parser)]
#[command(name = "omav", version, about = "OMAV interaction flight stack")]
struct Cli {
    #[command(subcommand)]
    cmd: Cmd,
}

#[derive(Subcommand)]
enum Cmd {
    /// Run a scenario in-process (plant + flight cores, lockstep) and report its figures.
    Experiment {
        /// Scenario file, e.g. deploy/scenarios/hover.toml.
        scenario: PathBuf,
        /// Seed for noise, wind and model mismatch.
        #[arg(long, default_value_t = 1)]
        seed: u64,
        /// Print exactly one JSON object on stdout.
        #[arg(long)]
        json: bool,
        /// Write every topic to this MCAP file (ROS 2 schemas + CDR).
        #[arg(long)]
        log: Option<PathBuf>,
    },
    /// Run a scenario over seeds 1..=N and report every figure's mean, spread and range.
    Montecarlo {
        scenario: PathBuf,
        #[arg(long, default_value_t = 10)]
        seeds: u64,
        /// Print one JSON object instead of a table.
        #[arg(long)]
        json: bool,
        /// Sweep: run the seeds once per contact stiffness (N/m, comma-separated), set on
        /// every workpiece, e.g. 3000,10000,30000,100000.
        #[arg(long, value_delimiter = ',', value_parser = stiffness)]
        contact_stiffness: Vec<f64>,
    },
    /// The force loop's stability margins (and with --out, its Bode plot) from its linear
    /// model: the scenario's vehicle, rotors, control rate and gains, over contact stiffness.
    ForceLoop {
        scenario: PathBuf,
        #[arg(long, value_delimiter = ',', value_parser = stiffness, default_value = "3000,10000,30000,100000")]
        contact_stiffness: Vec<f64>,
        /// Replace the scenario's gains (to compare designs).
        #[arg(long)]
        k_p: Option<f64>,
        #[arg(long)]
        k_i: Option<f64>,
        #[arg(long)]
        damping: Option<f64>,
        /// Write force_loop_bode.svg into this directory.
        #[arg(long)]
        out: Option<PathBuf>,
        #[arg(long)]
        json: bool,
    },
    /// Draw a logged run's figures (force tracking, disturbance, pose, observers) as SVG files
    /// and an index.html.
    Plot {
        /// MCAP log written by `omav experiment --log`.
        log: PathBuf,
        /// Directory to write the figures into (created if absent).
        #[arg(long)]
        out: PathBuf,
    },
    /// Bring up the process set from a manifest (every service its own process) and report
    /// the figures, as `omav experiment` does.
    Up {
        #[arg(long, default_value = "deploy/sim.toml")]
        manifest: PathBuf,
        /// The figures against the truth of the rig in this iceoryx2 namespace (`omav hil
        /// --namespace`): the vehicle's set on the rig reports them as the simulation's does.
        #[arg(long, value_name = "NAMESPACE")]
        truth_from: Option<String>,
        /// Changes to the manifest's services (their args, cpu, priority), e.g. the rig's
        /// devices for the vehicle's manifest: `--manifest deploy/nuc.toml --overlay
        /// deploy/hil.toml`.
        #[arg(long)]
        overlay: Option<PathBuf>,
        /// Scenario: a task in a simulated world (default: the manifest's).
        #[arg(long, conflicts_with = "task")]
        scenario: Option<PathBuf>,
        /// Task the vehicle flies (deploy/tasks), its world the real one: for a manifest
        /// whose devices are the vehicle's (`run.source = "hardware"`).
        #[arg(long)]
        task: Option<PathBuf>,
        /// Real time: stop after this many seconds.
        #[arg(long, value_parser = seconds)]
        duration: Option<f64>,
        #[arg(long, default_value_t = 1)]
        seed: u64,
        /// The plant advances only when every service is done with a tick: the figures equal
        /// `omav experiment`'s.
        #[arg(long)]
        lockstep: bool,
        #[arg(long)]
        json: bool,
        /// Check the manifest and the scenario, start nothing.
        #[arg(long)]
        check: bool,
        /// A scripted fault, ACTION:SERVICE@Ts[+Dms] (kill, term, stop, delay), e.g.
        /// kill:ekf@8s or stop:controller@12s+300ms; or a device the plant (the rig)
        /// acts on, unplug:DEVICE@Ts+Dms (fc, mocap, ft) or noise:fc@Ts+Dms (sim-wire
        /// manifests); repeatable.
        #[arg(long = "fault")]
        faults: Vec<String>,
        /// The set's iceoryx2 namespace (default: up<PID>).
        #[arg(long)]
        namespace: Option<String>,
        /// Take over the running set NAMESPACE whose supervisor died: watch its processes,
        /// restart what is missing, stop it when its plant ends. The scenario, seed and run
        /// directory are the set's own.
        #[arg(long, value_name = "NAMESPACE")]
        adopt: Option<String>,
        /// Adopt the set of --namespace if one is running, else start it (what the systemd
        /// unit runs, so a restarted supervisor takes over the set that kept flying).
        #[arg(long, requires = "namespace")]
        adopt_if_running: bool,
        /// Fly by the operator's commands (`omav ctl`): the set waits on the ground until
        /// armed (gated by the preflight checks), takes off and starts its task when told.
        /// The vehicle's manifest sets it (`run.operator`).
        #[arg(long)]
        operator: bool,
        /// With an operator: no command (`omav ctl status` included) for this long (ms) while
        /// in the air aborts the flight (held backed off the surface). 0: off.
        #[arg(long, default_value_t = 0.0, value_parser = zero_or_more)]
        operator_lost_ms: f64,
        /// The ground link's configuration (for a manifest with a ground-link service), over
        /// its `run.ground_link`.
        #[arg(long)]
        ground_link: Option<PathBuf>,
    },
    /// Command a running set flown by the operator (`omav up --operator`): `status`, `arm`
    /// (refused, with the failing preflight checks, until they pass), `takeoff`, `start`,
    /// `pause`, `resume`, `abort` (hold backed off the surface), `land` (in the air: back off
    /// first; again: land). Prints the answer; exit code 1 when refused.
    Ctl {
        /// status, arm, takeoff, start, pause, resume, abort or land.
        command: String,
        /// The set's namespace (default: the only one running).
        #[arg(long)]
        namespace: Option<String>,
        /// How long to wait for the supervisor's answer (s).
        #[arg(long, default_value_t = 2.0, value_parser = seconds)]
        timeout: f64,
        #[arg(long)]
        json: bool,
        #[command(flatten)]
        remote: remote::RemoteArgs,
        /// With --remote: send this sequence number instead of the link's next one (a replay
        /// on purpose: the vehicle refuses it).
        #[arg(long, requires = "remote", hide = true)]
        seq: Option<u64>,
        /// With --remote: number the command in this link session instead of the link's.
        #[arg(long, requires = "remote", hide = true)]
        session: Option<u64>,
    },
    /// Print a set's logs (every service's, merged by time; or one service's), from its run
    /// directory: a running set's or a finished one's.
    Logs {
        /// The set's namespace (`omav up` prints it).
        namespace: String,
        #[arg(long)]
        service: Option<String>,
    },
    /// List every topic with its payload type and size (what a manifest must declare).
    Topics,
    /// Write a new random MAVLink 2 signing key (64 hex digits, mode 0600) for a manifest's
    /// `run.mavlink_key`; an existing file is never overwritten.
    MavlinkKey { file: PathBuf },
    /// Add a user with a new random password to a ground link's dictionary (mode 0600,
    /// made if missing; a user already in it is refused), and write the ground's credentials
    /// file for it (mode 0600, never overwritten). docs/operations.md "From the ground".
    LinkUser {
        /// The dictionary (the link configuration's `users`).
        dictionary: PathBuf,
        /// The user's name (1-32 of a-z 0-9 - _).
        user: String,
        /// The ground's credentials file to write (`--credentials` of `omav ctl --remote`).
        #[arg(long)]
        credentials: PathBuf,
    },
    /// Work on a recorded log.
    Log {
        #[command(subcommand)]
        cmd: LogCmd,
    },
    /// Benchmarks of the process set against its floor.
    Bench {
        #[command(subcommand)]
        cmd: BenchCmd,
    },
    /// Run the simulated Rokubi EtherCAT SubDevice on a network interface (a raw socket; needs
    /// CAP_NET_RAW): for a master's bench test (pysoem/SOEM, ethercrab, TwinCAT) on a veth or
    /// a NIC. Its force reads 5 N along z with a 1 Hz, 0.5 N wave.
    EthercatSim {
        #[arg(long)]
        interface: String,
        #[arg(long, default_value_t = 4711)]
        serial: u32,
        /// Stop after this many seconds (default: run until killed).
        #[arg(long, value_parser = seconds)]
        duration: Option<f64>,
    },
    /// Inject a fault into a running set: kill (SIGKILL), term (SIGTERM), stop (SIGSTOP),
    /// cont (SIGCONT) or delay (stop --ms, run --ms, for --for-s seconds) one service.
    Fault {
        action: String,
        service: String,
        /// The set's namespace (default: the only one running the service).
        #[arg(long)]
        namespace: Option<String>,
        /// delay: each pause (ms).
        #[arg(long, default_value_t = 5.0, value_parser = seconds)]
        ms: f64,
        /// delay: for how long (s).
        #[arg(long = "for-s", default_value_t = 1.0, value_parser = seconds)]
        for_s: f64,
    },
    /// Attach to a running process set (real time) and report its latencies and deadline
    /// misses.
    Latency {
        /// The set's namespace (`omav up` prints it; default: the only one running).
        #[arg(long)]
        namespace: Option<String>,
        #[arg(long, default_value_t = 10.0, value_parser = seconds)]
        duration: f64,
        /// The manifest whose deadlines apply.
        #[arg(long, default_value = "deploy/sim.toml")]
        manifest: PathBuf,
        #[arg(long)]
        json: bool,
        /// Write latency.json and latency.svg here.
        #[arg(long)]
        out: Option<PathBuf>,
        /// Receive at this nice value: the plant's (-10 in sim.toml), so that the frames are
        /// timed on arrival as the plant times them (reported if not permitted).
        #[arg(long, default_value_t = -10, allow_negative_numbers = true)]
        nice: i8,
        /// From the ground: the link's own latency (its probes' round trip, each topic's
        /// rate and delay, its outages), not the set's chain.
        #[command(flatten)]
        remote: remote::RemoteArgs,
    },
    /// Attach to a running process set and serve its topics live to Foxglove (the Foxglove
    /// WebSocket protocol): our channels and the scene's standard ROS 2 ones, each at the
    /// rate its manifest entry gives it (`view_hz`, else 50 Hz). docs/operations.md.
    View {
        /// The set's namespace (default: the only one running).
        #[arg(long)]
        namespace: Option<String>,
        /// The address to serve on: the loopback unless the vehicle's network is trusted.
        #[arg(long, default_value = "127.0.0.1")]
        host: String,
        /// The port (0: any free one, printed).
        #[arg(long, default_value_t = 8765)]
        port: u16,
        /// The manifest whose per-topic rates apply.
        #[arg(long, default_value = "deploy/sim.toml")]
        manifest: PathBuf,
        /// Stop after this long (default: when the set ends, or Ctrl-C).
        #[arg(long, value_parser = seconds)]
        duration: Option<f64>,
        /// From the ground: the vehicle's topics and scene through its ground link.
        #[command(flatten)]
        remote: remote::RemoteArgs,
    },
    /// Check a running set before arming: sensor rates, wire links, the EKF converged, the
    /// FT sensor tared, every service running. Prints each check's value and verdict; exit
    /// code 1 when one fails.
    Preflight {
        /// The set's namespace (default: the only one running).
        #[arg(long)]
        namespace: Option<String>,
        /// Seconds the set is watched.
        #[arg(long, default_value_t = 2.0, value_parser = seconds)]
        duration: f64,
        /// The manifest whose rates apply.
        #[arg(long, default_value = "deploy/sim.toml")]
        manifest: PathBuf,
        #[arg(long)]
        json: bool,
    },
    /// The hardware-in-the-loop rig: the plant plays the vehicle's devices on their real
    /// transports (a pseudo-terminal, NatNet multicast, EtherCAT on a veth) in a network
    /// namespace of its own, for the vehicle's set in another (`ip netns exec NAME-nuc omav up
    /// --manifest deploy/nuc.toml --overlay deploy/hil.toml`). Needs root.
    Hil {
        /// A scenario: the world the rig plays and the task flown in it.
        #[arg(long, conflicts_with_all = ["world", "task"], required_unless_present = "world")]
        scenario: Option<PathBuf>,
        /// The world the rig plays (deploy/worlds), with --task.
        #[arg(long, requires = "task")]
        world: Option<PathBuf>,
        /// The task the vehicle's set flies in it (deploy/tasks): the plant takes the vehicle,
        /// the arm and where it stands from it.
        #[arg(long, requires = "world")]
        task: Option<PathBuf>,
        #[arg(long, default_value_t = 1)]
        seed: u64,
        /// How long the rig plays (s).
        #[arg(long, default_value_t = 120.0, value_parser = seconds)]
        duration: f64,
        /// The network namespaces' prefix: NAME-rig (the devices) and NAME-nuc (the set's).
        #[arg(long, default_value = "omav-hil")]
        name: String,
        /// Where the flight controller's tty is linked (deploy/hil.toml names this path).
        #[arg(long, default_value = "/run/omav-hil/fc.tty")]
        tty: PathBuf,
        /// The rig's iceoryx2 namespace (default hil<PID>): `omav up --truth-from` reads its
        /// truth there.
        #[arg(long)]
        namespace: Option<String>,
        /// What the rig does to a device: unplug:DEVICE@Ts+Dms (fc, mocap, ft) or
        /// noise:fc@Ts+Dms, times from the rig's start; repeatable.
        #[arg(long = "fault")]
        faults: Vec<String>,
        /// The vehicle's own sensors over the task's sensors.toml, as the vehicle's manifest
        /// names them (deploy/nuc.toml's `run.sensors`: deploy/params/sensors_nuc.toml): the
        /// rig plays its devices at the vehicle's rates.
        #[arg(long)]
        sensors: Option<PathBuf>,
        #[arg(long)]
        json: bool,
    },
    /// Run one service of the process set (what `omav up` starts).
    Service {
        name: String,
        #[arg(long)]
        scenario: PathBuf,
        #[arg(long, default_value_t = 1)]
        seed: u64,
        /// iceoryx2 namespace of the run.
        #[arg(long, default_value = "")]
        namespace: String,
        #[arg(long)]
        lockstep: bool,
        /// Where end-of-run counters and the recorder's MCAP go.
        #[arg(long, default_value = ".")]
        run_dir: PathBuf,
        #[arg(long, value_parser = seconds)]
        duration: Option<f64>,
        /// The supervisor's restart count (0: first start).
        #[arg(long, default_value_t = 0)]
        restart: u32,
        /// Where the raw frames come from: sim (the plant's hw/* topics) or sim-wire (the
        /// plant speaks the wire protocols).
        #[arg(long, default_value = "sim")]
        source: String,
        /// sim-wire: the EtherCAT link on this interface (raw socket) instead of UDP.
        #[arg(long)]
        ethercat_interface: Option<String>,
        /// Pin to this CPU.
        #[arg(long)]
        cpu: Option<usize>,
        /// SCHED_FIFO priority (1-99).
        #[arg(long)]
        priority: Option<u8>,
        /// Lock the process's memory (mlockall).
        #[arg(long)]
        mlockall: bool,
        /// The run's MAVLink 2 signing key file (the manifest's `run.mavlink_key`).
        #[arg(long)]
        mavlink_key: Option<PathBuf>,
        /// The set is flown by the operator (`omav up --operator`).
        #[arg(long)]
        operator: bool,
        /// Nice value (-20..19); a positive one (yielding) is taken once the ports are up.
        #[arg(long, allow_hyphen_values = true)]
        nice: Option<i8>,
        /// The normal scheduler's slice for the service's threads (µs, 100-100000).
        #[arg(long)]
        slice_us: Option<u32>,
        /// How the loop waits: event, spin or spin-then-event:US (the manifest's `wait`).
        #[arg(long, default_value = "event", value_parser = omav_runtime::WaitStrategy::parse)]
        wait: omav_runtime::WaitStrategy,
        /// A device this service talks to (repeatable): mavlink:serial:PATH:BAUD or
        /// mavlink:udp:HOST:PORT (the IMU driver reads it, the bridge writes it),
        /// rokubi-ethercat:IFACE (the FT driver), natnet:HOST:PORT[?multicast=GROUP:PORT&interface=IFACE]
        /// (the mocap driver). A relative tty path is in the run directory.
        #[arg(long, value_parser = |s: &str| omav_kit::device::DeviceSpec::parse(s).map_err(|e| e.to_string()))]
        device: Vec<omav_kit::device::DeviceSpec>,
        /// The plant as the rig: unplug a device or put noise on its line for a while
        /// (unplug:DEVICE@Ts+Dms, noise:fc@Ts+Dms; repeatable; `omav up --fault` passes it).
        #[arg(long, value_parser = |s: &str| omav_kit::device::RigFault::parse(s).unwrap_or_else(|| Err(format!("`{s}` is not unplug:DEVICE@Ts+Dms or noise:fc@Ts+Dms"))))]
        rig_fault: Vec<omav_kit::device::RigFault>,
        /// The plant as the rig of a vehicle's set (what `omav hil` runs): alone, on the
        /// addresses its --device names, waiting for no set.
        #[arg(long, hide = true)]
        rig: bool,
        /// The vehicle's own sensors over the task's sensors.toml (the manifest's
        /// `run.sensors`).
        #[arg(long)]
        sensors: Option<PathBuf>,
        /// The ground link's configuration (the ground-link service; the manifest's
        /// `run.ground_link`).
        #[arg(long)]
        link_config: Option<PathBuf>,
    },
}

#[derive(Subcommand)]
enum BenchCmd {
    /// A bare iceoryx2 chain of --hops processes (the set's message sizes, topic limits and
    /// wait loop, no work), then the set itself (`omav up`) for as long: both end-to-end
    /// distributions and their ratio.
    Chain {
        #[arg(long, default_value_t = 5)]
        hops: usize,
        /// Seconds each of the two is timed.
        #[arg(long, default_value_t = 10.0, value_parser = seconds)]
        duration: f64,
        /// The set to run, and the knobs (cpu, priority, nice) the bare chain's processes take
        /// from its chain's services.
        #[arg(long, default_value = "deploy/sim.toml")]
        manifest: PathBuf,
        /// One JSON object: `bare`, `set`, `ratio` (each p50, p90, p99, p999, max).
        #[arg(long)]
        json: bool,
        /// The bare chain's processes wait this way instead of their service's manifest
        /// `wait` (event, spin, spin-then-event:US).
        #[arg(long, value_parser = omav_runtime::WaitStrategy::parse)]
        wait: Option<omav_runtime::WaitStrategy>,
        /// Pin the bare chain's process at place k to the k-th of these CPUs (cycling; e.g.
        /// `0,1`), instead of its service's manifest `cpu`.
        #[arg(long, value_delimiter = ',')]
        pin: Vec<usize>,
    },
    /// One relay of a bare chain (what `omav bench chain` spawns).
    #[command(hide = true)]
    Hop {
        #[arg(long)]
        namespace: String,
        #[arg(long)]
        index: usize,
        #[arg(long)]
        hops: usize,
        #[arg(long)]
        manifest: PathBuf,
        /// Give up after this many seconds without the end frame.
        #[arg(long, value_parser = seconds)]
        limit_s: f64,
        /// Overrides the manifest's `wait` of the service at this place.
        #[arg(long, value_parser = omav_runtime::WaitStrategy::parse)]
        wait: Option<omav_runtime::WaitStrategy>,
        /// Overrides the manifest's `cpu` of the service at this place.
        #[arg(long)]
        cpu: Option<usize>,
    },
}

#[derive(Subcommand)]
enum LogCmd {
    /// Rewrite a log whose writer died (no summary, a torn last chunk) as an indexed MCAP:
    /// every whole chunk, in order, with its channels, schemas and metadata.
    Recover {
        log: PathBuf,
        /// Where the recovered log goes (default: LOG with `.recovered.mcap`); never
        /// overwritten.
        #[arg(long)]
        out: Option<PathBuf>,
    },
    /// How regularly each topic was published (from its messages' publish times): its period,
    /// the gaps later than the period by more than `--late-ms`, the 99th percentile and the
    /// longest gap.
    Timing {
        log: PathBuf,
        /// A gap longer than the topic's period by more than this is late (ms).
        #[arg(long, default_value_t = 1.5)]
        late_ms: f64,
        #[arg(long)]
        json: bool,
    },
}

/// `omav log timing LOG [--late-ms MS] [--json]`.
fn log_timing(log: &Path, late_ms: f64, json: bool) -> anyhow::Result<()> {
    anyhow::ensure!(late_ms.is_finite() && late_ms >= 0.0, "--late-ms {late_ms}: a number of milliseconds, 0 or more");
    let bytes = std::fs::read(log).with_context(|| format!("cannot read {}", log.display()))?;
    let t = omav_log::timing::topic_timing(&bytes, (late_ms * 1e6) as u64).with_context(|| format!("{}", log.display()))?;
    let ms = |ns: u64| ns as f64 * 1e-6;
    if json {
        let topics: serde_json::Map<String, serde_json::Value> = t
            .iter()
            .map(|x| {
                let v = serde_json::json!({"samples": x.samples, "period_ms": ms(x.period_ns), "late": x.late, "p99_gap_ms": ms(x.p99_gap_ns), "max_gap_ms": ms(x.max_gap_ns)});
                (x.topic.trim_start_matches('/').to_string(), v)
            })
            .collect();
        println!("{}", serde_json::json!({"log": log.display().to_string(), "late_ms": late_ms, "topics": topics}));
    } else {
        println!("{:<22} {:>8} {:>10} {:>8} {:>12} {:>12}", "topic", "samples", "period ms", "late", "p99 gap ms", "max gap ms");
        for x in &t {
            println!("{:<22} {:>8} {:>10.3} {:>8} {:>12.3} {:>12.3}", x.topic.trim_start_matches('/'), x.samples, ms(x.period_ns), x.late, ms(x.p99_gap_ns), ms(x.max_gap_ns));
        }
    }
    Ok(())
}

/// `omav log recover LOG [--out OUT]`.
fn log_recover(log: &Path, out: Option<&Path>) -> anyhow::Result<()> {
    use std::os::unix::fs::OpenOptionsExt;
    let out = out.map(Path::to_path_buf).unwrap_or_else(|| log.with_extension("recovered.mcap"));
    let bytes = std::fs::read(log).with_context(|| format!("cannot read {}", log.display()))?;
    let f = std::fs::OpenOptions::new()
        .write(true)
        .create_new(true)
        .mode(0o600)
        .custom_flags(libc::O_NOFOLLOW)
        .open(&out)
        .with_context(|| format!("cannot create {} (it must not exist)", out.display()))?;
    let r = omav_log::recover::recover(&bytes, std::io::BufWriter::new(f)).with_context(|| format!("{}", log.display()))?;
    let span = match (r.first_log_ns, r.last_log_ns) {
        (Some(a), Some(b)) => format!(", {:.3} s of log time", b.saturating_sub(a) as f64 * 1e-9),
        _ => String::new(),
    };
    println!("{}: {} messages and {} metadata records recovered{span} into {}", log.display(), r.messages, r.metadata, out.display());
    if let Some(why) = r.stopped_at {
        println!("  the rest does not read: {why}");
    }
    Ok(())
}

/// Whether a manifest's `args` for service `name` are arguments `omav service` takes: the
/// error is clap's, for the caller to name the manifest key with.
pub(crate) fn check_service_args(name: &str, args: &[String]) -> Result<(), String> {
    let mut argv: Vec<&str> = vec!["omav", "service", name, "--scenario", "-"];
    argv.extend(args.iter().map(String::as_str));
    match Cli::try_parse_from(argv) {
        Ok(_) => Ok(()),
        Err(e) => Err(e.render().to_string().lines().next().unwrap_or("").trim_start_matches("error: ").to_string()),
    }
}

/// Every numeric leaf of a JSON value, by dotted path (arrays by index).
fn numeric_leaves(v: &serde_json::Value, prefix: &str, out: &mut Vec<(String, f64)>) {
    match v {
        serde_json::Value::Number(n) => out.push((prefix.to_string(), n.as_f64().unwrap_or(f64::NAN))),
        serde_json::Value::Object(m) => {
            for (k, x) in m {
                let p = if prefix.is_empty() { k.clone() } else { format!("{prefix}.{k}") };
                numeric_leaves(x, &p, out);
            }
        }
        serde_json::Value::Array(a) => {
            for (i, x) in a.iter().enumerate() {
                numeric_leaves(x, &format!("{prefix}[{i}]"), out);
            }
        }
        _ => {}
    }
}

/// Runs seeds 1..=n and reports, per figure, mean, standard deviation, min and max; with
/// `stiffness`, once per contact stiffness (every workpiece's), as a sweep. The seeds run on
/// every core (each run is deterministic in its seed, so the figures do not depend on it).
fn montecarlo(scenario: &Path, seeds: u64, json: bool, stiffness: &[f64]) -> Result<()> {
    anyhow::ensure!(seeds >= 1, "--seeds must be at least 1");
    let res = omav_experiment::scenario::resolve_simulated(scenario)?;
    anyhow::ensure!(stiffness.is_empty() || !res.scenario.bodies.is_empty(), "{}: --contact-stiffness needs a workpiece body, and the scenario's world has none", scenario.display());
    let variants: Vec<Option<f64>> = if stiffness.is_empty() { vec![None] } else { stiffness.iter().map(|k| Some(*k)).collect() };
    let mut sweep = Vec::new();
    for k in &variants {
        let mut r = res.clone();
        if let Some(k) = k {
            for w in &mut r.scenario.bodies {
                w.stiffness_n_per_m = Some(*k);
            }
        }
        let figures = seed_figures(&r, seeds)?;
        if !json {
            match k {
                None => println!("{} over seeds 1..={seeds}", res.scenario.name),
                Some(k) => println!("{} over seeds 1..={seeds}, contact stiffness {k} N/m", res.scenario.name),
            }
            println!("{:<48} {:>12} {:>12} {:>12} {:>12}", "figure", "mean", "std", "min", "max");
            for (n, [m, s, lo, hi]) in &figures {
                println!("{n:<48} {m:>12.5} {s:>12.5} {lo:>12.5} {hi:>12.5}");
            }
        }
        let mut out = serde_json::Map::new();
        if let Some(k) = k {
            out.insert("contact_stiffness_n_per_m".into(), (*k).into());
        }
        for (n, [m, s, lo, hi]) in figures {
            out.insert(n, serde_json::json!({"mean": m, "std": s, "min": lo, "max": hi}));
        }
        sweep.push(serde_json::Value::Object(out));
    }
    if json {
        let mut out = serde_json::Map::new();
        out.insert("scenario".into(), res.scenario.name.clone().into());
        out.insert("seeds".into(), seeds.into());
        if stiffness.is_empty() {
            if let Some(serde_json::Value::Object(m)) = sweep.pop() {
                out.extend(m);
            }
        } else {
            out.insert("sweep".into(), sweep.into());
        }
        println!("{}", serde_json::Value::Object(out));
    }
    Ok(())
}

/// Every numeric figure of seeds 1..=n: (name, [mean, std, min, max]), by name (a figure
/// that some seeds lack, such as a ripple with no slide, is taken over the seeds that have it).
fn seed_figures(res: &omav_experiment::Resolved, seeds: u64) -> Result<Vec<(String, [f64; 4])>> {
    let threads = std::thread::available_parallelism().map_or(1, |n| n.get()).min(seeds as usize);
    let next = std::sync::atomic::AtomicU64::new(1);
    let runs: Vec<Result<Vec<(u64, serde_json::Value)>>> = std::thread::scope(|s| {
        let workers: Vec<_> = (0..threads)
            .map(|_| {
                s.spawn(|| {
                    let mut done = Vec::new();
                    loop {
                        let seed = next.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
                        if seed > seeds {
                            return Ok(done);
                        }
                        // With the consistency figures (NEES): an evaluation tool can afford them.
                        let r = omav_experiment::run_observed(res, seed, &mut omav_experiment::NoSink, |_| {})?;
                        done.push((seed, r.to_json()));
                    }
                })
            })
            .collect();
        workers.into_iter().map(|w| w.join().unwrap_or_else(|_| Err(anyhow::anyhow!("a run panicked")))).collect()
    });
    let mut by_name: std::collections::BTreeMap<String, Vec<f64>> = std::collections::BTreeMap::new();
    for run in runs {
        for (_, v) in run? {
            let mut leaves = Vec::new();
            numeric_leaves(&v, "", &mut leaves);
            for (name, x) in leaves.into_iter().filter(|(n, _)| n != "seed") {
                by_name.entry(name).or_default().push(x);
            }
        }
    }
    Ok(by_name
        .into_iter()
        .map(|(name, xs)| {
            let n = xs.len() as f64;
            let mean = xs.iter().sum::<f64>() / n;
            let sd = (xs.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / (n - 1.0).max(1.0)).sqrt();
            let min = xs.iter().cloned().fold(f64::INFINITY, f64::min);
            let max = xs.iter().cloned().fold(f64::NEG_INFINITY, f64::max);
            (name, [mean, sd, min, max])
        })
        .collect())
}

fn git_revision() -> String {
    std::process::Command::new("git")
        .args(["rev-parse", "HEAD"])
        .output()
        .ok()
        .filter(|o| o.status.success())
        .map(|o| String::from_utf8_lossy(&o.stdout).trim().to_string())
        .unwrap_or_else(|| "unknown".into())
}

fn experiment(scenario: &Path, seed: u64, json: bool, log: Option<&Path>) -> Result<()> {
    let res = omav_experiment::scenario::resolve_simulated(scenario)?;
    let report = match log {
        None => omav_experiment::run(&res, seed, &mut omav_experiment::NoSink)?,
        Some(p) => {
            let f = std::fs::File::create(p).with_context(|| format!("cannot create {}", p.display()))?;
            let mut mcap = omav_log::McapLog::with_scene(BufWriter::new(f), omav_experiment::scene_setup(&res))?;
            for (name, pairs) in omav_experiment::run_metadata(&res, seed, &git_revision()) {
                mcap.metadata(&name, pairs)?;
            }
            let r = omav_experiment::run(&res, seed, &mut mcap)?;
            mcap.finish()?;
            r
        }
    };
    if json {
        println!("{}", serde_json::to_string(&report.to_json())?);
    } else {
        println!("scenario {} seed {}: {:.1} s simulated in {:.3} s ({:.0}x real time)", report.scenario, report.seed, report.duration_s, report.wall_time_s, report.realtime_factor);
        println!("  position error rms {:.4} m (max {:.4} m), attitude error max {:.2} deg", report.position_error_rms_m, report.position_error_max_m, report.attitude_error_max_deg);
        println!("  collisions {}, min altitude {:.3} m, saturated steps {}", report.collisions, report.min_altitude_m, report.saturated_steps);
        if let Some(p) = log {
            println!("  log: {}", p.display());
        }
    }
    Ok(())
}

fn main() -> std::process::ExitCode {
    let cli = Cli::parse();
    // The services and the supervisor log through omav-telemetry, which routes iceoryx2's log
    // too (installed before any iceoryx2 node); every other command keeps iceoryx2 to errors.
    if !matches!(cli.cmd, Cmd::Service { .. } | Cmd::Up { .. }) {
        omav_runtime::quiet_logs();
    }
    let r = match cli.cmd {
        Cmd::Experiment { scenario, seed, json, log } => experiment(&scenario, seed, json, log.as_deref()),
        Cmd::Montecarlo { scenario, seeds, json, contact_stiffness } => montecarlo(&scenario, seeds, json, &contact_stiffness),
        Cmd::Plot { log, out } => plot::run(&log, &out),
        Cmd::ForceLoop { scenario, contact_stiffness, k_p, k_i, damping, out, json } => {
            force_loop::run(&scenario, &contact_stiffness, force_loop::Overrides { k_p, k_i, damping_per_s: damping }, out.as_deref(), json)
        }
        Cmd::Preflight { namespace, duration, manifest, json } => match preflight::preflight(&preflight::PreflightOptions { namespace, duration_s: duration, manifest, json }) {
            Ok(true) => Ok(()),
            Ok(false) => return std::process::ExitCode::from(1),
            Err(e) => Err(e),
        },
        Cmd::View { remote, host, port, duration, .. } if remote.remote.is_some() => remote::view(&remote, &host, port, duration),
        Cmd::View { namespace, host, port, manifest, duration, .. } => view::view(&view::ViewOptions { namespace, host, port, manifest, duration_s: duration }),
        Cmd::Latency { remote, duration, json, .. } if remote.remote.is_some() => remote::latency(&remote, duration, json),
        Cmd::Latency { namespace, duration, manifest, json, out, nice, .. } => latency::latency(&latency::LatencyOptions { namespace, duration_s: duration, manifest, json, out, nice }),
        Cmd::EthercatSim { interface, serial, duration } => ethercat_sim(&interface, serial, duration),
        Cmd::Hil { scenario, world, task, seed, duration, name, tty, namespace, faults, sensors, json } => {
            hil::hil(&hil::HilOptions { scenario, world, task, seed, duration_s: duration, name, tty, namespace, faults, sensors, json })
        }
        Cmd::Fault { action, service, namespace, ms, for_s } => up::fault(&action, &service, namespace.as_deref(), ms, for_s),
        Cmd::Logs { namespace, service } => up::logs(&namespace, service.as_deref()),
        Cmd::Log { cmd: LogCmd::Recover { log, out } } => log_recover(&log, out.as_deref()),
        Cmd::Log { cmd: LogCmd::Timing { log, late_ms, json } } => log_timing(&log, late_ms, json),
        Cmd::Bench { cmd: BenchCmd::Chain { hops, duration, manifest, json, wait, pin } } => bench::chain(&bench::ChainOptions { hops, duration_s: duration, manifest: &manifest, json, wait, pin }),
        Cmd::Bench { cmd: BenchCmd::Hop { namespace, index, hops, manifest, limit_s, wait, cpu } } => bench::hop(&namespace, index, hops, &manifest, limit_s, wait, cpu),
        Cmd::MavlinkKey { file } => omav_kit::wire::write_signing_key(&file).map_err(anyhow::Error::from).map(|()| println!("{}: a new MAVLink signing key (mode 0600)", file.display())),
        Cmd::LinkUser { dictionary, user, credentials } => remote::link_user(&dictionary, &user, &credentials),
        Cmd::Topics => {
            for t in omav_messages::topics::all() {
                println!("{:<20} {:<18} {:>5} bytes", t.name, t.type_name, t.size_bytes);
            }
            Ok(())
        }
        Cmd::Up { manifest, truth_from, overlay, scenario, task, duration, seed, lockstep, json, check, faults, namespace, adopt, adopt_if_running, operator, operator_lost_ms, ground_link } => {
            let adopt = adopt.or_else(|| namespace.clone().filter(|ns| adopt_if_running && !omav_supervisor::watch::find_services(Some(ns)).unwrap_or_default().is_empty()));
            up::up(&up::UpOptions {
                manifest,
                overlay,
                scenario: scenario.or(task),
                duration_s: duration,
                seed,
                lockstep,
                json,
                check,
                faults,
                namespace,
                adopt,
                operator,
                operator_lost_ms,
                truth_from,
                ground_link,
            })
        }
        Cmd::Ctl { command, namespace, timeout, json, remote, seq, session } => match match remote.remote.is_some() {
            true => remote::ctl(&command, &remote, timeout, json, seq, session),
            false => ctl::ctl(&command, namespace.as_deref(), timeout, json),
        } {
            Ok(true) => Ok(()),
            Ok(false) => return std::process::ExitCode::from(1),
            Err(e) => Err(e),
        },
        Cmd::Service {
            name,
            scenario,
            seed,
            namespace,
            lockstep,
            run_dir,
            duration,
            restart,
            source,
            ethercat_interface,
            cpu,
            priority,
            mlockall,
            nice,
            slice_us,
            wait,
            mavlink_key,
            operator,
            device,
            rig_fault,
            rig,
            sensors,
            link_config,
        } => {
            // A nice value that yields (> 0) is taken by the service's loop once its ports are
            // up; one that raises the priority (needs the privilege: reported if refused) at once.
            let (at_start, once_running) = match nice {
                Some(n) if n > 0 => (None, Some(n)),
                n => (n, None),
            };
            // A device the service does not talk to is refused by name before it starts.
            if let Ok(service) = omav_kit::Service::from_name(&name) {
                if let Some(why) = device.iter().find_map(|d| d.fits(service).err()) {
                    eprintln!("error: {why}");
                    return std::process::ExitCode::from(2);
                }
            }
            up::service(
                &name,
                &omav_kit::ServiceArgs {
                    scenario,
                    seed,
                    namespace,
                    lockstep,
                    run_dir,
                    duration_s: duration,
                    restart,
                    source: match omav_kit::SourceKind::parse(&source) {
                        Ok(s) => s,
                        Err(e) => {
                            eprintln!("error: {e}");
                            return std::process::ExitCode::from(2);
                        }
                    },
                    ethercat_interface,
                    device,
                    rig_faults: rig_fault,
                    nice: once_running,
                    wait,
                    mavlink_key,
                    operator,
                    rig,
                    sensors,
                    link_config,
                },
                &omav_runtime::RtKnobs { cpu, fifo_priority: priority, mlockall, nice: at_start, slice_ns: slice_us.map(|us| us as u64 * 1000) },
            )
        }
    };
    match r {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(e) => {
            // The chain of causes, without a backtrace: these are user errors, not bugs.
            eprintln!("error: {e:#}");
            std::process::ExitCode::from(2)
        }
    }
}

/// A duration on the command line: a finite number of seconds (or ms) above zero.
fn seconds(s: &str) -> Result<f64, String> {
    let v: f64 = s.parse().map_err(|_| format!("`{s}` is not a number"))?;
    if !v.is_finite() || v <= 0.0 {
        return Err(format!("`{s}`: must be finite and above zero"));
    }
    Ok(v)
}

fn zero_or_more(s: &str) -> Result<f64, String> {
    let v: f64 = s.parse().map_err(|_| format!("`{s}` is not a number"))?;
    if !v.is_finite() || v < 0.0 {
        return Err(format!("`{s}`: must be finite and not negative"));
    }
    Ok(v)
}

/// The set a read-only tool attaches to: the one named, which must be running, or the only
/// one running.
pub fn the_set(namespace: Option<&str>) -> Result<String> {
    let ns = match namespace {
        Some(n) => n.to_string(),
        None => {
            let sets = omav_supervisor::latency::running_sets()?;
            match sets.as_slice() {
                [one] => one.clone(),
                [] => anyhow::bail!("no process set is running (start one with `omav up`)"),
                many => anyhow::bail!("several process sets are running ({}): choose one with --namespace", many.join(", ")),
            }
        }
    };
    anyhow::ensure!(!omav_supervisor::watch::find_services(Some(&ns)).unwrap_or_default().is_empty(), "no service of set `{ns}` is running");
    Ok(ns)
}

fn stiffness(s: &str) -> Result<f64, String> {
    let v: f64 = s.parse().map_err(|_| format!("`{s}` is not a number"))?;
    let max = omav_experiment::MAX_CONTACT_STIFFNESS_N_PER_M;
    if !v.is_finite() || !(1.0..=max).contains(&v) {
        return Err(format!("`{s}`: a contact stiffness must be within [1, {max}] N/m"));
    }
    Ok(v)
}

/// `omav ethercat-sim`: the plant's Rokubi alone on an interface.
fn ethercat_sim(interface: &str, serial: u32, duration: Option<f64>) -> anyhow::Result<()> {
    use anyhow::Context;
    use omav_wire::ethercat::{Reading, SubDevice, ETHERTYPE};
    let link = omav_runtime::RawLink::open(interface, ETHERTYPE).with_context(|| format!("cannot open a raw EtherCAT socket on {interface} (needs CAP_NET_RAW)"))?;
    let mut dev = SubDevice::new(serial);
    let t0 = std::time::Instant::now();
    let mut buf = [0u8; 1600];
    eprintln!("omav ethercat-sim: Rokubi (vendor 0xB07A, product 1, serial {serial}) on {interface}");
    while duration.is_none_or(|d| t0.elapsed().as_secs_f64() < d) {
        let t = t0.elapsed().as_secs_f64();
        dev.set_reading(&Reading { force_n: [0.0, 0.0, 5.0 + 0.5 * (2.0 * std::f64::consts::PI * t).sin() as f32], temperature_c: 30.0, orientation_xyzw: [0.0, 0.0, 0.0, 1.0], ..Default::default() });
        let n = link.recv(&mut buf).context("raw socket receive")?;
        // Frames this SubDevice already answered carry the ESC's mark in the source MAC.
        if n == 0 || buf[6] & 0x02 != 0 {
            continue;
        }
        if dev.process(&mut buf[..n]).is_ok() {
            link.send(&buf[..n]).context("raw socket send")?;
        }
    }
    println!("{}", serde_json::to_string(&omav_kit::counters::Subdevice::of(&dev, 0)).expect("counters serialise"));
    Ok(())
}
