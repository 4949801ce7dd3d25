//! The set's processes as /proc shows them: every `omav service NAME ... --namespace NS`
//! (what a supervisor adopts, what `omav fault` signals, and how a service whose supervisor
//! died tells whether its set's plant still runs).

use crate::Service;

/// A running `omav service` process, found in /proc.
#[derive(Debug, Clone)]
pub struct Found {
    pub pid: u32,
    pub service: String,
    pub namespace: String,
    /// Its command line after `service NAME`.
    pub args: Vec<String>,
}

/// Every running `omav service NAME ... --namespace NS` process (of namespace `ns`, if given).
pub fn find_services(ns: Option<&str>) -> std::io::Result<Vec<Found>> {
    let mut found = Vec::new();
    for e in std::fs::read_dir("/proc")?.flatten() {
        let Ok(pid) = e.file_name().to_string_lossy().parse::<u32>() else { continue };
        let Ok(c) = std::fs::read(e.path().join("cmdline")) else { continue };
        let args: Vec<String> = c.split(|b| *b == 0).filter(|a| !a.is_empty()).map(|a| String::from_utf8_lossy(a).into_owned()).collect();
        let Some(k) = args.windows(2).position(|w| w[0] == "service" && Service::from_name(&w[1]).is_ok()) else { continue };
        let namespace = args.windows(2).find(|w| w[0] == "--namespace").map(|w| w[1].clone()).unwrap_or_default();
        if ns.is_none_or(|n| n == namespace) {
            found.push(Found { pid, service: args[k + 1].clone(), namespace, args: args[k + 2..].to_vec() });
        }
    }
    Ok(found)
}

/// Whether `namespace`'s plant runs (read from /proc).
pub fn plant_alive(namespace: &str) -> bool {
    find_services(Some(namespace)).is_ok_and(|f| f.iter().any(|s| s.service == Service::Plant.name()))
}
