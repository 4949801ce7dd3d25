//! `omav hil`: the hardware-in-the-loop rig. The plant plays the vehicle's devices on the
//! transports the vehicle has, alone and apart from the set that flies against it: the flight
//! controller on the master of a pseudo-terminal pair (its slave linked at `--tty`, the line
//! deploy/hil.toml gives the IMU driver and the bridge), Motive's NatNet server multicasting
//! on the mocap network, the Rokubi's EtherCAT SubDevice on its own Ethernet link. The rig and
//! the set are in two network namespaces joined by two veth pairs, as a vehicle's computer
//! sees its mocap NIC and its EtherCAT NIC:
//!
//! ```text
//!   NAME-rig                                   NAME-nuc
//!   mocap0 10.77.1.1/24  <--- veth --->  mocap0 10.77.1.2/24   (NatNet: 1510, 239.255.42.99:1511)
//!   ecat0                <--- veth --->  ecat0                 (EtherCAT, no IP)
//!   /run/omav-hil/fc.tty: the pseudo-terminal crosses between them (a file, no network)
//!   /run/omav-hil/arm.tty: the delta arm's servos' bus, likewise (a delta task only)
//! ```
//!
//! The set runs in NAME-nuc from the vehicle's manifest with the overlay (`ip netns exec
//! NAME-nuc omav up --manifest deploy/nuc.toml --overlay deploy/hil.toml`). The rig ends after
//! `--duration` or on SIGINT/SIGTERM, removes its namespaces and its tty, and prints its
//! counters (what the devices saw, and the truth: collisions, the flight's height).

use anyhow::{bail, ensure, Context, Result};
use std::path::PathBuf;
use std::process::Command;

/// The rig's side of the mocap network, where Motive's server listens.
pub const RIG_MOCAP_ADDR: &str = "10.77.1.1";
/// The set's side of the mocap network.
pub const NUC_MOCAP_ADDR: &str = "10.77.1.2";
/// The interface names on both sides (each in its own namespace).
pub const MOCAP_IF: &str = "mocap0";
pub const ECAT_IF: &str = "ecat0";
/// The flight controller's line: the baud rate deploy/nuc.toml opens it at.
pub const FC_BAUD: u32 = 921_600;
/// The arm's servos' bus, beside the flight controller's tty: the baud rate deploy/nuc.toml
/// opens it at (the X-series' 1 Mbps).
pub const ARM_TTY: &str = "arm.tty";
pub const ARM_BAUD: u32 = 1_000_000;

pub struct HilOptions {
    /// What the rig plays: a scenario (a task in a world), or a world and the task flown in
    /// it (the plant needs the vehicle, the arm and where the vehicle stands).
    pub scenario: Option<PathBuf>,
    pub world: Option<PathBuf>,
    pub task: Option<PathBuf>,
    pub seed: u64,
    pub duration_s: f64,
    /// The namespaces' prefix (NAME-rig, NAME-nuc).
    pub name: String,
    /// Where the flight controller's tty is linked.
    pub tty: PathBuf,
    /// The rig's iceoryx2 namespace (its truth, for `omav up --truth-from`).
    pub namespace: Option<String>,
    /// What the rig does to its devices (`unplug:DEVICE@Ts+Dms`, `noise:fc@Ts+Dms`; times
    /// from the rig's start).
    pub faults: Vec<String>,
    /// The vehicle's own sensors over the task's (deploy/nuc.toml's `run.sensors`): the rig
    /// plays its devices at the vehicle's rates.
    pub sensors: Option<PathBuf>,
    pub json: bool,
}

/// The two network namespaces and their veth pairs; removed when dropped (removing a
/// namespace removes the veth ends in it, and so the pairs).
struct Netns {
    rig: String,
    nuc: String,
}

fn ip(args: &[&str]) -> Result<()> {
    let out = Command::new("ip").args(args).output().context("cannot run `ip` (iproute2)")?;
    ensure!(out.status.success(), "`ip {}`: {}", args.join(" "), String::from_utf8_lossy(&out.stderr).trim());
    Ok(())
}

impl Netns {
    fn create(name: &str) -> Result<Self> {
        let n = Self { rig: format!("{name}-rig"), nuc: format!("{name}-nuc") };
        let existing = Command::new("ip").args(["netns", "list"]).output().context("cannot run `ip netns list`")?;
        let list = String::from_utf8_lossy(&existing.stdout);
        for ns in [&n.rig, &n.nuc] {
            if list.lines().any(|l| l.split_whitespace().next() == Some(ns.as_str())) {
                bail!("network namespace {ns} exists already (another rig, or one that did not end: `ip netns del {ns}`)");
            }
        }
        ip(&["netns", "add", &n.rig])?;
        // From here on, an error drops `n`, whose Drop removes what was made.
        ip(&["netns", "add", &n.nuc])?;
        for (pair, a, b) in [("m", MOCAP_IF, MOCAP_IF), ("e", ECAT_IF, ECAT_IF)] {
            // Created in the rig's namespace (short temporary names), one end moved across.
            let (ra, nb) = (format!("hil{pair}r{}", std::process::id() % 10000), format!("hil{pair}n{}", std::process::id() % 10000));
            ip(&["-n", &n.rig, "link", "add", &ra, "type", "veth", "peer", "name", &nb, "netns", &n.nuc])?;
            ip(&["-n", &n.rig, "link", "set", &ra, "name", a])?;
            ip(&["-n", &n.nuc, "link", "set", &nb, "name", b])?;
        }
        for (ns, addr) in [(&n.rig, RIG_MOCAP_ADDR), (&n.nuc, NUC_MOCAP_ADDR)] {
            ip(&["-n", ns, "addr", "add", &format!("{addr}/24"), "dev", MOCAP_IF])?;
            for dev in ["lo", MOCAP_IF, ECAT_IF] {
                ip(&["-n", ns, "link", "set", dev, "up"])?;
            }
            // Multicast leaves and arrives on the mocap network, as the route on a vehicle's
            // computer says (docs/deploy.md).
            ip(&["-n", ns, "route", "add", "224.0.0.0/4", "dev", MOCAP_IF])?;
        }
        Ok(n)
    }
}

impl Drop for Netns {
    fn drop(&mut self) {
        for ns in [&self.rig, &self.nuc] {
            if let Err(e) = ip(&["netns", "del", ns]) {
                eprintln!("omav hil: {e}");
            }
        }
    }
}

/// The tty's directory, made private; removed (with the link, if the rig left it) on drop.
struct TtyDir(PathBuf);

impl Drop for TtyDir {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.0);
    }
}

pub fn hil(o: &HilOptions) -> Result<()> {
    ensure!(omav_runtime::effective_uid() == 0, "omav hil makes network namespaces and raw EtherCAT sockets: run it as root (CAP_NET_ADMIN, CAP_NET_RAW)");
    let dir = o.tty.parent().filter(|p| !p.as_os_str().is_empty()).context("--tty: a path in a directory of its own")?;
    ensure!(!dir.exists(), "{} exists already: the rig makes its tty's directory fresh (another rig, or one that did not end: remove it)", dir.display());
    std::fs::create_dir_all(dir).with_context(|| format!("cannot create {}", dir.display()))?;
    let tty_dir = TtyDir(dir.to_path_buf());
    std::fs::set_permissions(dir, std::os::unix::fs::PermissionsExt::from_mode(0o700)).with_context(|| format!("cannot make {} private", dir.display()))?;
    let net = Netns::create(&o.name)?;
    let namespace = o.namespace.clone().unwrap_or_else(|| format!("hil{}", std::process::id()));
    for f in &o.faults {
        match omav_kit::device::RigFault::parse(f) {
            Some(Ok(u)) => ensure!(u.at_s < o.duration_s, "--fault {f}: at {} s, past the rig's end ({} s)", u.at_s, o.duration_s),
            Some(Err(e)) => bail!("--fault {f}: {e}"),
            None => bail!("--fault {f}: the rig acts on its devices only: unplug:DEVICE@Ts+Dms (fc, mocap, ft) or noise:fc@Ts+Dms"),
        }
    }
    let run_dir = crate::up::run_dir_of(&namespace);
    crate::up::create_run_dir(&run_dir, &namespace)?;
    let scenario = match (&o.scenario, &o.world, &o.task) {
        (Some(s), None, None) => s.clone(),
        (None, Some(w), Some(t)) => {
            let p = run_dir.join("scenario.toml");
            std::fs::write(&p, omav_experiment::scenario::scenario_text(t, w)?).with_context(|| format!("cannot write {}", p.display()))?;
            p
        }
        _ => bail!("omav hil plays a scenario (--scenario) or a world and the task flown in it (--world and --task)"),
    };
    let res = omav_experiment::scenario::resolve_simulated(&scenario)?;
    let res = res.with_sensors_if(o.sensors.as_deref())?;
    let task = omav_experiment::scenario::task_path(&scenario).context("the scenario names no task")?;
    let exe = std::env::current_exe().context("cannot find the omav executable")?;
    let natnet = format!("natnet:{RIG_MOCAP_ADDR}:1510?multicast=239.255.42.99:1511&interface={MOCAP_IF}");
    let fc = format!("mavlink:serial:{}:{FC_BAUD}", o.tty.display());
    let mut cmd = Command::new("ip");
    cmd.args(["netns", "exec", &net.rig]).arg(&exe).args(["service", "plant", "--rig", "--source", "sim-wire", "--scenario"]).arg(&scenario);
    cmd.args(["--seed", &o.seed.to_string(), "--namespace", &namespace, "--run-dir"]).arg(&run_dir);
    cmd.args(["--duration", &o.duration_s.to_string(), "--ethercat-interface", ECAT_IF, "--device", &fc, "--device", &natnet]);
    if !matches!(omav_models::Arm::new(&res.arm).kind, omav_models::ArmKind::Stick(_)) {
        // The delta's three servos on their bus (a stick has none).
        cmd.args(["--device", &format!("dynamixel:serial:{}:{ARM_BAUD}", dir.join(ARM_TTY).display())]);
    }
    for f in &o.faults {
        cmd.args(["--rig-fault", f]);
    }
    if let Some(s) = &o.sensors {
        cmd.arg("--sensors").arg(std::fs::canonicalize(s).with_context(|| format!("--sensors {}", s.display()))?);
    }
    // Ctrl-C and the unit's stop reach the rig (the plant ends cleanly on them); this process
    // waits for it, then removes the namespaces.
    wait_through_stop_signals();
    let mut child = cmd.spawn().context("cannot start the rig's plant")?;
    eprintln!(
        "omav hil: the rig runs in {} for {} s ({}, seed {}; its truth in namespace {namespace}); fly the vehicle's set against it:\n  ip netns exec {} omav up --manifest deploy/nuc.toml --overlay deploy/hil.toml --task {} --truth-from {namespace}",
        net.rig,
        o.duration_s,
        res.scenario.name,
        o.seed,
        net.nuc,
        task.display()
    );
    let status = child.wait().context("waiting for the rig")?;
    let counters: Result<omav_kit::counters::Plant, _> = omav_kit::counters::read(&run_dir, omav_kit::Service::Plant);
    drop(net);
    drop(tty_dir);
    let plant = counters.with_context(|| format!("the rig's plant ended ({status}) without its counters; its log: {}", run_dir.join("plant.log").display()))?;
    crate::up::mark_ended(&run_dir);
    let v = serde_json::json!({
        "scenario": scenario.display().to_string(),
        "seed": o.seed,
        "duration_s": plant.ticks as f64 / res.plant.integration.rate_hz,
        "rig": plant,
        "run_dir": run_dir.display().to_string(),
    });
    if o.json {
        println!("{v}");
    } else {
        println!("omav hil: {:.1} s played; collisions {}, highest {:.3} m", v["duration_s"], plant.collisions, plant.truth.max_height_m);
    }
    ensure!(status.success(), "the rig's plant failed ({status}); its log: {}", run_dir.join("plant.log").display());
    Ok(())
}

/// SIGINT and SIGTERM no longer end this process (the rig's plant gets them too, from the
/// terminal's process group or the unit's stop, and ends; this one then cleans up). A handler
/// that does nothing rather than SIG_IGN: an ignored signal would stay ignored in the child
/// across exec, a handler does not.
fn wait_through_stop_signals() {
    extern "C" fn nothing(_: libc::c_int) {}
    // SAFETY: installs a handler that touches nothing, for two signals this process does not
    // otherwise handle; std's child wait retries on EINTR.
    unsafe {
        libc::signal(libc::SIGINT, nothing as *const () as libc::sighandler_t);
        libc::signal(libc::SIGTERM, nothing as *const () as libc::sighandler_t);
    }
}
