//! What the end-to-end tests share: the real `omav` binary, spawned with a watchdog, and the
//! checks for what a run leaves behind.
#![allow(dead_code)] // each test binary uses its own part

use std::io::Read;
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

/// Longest any single command may take before the test kills it and fails.
pub const WATCHDOG: Duration = Duration::from_secs(300);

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
    let child = Command::new(env!("CARGO_BIN_EXE_omav")).args(args).current_dir(root()).stdout(Stdio::piped()).stderr(Stdio::piped()).spawn().expect("spawn omav");
    finish(child, &format!("omav {args:?}"))
}

/// Waits for a spawned command (with piped output) to its end, under the watchdog.
pub fn finish(mut child: std::process::Child, what: &str) -> Out {
    let start = Instant::now();
    // Drain the pipes on threads: a chatty child must not block on a full pipe.
    let mut so = child.stdout.take().unwrap();
    let mut se = child.stderr.take().unwrap();
    let to = std::thread::spawn(move || {
        let mut s = String::new();
        so.read_to_string(&mut s).ok();
        s
    });
    let te = std::thread::spawn(move || {
        let mut s = String::new();
        se.read_to_string(&mut s).ok();
        s
    });
    let status = loop {
        if let Some(s) = child.try_wait().unwrap() {
            break s;
        }
        if start.elapsed() > WATCHDOG {
            child.kill().ok();
            panic!("{what} hung for {WATCHDOG:?}");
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
    let mut out = Vec::new();
    for e in std::fs::read_dir("/proc").unwrap().flatten() {
        if let Ok(c) = std::fs::read(e.path().join("cmdline")) {
            let c = String::from_utf8_lossy(&c).replace('\0', " ");
            if c.contains(" service ") && c.contains(&format!("--namespace {namespace} ")) {
                out.push(c);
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
