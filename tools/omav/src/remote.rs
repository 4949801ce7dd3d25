//! The ground side of the link (services/ground-link): `omav ctl --remote`, `omav view
//! --remote` and `omav latency --remote` reach a vehicle's set through its ground link over
//! Zenoh, as a client of the vehicle's endpoint with the user and password of a credentials
//! file. docs/operations.md "From the ground".

use anyhow::{bail, Context, Result};
use omav_runtime::monotonic_ns;
use omav_svc_ground_link::{config, ground_zenoh_config, proto, schema_of};
use std::path::PathBuf;
use std::time::Duration;
use zenoh::Wait;

/// How long opening the session may take before the vehicle counts as unreachable (ms).
pub const CONNECT_TIMEOUT_MS: u64 = 5000;
/// How long the link's description is waited for.
pub const INFO_TIMEOUT: Duration = Duration::from_secs(3);
/// How often `latency --remote` probes the vehicle's clock.
pub const PING_PERIOD: Duration = Duration::from_millis(100);
/// A probe unanswered after this is lost.
pub const PING_TIMEOUT: Duration = Duration::from_millis(1000);
/// No sample at all for this long is an outage of the link.
pub const OUTAGE_NS: u64 = 1_000_000_000;
/// Samples received and not yet counted (the subscriber's queue).
pub const SAMPLE_QUEUE: usize = 65_536;
/// The most latency samples kept per topic.
const MAX_SAMPLES: usize = 200_000;

/// Where a ground tool reaches the vehicle.
#[derive(clap::Args, Debug, Clone)]
pub struct RemoteArgs {
    /// Run from the ground, through a vehicle's ground link: its Zenoh endpoint
    /// (tcp/ADDRESS:PORT, the link configuration's `listen`).
    #[arg(long)]
    pub remote: Option<String>,
    /// The vehicle's name on the link (its configuration's `vehicle`; default: the one that
    /// answers).
    #[arg(long, requires = "remote")]
    pub vehicle: Option<String>,
    /// A file with one `user:password` line (mode 0600) the vehicle's dictionary knows.
    /// Without it the vehicle refuses the connection.
    #[arg(long, requires = "remote")]
    pub credentials: Option<PathBuf>,
}

/// A session with a vehicle's link, and its description.
pub struct Link {
    pub session: zenoh::Session,
    pub info: proto::LinkInfo,
    pub endpoint: String,
}

/// Opens a client session to the vehicle and asks for its link's description.
pub fn connect(r: &RemoteArgs) -> Result<Link> {
    let endpoint = r.remote.clone().context("no --remote endpoint")?;
    let credentials = r.credentials.as_deref().map(config::read_credentials).transpose()?;
    let cfg = ground_zenoh_config(&endpoint, credentials.as_ref().map(|(u, p)| (u.as_str(), p.as_str())), CONNECT_TIMEOUT_MS)?;
    let session =
        zenoh::open(cfg).wait().map_err(|e| anyhow::anyhow!("cannot open a session with {endpoint}: {e} (the vehicle refuses a peer without a user of its dictionary, or nothing listens there)"))?;
    let key = match &r.vehicle {
        Some(v) => proto::info_key(v),
        None => format!("{}/*/_link/info", proto::ROOT),
    };
    let replies = session.get(&key).timeout(INFO_TIMEOUT).wait().map_err(|e| anyhow::anyhow!("asking {key}: {e}"))?;
    let mut found: Vec<proto::LinkInfo> = Vec::new();
    while let Ok(reply) = replies.recv() {
        if let Ok(s) = reply.result() {
            let info: proto::LinkInfo = serde_json::from_slice(&s.payload().to_bytes()).with_context(|| format!("{key}: not a link description"))?;
            found.push(info);
        }
    }
    match found.len() {
        0 => bail!("no ground link answered {key} at {endpoint} within {} s", INFO_TIMEOUT.as_secs()),
        1 => Ok(Link { session, info: found.remove(0), endpoint }),
        _ => bail!("{} vehicles answer at {endpoint} ({}): name one with --vehicle", found.len(), found.iter().map(|i| i.vehicle.as_str()).collect::<Vec<_>>().join(", ")),
    }
}

/// `omav ctl --remote`: one command through the link. `seq` and `session` replace the
/// link's own numbering (to replay a command on purpose: the vehicle must refuse it).
pub fn ctl(command: &str, r: &RemoteArgs, timeout_s: f64, json: bool, seq: Option<u64>, session: Option<u64>) -> Result<bool> {
    let link = connect(r)?;
    let v = &link.info.vehicle;
    let req = proto::CommandRequest { session: session.unwrap_or(link.info.session), seq: seq.unwrap_or(link.info.next_seq), command: command.to_string() };
    let t0 = monotonic_ns();
    let replies = link.session.get(proto::ctl_key(v)).payload(serde_json::to_vec(&req)?).timeout(Duration::from_secs_f64(timeout_s)).wait().map_err(|e| anyhow::anyhow!("sending `{command}`: {e}"))?;
    let mut answer = None;
    while let Ok(reply) = replies.recv() {
        if let Ok(s) = reply.result() {
            answer = Some((serde_json::from_slice::<proto::CommandAnswer>(&s.payload().to_bytes()).context("the vehicle's answer")?, monotonic_ns()));
            break;
        }
    }
    let Some((a, t1)) = answer else {
        bail!("no answer from vehicle {v} within {timeout_s} s: this user may not command (the vehicle's access control lets only its operators), or the link is down");
    };
    let answer_ms = (t1 - t0) as f64 * 1e-6;
    if json {
        let j = serde_json::json!({
            "remote": link.endpoint, "vehicle": v, "command": command, "seq": a.seq, "accepted": a.accepted,
            "by": a.by, "phase": a.phase, "mode": a.mode, "task_s": a.task_s, "text": a.text, "answer_ms": answer_ms,
        });
        println!("{j}");
    } else {
        println!(
            "{} {command} (seq {}, {:.1} ms, by the {}): {} [phase {}, task {:.2} s, mode {}]",
            if a.accepted { "ok" } else { "REFUSED" },
            a.seq,
            answer_ms,
            a.by,
            a.text,
            a.phase,
            a.task_s,
            a.mode
        );
    }
    Ok(a.accepted)
}

/// `omav view --remote`: the link's topics and scene served to Foxglove on this machine,
/// with the schemas of the set's own channels.
pub fn view(r: &RemoteArgs, host: &str, port: u16, duration_s: Option<f64>) -> Result<()> {
    let link = connect(r)?;
    let mut channels: Vec<(String, std::sync::Arc<foxglove::RawChannel>)> = Vec::new();
    let make = |topic: &str, schema: &str, def: String| {
        foxglove::ChannelBuilder::new(topic)
            .message_encoding("cdr")
            .schema(foxglove::Schema::new(schema, "ros2msg", def.into_bytes()))
            .build_raw()
            .with_context(|| format!("cannot open the viewer's channel {topic}"))
    };
    for t in &link.info.topics {
        let Some((schema, def)) = schema_of(&t.name) else {
            eprintln!("omav view: the vehicle sends {}, which this build does not know: skipped", t.name);
            continue;
        };
        channels.push((t.key.clone(), make(&format!("/{}", t.name), &schema, def)?));
    }
    for t in &link.info.scene {
        channels.push((t.key.clone(), make(&t.name, &t.schema, omav_log::scene::schema_definition(&t.schema))?));
    }
    let sub = link.session.declare_subscriber(proto::all_keys(&link.info.vehicle)).with(zenoh::handlers::FifoChannel::new(SAMPLE_QUEUE)).wait().map_err(|e| anyhow::anyhow!("subscribing: {e}"))?;
    let server = foxglove::WebSocketServer::new().name(format!("omav {} (remote)", link.info.vehicle)).bind(host, port).start_blocking().with_context(|| format!("cannot serve on {host}:{port}"))?;
    println!("omav view: vehicle {} at {}, ws://{host}:{} ({} topics and {} scene channels)", link.info.vehicle, link.endpoint, server.port(), link.info.topics.len(), link.info.scene.len());
    let start = monotonic_ns();
    let stop = duration_s.map(|d| start + (d * 1e9) as u64);
    let mut sent = 0u64;
    while stop.is_none_or(|s| monotonic_ns() < s) {
        if let Ok(Some(s)) = sub.recv_timeout(Duration::from_millis(100)) {
            if let Some((_, c)) = channels.iter().find(|(k, _)| k == s.key_expr().as_str()) {
                c.log(&s.payload().to_bytes());
                sent += 1;
            }
        }
    }
    let _ = server.stop();
    println!("omav view: the time was up; {sent} messages relayed in {:.1} s", (monotonic_ns() - start) as f64 * 1e-9);
    Ok(())
}

/// p50, p99 and max of samples (ms).
fn spread(v: &mut [u64]) -> serde_json::Value {
    if v.is_empty() {
        return serde_json::Value::Null;
    }
    v.sort_unstable();
    let at = |q: f64| v[((v.len() - 1) as f64 * q).round() as usize] as f64 * 1e-6;
    serde_json::json!({ "p50": at(0.5), "p99": at(0.99), "max": at(1.0), "n": v.len() })
}

/// What arrived on one key.
struct KeyStats {
    name: String,
    key: String,
    rate_hz: f64,
    received: u64,
    link_ns: Vec<u64>,
    end_to_end_ns: Vec<u64>,
}

/// `omav latency --remote`: for `duration_s`, every sample the link sends and a probe of the
/// vehicle's clock every [`PING_PERIOD`]: the probes' round trip, the clock offset (from the
/// fastest probe), each topic's rate, the link's own latency (sent by the link to received
/// here) and the set's-to-ground one (published in the set to received here), and the
/// outages (no sample for [`OUTAGE_NS`]) with whether the link came back after them.
pub fn latency(r: &RemoteArgs, duration_s: f64, json: bool) -> Result<()> {
    let link = connect(r)?;
    let v = link.info.vehicle.clone();
    let mut stats: Vec<KeyStats> = link
        .info
        .topics
        .iter()
        .chain(&link.info.scene)
        .map(|t| KeyStats { name: t.name.clone(), key: t.key.clone(), rate_hz: t.rate_hz, received: 0, link_ns: Vec::new(), end_to_end_ns: Vec::new() })
        .collect();
    let sub = link.session.declare_subscriber(proto::all_keys(&v)).with(zenoh::handlers::FifoChannel::new(SAMPLE_QUEUE)).wait().map_err(|e| anyhow::anyhow!("subscribing: {e}"))?;
    let start = monotonic_ns();
    let end = start + (duration_s * 1e9) as u64;
    // Received samples, as (receipt, stamps), counted after the run so that the probes keep
    // their period; the offset is known only at the end.
    let mut arrivals: Vec<(usize, u64, Option<proto::Stamps>)> = Vec::with_capacity(MAX_SAMPLES);
    let (mut pings, mut answered) = (0u64, 0u64);
    let mut rtt_ns: Vec<u64> = Vec::new();
    let mut best: Option<(u64, i128)> = None;
    let mut last_any = start;
    let mut outages: Vec<(u64, u64)> = Vec::new();
    let mut next_ping = start;
    let drain = |arrivals: &mut Vec<(usize, u64, Option<proto::Stamps>)>, last_any: &mut u64, outages: &mut Vec<(u64, u64)>, stats: &[KeyStats]| {
        while let Ok(Some(s)) = sub.try_recv() {
            let now = monotonic_ns();
            if now.saturating_sub(*last_any) > OUTAGE_NS {
                outages.push((*last_any, now));
            }
            *last_any = now;
            if let Some(i) = stats.iter().position(|k| k.key == s.key_expr().as_str()) {
                if arrivals.len() < MAX_SAMPLES {
                    arrivals.push((i, now, s.attachment().and_then(|a| proto::Stamps::from_bytes(&a.to_bytes()))));
                }
            }
        }
    };
    while monotonic_ns() < end {
        drain(&mut arrivals, &mut last_any, &mut outages, &stats);
        let now = monotonic_ns();
        if now >= next_ping {
            next_ping = now + PING_PERIOD.as_nanos() as u64;
            pings += 1;
            let t0 = monotonic_ns();
            if let Ok(replies) = link.session.get(proto::ping_key(&v)).timeout(PING_TIMEOUT).wait() {
                if let Ok(reply) = replies.recv() {
                    if let Ok(s) = reply.result() {
                        let t1 = monotonic_ns();
                        if let Ok(b) = <[u8; 8]>::try_from(s.payload().to_bytes().as_ref()) {
                            answered += 1;
                            let vehicle_ns = u64::from_le_bytes(b);
                            let rtt = t1 - t0;
                            rtt_ns.push(rtt);
                            // NTP's rule: the vehicle's clock read half-way through the round trip.
                            let offset = vehicle_ns as i128 - (t0 as i128 + t1 as i128) / 2;
                            if best.is_none_or(|(r, _)| rtt < r) {
                                best = Some((rtt, offset));
                            }
                        }
                    }
                }
            }
        } else {
            std::thread::sleep(Duration::from_millis(1));
        }
    }
    drain(&mut arrivals, &mut last_any, &mut outages, &stats);
    let finished = monotonic_ns();
    if finished.saturating_sub(last_any) > OUTAGE_NS {
        outages.push((last_any, finished));
    }
    let offset = best.map(|b| b.1).unwrap_or(0);
    let to_ground = |vehicle_ns: u64| (vehicle_ns as i128 - offset) as u64;
    for (i, recv, st) in &arrivals {
        let k = &mut stats[*i];
        k.received += 1;
        if let Some(st) = st {
            k.link_ns.push(recv.saturating_sub(to_ground(st.sent_ns)));
            k.end_to_end_ns.push(recv.saturating_sub(to_ground(st.publish_ns)));
        }
    }
    let span_s = (finished - start) as f64 * 1e-9;
    let down_s: f64 = outages.iter().map(|(a, b)| (b - a) as f64 * 1e-9).sum();
    let topics: Vec<serde_json::Value> = stats
        .iter_mut()
        .map(|k| {
            serde_json::json!({
                "name": k.name, "key": k.key, "configured_hz": k.rate_hz, "received": k.received,
                "rate_hz": k.received as f64 / span_s, "rate_while_up_hz": k.received as f64 / (span_s - down_s).max(1e-3),
                "link_ms": spread(&mut k.link_ns), "set_to_ground_ms": spread(&mut k.end_to_end_ns),
            })
        })
        .collect();
    let came_back = outages.last().is_none_or(|(_, b)| *b < finished && finished.saturating_sub(last_any) <= OUTAGE_NS);
    let out = serde_json::json!({
        "remote": link.endpoint, "vehicle": v, "duration_s": span_s,
        "pings": { "sent": pings, "answered": answered, "rtt_ms": spread(&mut rtt_ns) },
        "clock_offset_ms": offset as f64 * 1e-6,
        "topics": topics,
        "outages": outages.iter().map(|(a, b)| serde_json::json!({ "at_s": (a - start) as f64 * 1e-9, "length_s": (b - a) as f64 * 1e-9 })).collect::<Vec<_>>(),
        "reconnected": came_back,
    });
    if json {
        println!("{out}");
    } else {
        println!("link to {v} at {} over {span_s:.1} s: {answered}/{pings} probes answered, round trip {}", link.endpoint, out["pings"]["rtt_ms"]);
        for t in out["topics"].as_array().into_iter().flatten() {
            println!(
                "  {:<40} {:>7.1} Hz (configured {:>5.1})  link {}  set-to-ground {}",
                t["name"].as_str().unwrap_or(""),
                t["rate_hz"].as_f64().unwrap_or(0.0),
                t["configured_hz"].as_f64().unwrap_or(0.0),
                t["link_ms"],
                t["set_to_ground_ms"]
            );
        }
        println!("  outages: {} (came back after the last: {came_back})", outages.len());
    }
    Ok(())
}

/// `omav link-user`: a new user with a random password (24 characters from the kernel's
/// random numbers) in `dictionary`, and its credentials file.
pub fn link_user(dictionary: &std::path::Path, user: &str, credentials: &std::path::Path) -> Result<()> {
    use std::io::{Read, Write};
    use std::os::unix::fs::OpenOptionsExt;
    anyhow::ensure!(config::is_name(user), "user `{user}`: 1-32 of a-z 0-9 - _");
    let existing = match std::fs::read_to_string(dictionary) {
        Ok(t) => t,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => String::new(),
        Err(e) => return Err(e).with_context(|| format!("{}", dictionary.display())),
    };
    anyhow::ensure!(!existing.lines().any(|l| l.split_once(':').is_some_and(|(u, _)| u == user)), "{}: user `{user}` is there already", dictionary.display());
    const ALPHABET: &[u8] = b"ABCDEFGHJKLMNPQRSTUVWXYZabcdefghijkmnopqrstuvwxyz23456789";
    let mut raw = [0u8; 24];
    std::fs::File::open("/dev/urandom")?.read_exact(&mut raw)?;
    let password: String = raw.iter().map(|b| ALPHABET[*b as usize % ALPHABET.len()] as char).collect();
    let mut c =
        std::fs::OpenOptions::new().write(true).create_new(true).mode(0o600).open(credentials).with_context(|| format!("{}: the credentials file (never overwritten)", credentials.display()))?;
    writeln!(c, "{user}:{password}")?;
    let mut d = std::fs::OpenOptions::new().append(true).create(true).mode(0o600).open(dictionary).with_context(|| format!("{}", dictionary.display()))?;
    writeln!(d, "{user}:{password}")?;
    // A dictionary made by someone else with a wider mode is refused at the link's start; say so now.
    config::read_credentials(credentials)?;
    println!("{}: user {user} added; its credentials in {} (mode 0600)", dictionary.display(), credentials.display());
    Ok(())
}
