//! `omav bench chain`: the floor under the set's latency, measured in the same invocation as
//! the set itself. (a) A bare iceoryx2 chain: N processes in a ring, each hop a plain payload
//! of the size of the set's message on that hop (hw/ft, sensors/ft, estimate/state,
//! control/wrench, hw/actuators) with the set's topic limits (`TOPIC_QOS`), a wake-up event to
//! the next process, and the same WaitSet loop (`run_loop`, heartbeat included); no decoding,
//! no validation, no work. Process 0 stands where the plant stands: it sends a frame stamped
//! with its monotonic time every millisecond and times the frame's return. Each process runs
//! with the knobs (cpu, SCHED_FIFO priority, nice) the manifest gives the service at its place
//! in the set's chain. (b) The set: `omav up --manifest M --duration S --json`, whose plant
//! times each sensor sample to the actuator frame it leads to. Both distributions and their
//! ratio are printed: the machine's absolute figures move from hour to hour, a ratio in one
//! run much less.

use anyhow::{bail, Context, Result};
use omav_kit::TOPIC_QOS;
use omav_messages::{ControlWrench, EstimateState, HwActuators, HwFt, SensorsFt};
use omav_runtime::{monotonic_ns, run_loop, Histogram, LoopEnd, Ports, RtKnobs, WaitStrategy};
use std::path::Path;
use std::time::Duration;

/// The most hops (processes) a bare chain may have.
pub const MAX_HOPS: usize = 8;
/// The set's chain from a sensor sample to the actuator frame, in order: the service at each
/// place (whose manifest knobs the bare chain's process there takes).
pub const CHAIN: [&str; 5] = ["plant", "ft-driver", "ekf", "controller", "actuator-bridge"];
/// The hops' topics (a bench namespace of their own, never the set's).
const HOP_TOPICS: [&str; MAX_HOPS] = ["bench/hop0", "bench/hop1", "bench/hop2", "bench/hop3", "bench/hop4", "bench/hop5", "bench/hop6", "bench/hop7"];
/// The processes' wake-up events.
const HOP_NAMES: [&str; MAX_HOPS] = ["bench0", "bench1", "bench2", "bench3", "bench4", "bench5", "bench6", "bench7"];
/// How often the source sends a frame: the plant's tick.
const SEND_PERIOD_NS: u64 = 1_000_000;
/// The source's loop interval: its tick (it also wakes on every returned frame).
const SOURCE_INTERVAL: Duration = Duration::from_millis(1);
/// How often a relay wakes without a frame (to notice the end, or an orphaning).
const RELAY_INTERVAL: Duration = Duration::from_millis(10);
/// Frames returned before timing starts (every process past its start-up).
const WARM_UP_FRAMES: u64 = 500;
/// A relay gives up this long after its start when no end frame came (its source died).
const RELAY_LIMIT_MARGIN_S: f64 = 30.0;
/// The origin word of the frame that ends the chain.
const END: u64 = u64::MAX;

/// Payload words (u64) of the set's message on each of its five hops, rounded up.
const W_HW_FT: usize = core::mem::size_of::<HwFt>().div_ceil(8);
const W_SENSORS_FT: usize = core::mem::size_of::<SensorsFt>().div_ceil(8);
const W_ESTIMATE: usize = core::mem::size_of::<EstimateState>().div_ceil(8);
const W_WRENCH: usize = core::mem::size_of::<ControlWrench>().div_ceil(8);
const W_HW_ACT: usize = core::mem::size_of::<HwActuators>().div_ceil(8);

/// What `omav bench chain` was asked.
pub struct ChainOptions<'a> {
    pub hops: usize,
    pub duration_s: f64,
    pub manifest: &'a Path,
    pub json: bool,
    /// The bare chain's wait strategy, instead of the manifest's per place.
    pub wait: Option<WaitStrategy>,
    /// The bare chain's CPUs per place (cycling), instead of the manifest's.
    pub pin: Vec<usize>,
}

impl ChainOptions<'_> {
    fn pin_of(&self, k: usize) -> Option<usize> {
        (!self.pin.is_empty()).then(|| self.pin[k % self.pin.len()])
    }
}

/// The manifest's knobs and wait strategy for the service at place `k` of the chain (the
/// strategy `wait` instead, when given).
fn knobs(manifest: &Path, k: usize, wait: Option<WaitStrategy>, cpu: Option<usize>) -> Result<(RtKnobs, WaitStrategy)> {
    let m = omav_kit::manifest::load(manifest).map_err(anyhow::Error::from)?;
    let name = CHAIN[k % CHAIN.len()];
    let s = m.manifest.service.iter().find(|s| s.name == name).with_context(|| format!("{}: no service {name}", manifest.display()))?;
    let w = match wait {
        Some(w) => w,
        None => WaitStrategy::parse(&s.wait).map_err(anyhow::Error::msg)?,
    };
    Ok((RtKnobs { cpu: cpu.or(s.cpu), fifo_priority: (s.priority > 0).then_some(s.priority), mlockall: false, nice: (s.nice != 0).then_some(s.nice), slice_ns: s.slice_ns() }, w))
}

/// `omav bench chain`.
pub fn chain(o: &ChainOptions) -> Result<()> {
    if !(2..=MAX_HOPS).contains(&o.hops) {
        bail!("--hops {}: from 2 to {MAX_HOPS}", o.hops);
    }
    omav_kit::manifest::load(o.manifest).map_err(anyhow::Error::from)?;
    let exe = std::env::current_exe()?;
    let bare = bare_chain(&exe, o)?;
    let set = set_chain(&exe, o)?;
    let ratio = |k: &str| {
        let (b, s) = (bare[k].as_f64().unwrap_or(0.0), set[k].as_f64().unwrap_or(0.0));
        if b > 0.0 {
            s / b
        } else {
            f64::NAN
        }
    };
    let keys = ["p50", "p90", "p99", "p999", "max"];
    let ratio_json: serde_json::Map<String, serde_json::Value> = keys.iter().map(|k| (k.to_string(), serde_json::json!(ratio(k)))).collect();
    if o.json {
        let wait = o.wait.map(|w| w.name()).unwrap_or_else(|| "manifest".into());
        println!(
            "{}",
            serde_json::json!({"hops": o.hops, "duration_s": o.duration_s, "manifest": o.manifest.display().to_string(), "bare_wait": wait, "bare_pin": o.pin, "bare": bare, "set": set, "ratio": ratio_json})
        );
    } else {
        println!("{} hops, {} s each, knobs from {} (µs)", o.hops, o.duration_s, o.manifest.display());
        println!("{:<6} {:>8} {:>8} {:>8} {:>8} {:>8} {:>8}", "", "p50", "p90", "p99", "p99.9", "max", "samples");
        for (name, v) in [("bare", &bare), ("set", &set)] {
            println!("{name:<6} {:>8} {:>8} {:>8} {:>8} {:>8} {:>8}", v["p50"], v["p90"], v["p99"], v["p999"], v["max"], v["samples"]);
        }
        println!("{:<6} {:>8.2} {:>8.2} {:>8.2} {:>8.2} {:>8.2}", "ratio", ratio("p50"), ratio("p90"), ratio("p99"), ratio("p999"), ratio("max"));
    }
    Ok(())
}

/// The bare chain: relays 1..hops spawned (each `omav bench hop`), the source here.
fn bare_chain(exe: &Path, o: &ChainOptions) -> Result<serde_json::Value> {
    let ns = format!("bench{}", std::process::id());
    let mut relays = Vec::new();
    for k in 1..o.hops {
        let child = std::process::Command::new(exe)
            .args(["bench", "hop", "--namespace", &ns, "--index", &k.to_string(), "--hops", &o.hops.to_string(), "--manifest"])
            .arg(o.manifest)
            .args(["--limit-s", &(o.duration_s + RELAY_LIMIT_MARGIN_S).to_string()])
            .args(o.wait.iter().flat_map(|w| ["--wait".to_string(), w.name()]))
            .args(o.pin_of(k).iter().flat_map(|c| ["--cpu".to_string(), c.to_string()]))
            .stdin(std::process::Stdio::null())
            .spawn()
            .context("cannot start a relay of the bare chain")?;
        relays.push(child);
    }
    let r = source(&ns, o);
    for mut c in relays {
        // Each relay ends on the end frame it forwarded; one that did not is stopped here.
        if r.is_err() {
            let _ = c.kill();
        }
        let _ = c.wait();
    }
    r
}

/// Process 0: sends a frame each millisecond, times the returned ones.
fn source(ns: &str, o: &ChainOptions) -> Result<serde_json::Value> {
    let (k, wait) = knobs(o.manifest, 0, o.wait, o.pin_of(0))?;
    let applied = omav_runtime::apply_rt(&k);
    let p = Ports::new("omav-bench0", ns)?;
    let wake = p.wake_listener(HOP_NAMES[0])?;
    wake.set_wait(wait);
    let next = p.waker(HOP_NAMES[1])?;
    let last = (o.hops - 1) % CHAIN.len();
    macro_rules! with_ports {
        ($w_in:expr) => {{
            let publ = p.bare_publisher::<[u64; W_HW_FT]>(HOP_TOPICS[0], &TOPIC_QOS)?;
            let sub = p.bare_subscriber::<[u64; $w_in]>(HOP_TOPICS[o.hops - 1], &TOPIC_QOS)?;
            source_loop(
                &wake,
                &next,
                o.duration_s,
                |frame: &mut [u64; W_HW_FT]| publ.send_copy(*frame).map(|_| ()).map_err(|e| anyhow::anyhow!("{e:?}")),
                || sub.receive().map(|s| s.map(|s| s.payload()[0])).map_err(|e| anyhow::anyhow!("{e:?}")),
            )
        }};
    }
    let mut v = match last {
        0 => with_ports!(W_HW_FT),
        1 => with_ports!(W_SENSORS_FT),
        2 => with_ports!(W_ESTIMATE),
        3 => with_ports!(W_WRENCH),
        _ => with_ports!(W_HW_ACT),
    }?;
    v["namespace"] = ns.into();
    v["source_knobs"] = applied.into();
    Ok(v)
}

fn source_loop<F, R>(wake: &omav_runtime::Wake, next: &omav_runtime::Waker, duration_s: f64, mut send: F, mut receive: R) -> Result<serde_json::Value>
where
    F: FnMut(&mut [u64; W_HW_FT]) -> Result<()>,
    R: FnMut() -> Result<Option<u64>>,
{
    let notify = notifier(wake);
    let mut hist = Histogram::new();
    let (mut returned, mut sent_timed, mut next_send) = (0u64, 0u64, 0u64);
    let mut timing_from: Option<u64> = None;
    // The end frame is out: wait for it to come back round.
    let mut ending = false;
    let mut frame = [0u64; W_HW_FT];
    let mut failure = None;
    let limit_ns = (duration_s * 1e9) as u64;
    let started = monotonic_ns();
    let end = run_loop(wake, SOURCE_INTERVAL, || {
        let step = (|| -> Result<bool> {
            while let Some(origin) = receive()? {
                let now = monotonic_ns();
                if origin == END {
                    // Every relay forwarded it after all it had: nothing is in flight.
                    return Ok(false);
                }
                returned += 1;
                if returned == WARM_UP_FRAMES {
                    timing_from = Some(now);
                }
                if timing_from.is_some_and(|t| origin >= t) {
                    hist.add_ns(now.saturating_sub(origin));
                }
            }
            let now = monotonic_ns();
            if now.saturating_sub(started) > limit_ns + (RELAY_LIMIT_MARGIN_S * 1e9) as u64 {
                bail!("the bare chain did not run through (returned {returned} frames, {WARM_UP_FRAMES} warm-up, the end frame not back)");
            }
            if ending {
                return Ok(true);
            }
            if timing_from.is_some_and(|t| now.saturating_sub(t) >= limit_ns) {
                frame[0] = END;
                send(&mut frame)?;
                notify(next)?;
                ending = true;
                return Ok(true);
            }
            if now >= next_send {
                next_send = now + SEND_PERIOD_NS;
                frame[0] = now;
                send(&mut frame)?;
                notify(next)?;
                if timing_from.is_some() {
                    sent_timed += 1;
                }
            }
            Ok(true)
        })();
        match step {
            Ok(go) => Ok(go),
            Err(e) => {
                failure = Some(e);
                Ok(false)
            }
        }
    })?;
    if let Some(e) = failure {
        return Err(e);
    }
    if !matches!(end, LoopEnd::Done) {
        bail!("the bare chain's source ended: {end:?}");
    }
    let mut v = hist.json();
    v["sent"] = sent_timed.into();
    v["lost"] = sent_timed.saturating_sub(hist.n()).into();
    Ok(v)
}

/// How a process of the bare chain tells the next that a frame is there: its wake event, or
/// nothing when the chain spins (its processes never sleep; a notification would only add
/// the sender's system call to every hop).
fn notifier(wake: &omav_runtime::Wake) -> impl Fn(&omav_runtime::Waker) -> Result<(), omav_runtime::RuntimeError> {
    let spinning = wake.wait_strategy() == WaitStrategy::Spin;
    move |next| if spinning { Ok(()) } else { next.wake() }
}

/// `omav bench hop`: relay `index` of a bare chain (spawned by `omav bench chain`).
pub fn hop(ns: &str, index: usize, hops: usize, manifest: &Path, limit_s: f64, wait: Option<WaitStrategy>, cpu: Option<usize>) -> Result<()> {
    if !(1..hops).contains(&index) || hops > MAX_HOPS {
        bail!("--index {index} of --hops {hops}: a relay is 1..hops-1, hops at most {MAX_HOPS}");
    }
    // What was not permitted is said (the source's own report is in the JSON).
    let (k, wait) = knobs(manifest, index, wait, cpu)?;
    for line in omav_runtime::apply_rt(&k).iter().filter(|l| !l.ends_with("applied")) {
        eprintln!("bench hop {index}: {line}");
    }
    let p = Ports::new(&format!("omav-{}", HOP_NAMES[index]), ns)?;
    let wake = p.wake_listener(HOP_NAMES[index])?;
    wake.set_wait(wait);
    let notify = notifier(&wake);
    let next = p.waker(HOP_NAMES[(index + 1) % hops])?;
    let limit_ns = (limit_s * 1e9) as u64;
    let started = monotonic_ns();
    macro_rules! relay {
        ($w_in:expr, $w_out:expr) => {{
            let sub = p.bare_subscriber::<[u64; $w_in]>(HOP_TOPICS[index - 1], &TOPIC_QOS)?;
            let publ = p.bare_publisher::<[u64; $w_out]>(HOP_TOPICS[index], &TOPIC_QOS)?;
            let mut out = [0u64; $w_out];
            let mut failure = None;
            run_loop(&wake, RELAY_INTERVAL, || {
                loop {
                    match sub.receive() {
                        Ok(Some(s)) => {
                            out[0] = s.payload()[0];
                            if let Err(e) = publ.send_copy(out) {
                                failure = Some(format!("{e:?}"));
                                return Ok(false);
                            }
                            notify(&next)?;
                            if out[0] == END {
                                return Ok(false);
                            }
                        }
                        Ok(None) => break,
                        Err(e) => {
                            failure = Some(format!("{e:?}"));
                            return Ok(false);
                        }
                    }
                }
                Ok(monotonic_ns().saturating_sub(started) < limit_ns)
            })?;
            if let Some(e) = failure {
                bail!("bench hop {index}: {e}");
            }
            Ok(())
        }};
    }
    // This relay's place: the set's message before it and its own.
    match index % CHAIN.len() {
        0 => relay!(W_HW_ACT, W_HW_FT),
        1 => relay!(W_HW_FT, W_SENSORS_FT),
        2 => relay!(W_SENSORS_FT, W_ESTIMATE),
        3 => relay!(W_ESTIMATE, W_WRENCH),
        _ => relay!(W_WRENCH, W_HW_ACT),
    }
}

/// The set's own chain: `omav up` for the same time, its plant's end-to-end histogram.
fn set_chain(exe: &Path, o: &ChainOptions) -> Result<serde_json::Value> {
    let out = std::process::Command::new(exe)
        .args(["up", "--manifest"])
        .arg(o.manifest)
        .args(["--duration", &o.duration_s.to_string(), "--json"])
        .stdin(std::process::Stdio::null())
        .stderr(std::process::Stdio::null())
        .output()
        .context("cannot run omav up")?;
    if !out.status.success() {
        bail!("omav up failed ({}): {}", out.status, String::from_utf8_lossy(&out.stdout));
    }
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).context("omav up --json printed no JSON object")?;
    let mut e2e = v["latency_e2e_us"].clone();
    if !e2e.is_object() {
        bail!("omav up's JSON has no latency_e2e_us");
    }
    for k in ["deadline_misses", "namespace", "leftover_services"] {
        e2e[k] = v[k].clone();
    }
    Ok(e2e)
}
