//! What the end-to-end tests share: the real `omav` binary, spawned with a watchdog, and the
//! checks for what a run leaves behind.
#![allow(dead_code)] // each test binary uses its own part

use std::io::Read;
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

/// Longest any single command may take before the test kills it and fails: a guard against
/// a hang, not a speed limit. A lockstep run waits for every service on every tick and has no
/// wall-clock bound: on this starved VM a 25 s hover ran at 0.08 of real time (22 354 ticks
/// in 300 s, still advancing when 300 s killed it, twice).
pub const WATCHDOG: Duration = Duration::from_secs(600);
/// How long a command that hung has to stop on SIGTERM before it is killed.
const HUNG_STOP: Duration = Duration::from_secs(15);

/// The repository root (the commands run there, so `deploy/...` paths resolve).
pub fn root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../..").canonicalize().unwrap()
}

pub struct Out {
    pub code: i32,
    pub stdout: String,
    pub stderr: String,
}

/// Runs `omav ARGS` to its end (killed and failed past [`WATCHDOG`]).
pub fn omav(args: &[&str]) -> Out {
    finish(spawn_omav(args), &format!("omav {args:?}"))
}

/// Starts `omav ARGS` in the repository with its output piped, for [`finish`] to wait on.
pub fn spawn_omav(args: &[&str]) -> std::process::Child {
    Command::new(env!("CARGO_BIN_EXE_omav")).args(args).current_dir(root()).stdout(Stdio::piped()).stderr(Stdio::piped()).spawn().expect("spawn omav")
}

/// Waits for a spawned command (with piped output) to its end, under the watchdog.
pub fn finish(mut child: std::process::Child, what: &str) -> Out {
    let start = Instant::now();
    // Drain the pipes on threads: a chatty child must not block on a full pipe.
    // (A pipe the caller took already, e.g. to wait on a line, reads as empty.)
    let mut so = child.stdout.take();
    let mut se = child.stderr.take();
    let to = std::thread::spawn(move || {
        let mut s = String::new();
        if let Some(so) = so.as_mut() {
            so.read_to_string(&mut s).ok();
        }
        s
    });
    let te = std::thread::spawn(move || {
        let mut s = String::new();
        if let Some(se) = se.as_mut() {
            se.read_to_string(&mut s).ok();
        }
        s
    });
    let status = loop {
        if let Some(s) = child.try_wait().unwrap() {
            break s;
        }
        if start.elapsed() > WATCHDOG {
            // SIGTERM first: `omav up` then stops its set as on Ctrl-C, and its logs, the
            // services' counters and what it printed survive to say where it hung (a SIGKILL
            // lost the supervisor's log of a lockstep run that stood at one tick).
            Command::new("kill").args(["-TERM", &child.id().to_string()]).status().ok();
            let term = Instant::now();
            while child.try_wait().ok().flatten().is_none() && term.elapsed() < HUNG_STOP {
                std::thread::sleep(Duration::from_millis(50));
            }
            child.kill().ok();
            child.wait().ok();
            let (out, err) = (to.join().unwrap_or_default(), te.join().unwrap_or_default());
            let tail = |t: &str| {
                let mut i = t.len().saturating_sub(8000);
                while !t.is_char_boundary(i) {
                    i += 1;
                }
                t[i..].to_string()
            };
            panic!("{what} hung for {WATCHDOG:?}; its stdout: {}\nits stderr (the end): {}", tail(&out), tail(&err));
        }
        std::thread::sleep(Duration::from_millis(20));
    };
    Out { code: status.code().unwrap_or(-1), stdout: to.join().unwrap(), stderr: te.join().unwrap() }
}

/// The single JSON object a successful `--json` run prints.
pub fn json(o: &Out) -> serde_json::Value {
    assert_eq!(o.code, 0, "stderr: {}", o.stderr);
    let lines: Vec<&str> = o.stdout.lines().collect();
    assert_eq!(lines.len(), 1, "exactly one JSON object: {}", o.stdout);
    serde_json::from_str(lines[0]).expect("valid JSON")
}

/// The `omav service` processes of a namespace still alive (from /proc).
pub fn service_processes(namespace: &str) -> Vec<String> {
    service_pids(namespace).into_iter().map(|(_, c)| c).collect()
}

/// The pids and command lines of a namespace's `omav service` processes (from /proc).
pub fn service_pids(namespace: &str) -> Vec<(u32, String)> {
    let mut out = Vec::new();
    for e in std::fs::read_dir("/proc").unwrap().flatten() {
        let Some(pid) = e.file_name().to_str().and_then(|n| n.parse::<u32>().ok()) else { continue };
        if let Ok(c) = std::fs::read(e.path().join("cmdline")) {
            let c = String::from_utf8_lossy(&c).replace('\0', " ");
            if c.contains(" service ") && c.contains(&format!("--namespace {namespace} ")) {
                out.push((pid, c));
            }
        }
    }
    out
}

/// Nothing of a finished run may remain: no process, no iceoryx2 service, no dead node.
pub fn assert_nothing_left(namespace: &str) {
    assert!(service_processes(namespace).is_empty(), "left running: {:?}", service_processes(namespace));
    assert_eq!(omav_runtime::live_services(namespace).unwrap(), Vec::<String>::new(), "iceoryx2 services left behind");
}

/// A fresh directory under the system temp dir, removed on drop (also when the test fails).
pub struct TmpDir(pub PathBuf);

impl TmpDir {
    pub fn new(tag: &str) -> Self {
        let nanos = std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).unwrap().as_nanos();
        let p = std::env::temp_dir().join(format!("omav-test-{tag}-{}-{nanos}", std::process::id()));
        std::fs::create_dir_all(&p).unwrap();
        TmpDir(p)
    }
}

impl Drop for TmpDir {
    fn drop(&mut self) {
        std::fs::remove_dir_all(&self.0).ok();
    }
}

/// Polls `cond` until it holds (every 50 ms); panics naming `what` past `timeout`. What the
/// tests wait on instead of a fixed sleep: a state of the set, not a number of seconds.
pub fn wait_until(what: &str, timeout: Duration, mut cond: impl FnMut() -> bool) {
    let start = Instant::now();
    while !cond() {
        assert!(start.elapsed() < timeout, "timed out after {timeout:?} waiting for {what}");
        std::thread::sleep(Duration::from_millis(50));
    }
}

/// The services of a process set, as `omav up` spawns them from deploy/sim.toml.
pub const SET: [&str; 9] = ["plant", "ft-driver", "imu-driver", "mocap-driver", "ekf", "trajectory", "controller", "actuator-bridge", "recorder"];

/// Whether every service of the set runs in `namespace` (one process each).
pub fn set_running(namespace: &str) -> bool {
    let running = service_processes(namespace);
    SET.iter().all(|s| running.iter().any(|c| c.contains(&format!(" service {s} "))))
}

/// The run directory `omav up` uses for a namespace (the same temp dir as the test's).
pub fn run_dir(namespace: &str) -> PathBuf {
    std::env::var_os("OMAV_RUN_ROOT").map(PathBuf::from).unwrap_or_else(std::env::temp_dir).join(format!("omav-{namespace}"))
}

/// What a (possibly still growing) MCAP of a running set shows so far: the messages read,
/// the last simulated time on `sim/truth` (s) and since when (s) the tool has touched a
/// workpiece without a break (None: not in contact at the last truth sample).
#[derive(Debug, Default, Clone, Copy)]
pub struct Progress {
    pub messages: u64,
    pub sim_time_s: f64,
    pub contact_since_s: Option<f64>,
}

/// Reads what has reached the disk of an MCAP being written (the recorder writes whole
/// chunks; a torn last record ends the read).
pub fn progress(log: &Path) -> Progress {
    use omav_messages::RosType;
    let mut p = Progress::default();
    let Ok(bytes) = std::fs::read(log) else { return p };
    let Ok(stream) = mcap::MessageStream::new(&bytes) else { return p };
    for m in stream {
        let Ok(m) = m else { break };
        p.messages += 1;
        if m.channel.topic.trim_start_matches('/') == omav_messages::topics::SIM_TRUTH.name {
            if let Ok(t) = omav_messages::SimTruth::decode_cdr(&m.data) {
                p.sim_time_s = t.header.stamp_ns as f64 * 1e-9;
                p.contact_since_s = if t.in_contact != 0 { p.contact_since_s.or(Some(p.sim_time_s)) } else { None };
            }
        }
    }
    p
}

/// Waits until a running set's recorder has logged `what` (re-reading its MCAP only when
/// the file grew).
pub fn wait_for_log(namespace: &str, what: &str, timeout: Duration, mut cond: impl FnMut(&Progress) -> bool) -> Progress {
    let log = run_dir(namespace).join("run.mcap");
    let (mut size, mut last) = (u64::MAX, Progress::default());
    wait_until(what, timeout, || {
        let s = std::fs::metadata(&log).map(|m| m.len()).unwrap_or(0);
        if s != size {
            size = s;
            last = progress(&log);
        }
        cond(&last)
    });
    last
}

/// Takes a spawned child's piped stderr and gathers it on a thread: the text so far, to wait
/// on a line (then [`finish`] reads that pipe as empty).
pub fn gather_stderr(child: &mut std::process::Child) -> std::sync::Arc<std::sync::Mutex<String>> {
    use std::io::BufRead;
    let text = std::sync::Arc::new(std::sync::Mutex::new(String::new()));
    let se = child.stderr.take().expect("stderr piped");
    let t = text.clone();
    std::thread::spawn(move || {
        for line in std::io::BufReader::new(se).lines() {
            let Ok(line) = line else { break };
            let mut g = t.lock().unwrap();
            g.push_str(&line);
            g.push('\n');
        }
    });
    text
}
