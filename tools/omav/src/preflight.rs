//! `omav preflight`: attach to a running set (read-only, as `omav latency` does) and check
//! what must hold before the vehicle may arm: each sensor topic at its manifest rate (±10 %),
//! each wire link up, the EKF converged (position and attitude uncertainty below a bound, no
//! sensor lost), the FT path zeroed (the estimated interaction force near zero while nothing
//! touches the tool: the tare and the tool's compensation done), and no service stalled,
//! dead or restarting ([`omav_supervisor::preflight`] has the checks; the supervisor's gate
//! refuses `omav ctl arm` on the same). Each check prints its value and verdict; the exit
//! code is 1 when one fails.

use anyhow::Result;
use omav_kit::{drain, TOPIC_QOS};
use omav_messages::topics as t;
use omav_runtime::{monotonic_ns, run_loop, Ports};
use omav_supervisor::preflight::{checks, Observed, Window};
use std::path::PathBuf;

/// How often the window's topics are drained.
const INTERVAL: core::time::Duration = core::time::Duration::from_millis(2);

pub struct PreflightOptions {
    pub namespace: Option<String>,
    pub duration_s: f64,
    pub manifest: PathBuf,
    pub json: bool,
}

/// Watches the set for `duration_s`.
fn observe(namespace: &str, duration_s: f64) -> Result<Observed> {
    let p = Ports::new("omav-preflight", namespace)?;
    let wake = p.wake_listener("preflight")?;
    let mut s_ft = p.subscriber(&t::SENSORS_FT, &TOPIC_QOS)?;
    let mut s_imu = p.subscriber(&t::SENSORS_IMU, &TOPIC_QOS)?;
    let mut s_mocap = p.subscriber(&t::SENSORS_MOCAP, &TOPIC_QOS)?;
    let mut s_est = p.subscriber(&t::ESTIMATE_STATE, &TOPIC_QOS)?;
    let mut s_wp = p.subscriber(&t::SENSORS_WORKPIECES, &TOPIC_QOS)?;
    let mut s_health = p.subscriber(&t::SYSTEM_HEALTH, &TOPIC_QOS)?;
    let start = monotonic_ns();
    let mut w = Window::new(start);
    let stop = start + (duration_s * 1e9) as u64;
    run_loop(&wake, INTERVAL, || {
        drain(&mut s_ft, |_| w.sensor(0, 1))?;
        drain(&mut s_imu, |_| w.sensor(1, 1))?;
        drain(&mut s_mocap, |_| w.sensor(2, 1))?;
        drain(&mut s_est, |e| w.estimate(&e))?;
        drain(&mut s_wp, |m| w.workpieces(&m))?;
        drain(&mut s_health, |h| w.health(&h))?;
        Ok(monotonic_ns() < stop)
    })?;
    Ok(w.observed(monotonic_ns()))
}

pub fn preflight(o: &PreflightOptions) -> Result<bool> {
    let ns = crate::the_set(o.namespace.as_deref())?;
    let m = omav_kit::manifest::load(&o.manifest)?;
    let rates: Vec<(String, f64)> = m.manifest.topic.iter().map(|t| (t.name.clone(), t.rate_hz)).collect();
    let names: Vec<String> = m.manifest.service.iter().map(|s| s.name.clone()).collect();
    // The task the set flies: its scenario, from its processes' command lines (a relative
    // path is the process's: read from its working directory). Only an operated set arms by
    // the operator's word; one that flies on its own left its start at once.
    let procs = omav_supervisor::watch::find_services(Some(&ns)).unwrap_or_default();
    let operated = procs.iter().any(|f| f.args.iter().any(|a| a == "--operator"));
    let scenario = procs.iter().filter(|_| operated).find_map(|f| {
        let p = PathBuf::from(&f.args.windows(2).find(|w| w[0] == "--scenario")?[1]);
        Some(if p.is_relative() { std::fs::read_link(format!("/proc/{}/cwd", f.pid)).ok()?.join(p) } else { p })
    });
    let start = match &scenario {
        Some(path) => omav_experiment::resolve(path).ok().as_ref().and_then(omav_supervisor::preflight::TaskStart::of),
        None => None,
    };
    let seen = observe(&ns, o.duration_s)?;
    let cs = checks(&seen, &rates, &names, start.as_ref());
    let ready = cs.iter().all(|c| c.pass != Some(false));
    if o.json {
        let v = serde_json::json!({
            "namespace": ns,
            "window_s": seen.window_s,
            "ready": ready,
            "checks": cs.iter().map(|c| serde_json::json!({"check": c.name, "value": c.value, "pass": c.pass})).collect::<Vec<_>>(),
        });
        println!("{}", serde_json::to_string(&v)?);
    } else {
        for c in &cs {
            let verdict = match c.pass {
                Some(true) => "ok",
                Some(false) => "FAIL",
                None => "n/a",
            };
            println!("{:<20} {:<5} {}", c.name, verdict, c.value);
        }
        println!("{}", if ready { "ready to arm" } else { "NOT ready to arm" });
    }
    Ok(ready)
}
