//! `omav view`: attaches to a running process set, as `omav latency` does, and serves its
//! topics live over the Foxglove WebSocket protocol (Foxglove's own SDK server, not a
//! hand-written one), with the same channels as the log: our `omav_msgs` ones and the scene's
//! standard ROS 2 ones (TF, poses, wrenches, IMU, markers; omav_log::scene), so Foxglove's
//! layout of deploy/foxglove shows a flight while it flies.
//!
//! Each topic goes out at most at the rate its manifest entry gives it (`view_hz`, else
//! [`DEFAULT_VIEW_HZ`]), the scene at most at [`SCENE_VIEW_HZ`]. The viewer is a process of its
//! own that polls its subscribers every [`POLL`]: no publisher of the flight chain notifies
//! it, so the chain's only added work is one more subscriber queue per topic.

use anyhow::{Context, Result};
use omav_kit::{drain, qos_of};
use omav_log::scene::{self, Scene};
use omav_messages::topics::Topic;
use omav_messages::{for_each_topic, Message};
use omav_runtime::{monotonic_ns, run_loop, LoopEnd, Ports, RuntimeError, TypedSubscriber};
use std::path::PathBuf;
use std::sync::Arc;

/// A topic's rate to a viewer where its manifest entry gives none (Hz).
pub const DEFAULT_VIEW_HZ: f64 = 50.0;
/// The scene's standard channels to a viewer (Hz); its moving markers keep the log's 10 Hz.
pub const SCENE_VIEW_HZ: f64 = 50.0;
/// How often the viewer drains its subscribers. Every topic's subscriber buffer (256 samples)
/// holds 256 ms at 1 kHz: far more than this.
pub const POLL: core::time::Duration = core::time::Duration::from_millis(10);
/// How often the viewer checks that the set it watches still runs, and sends the scene's
/// static transforms and markers again (a client that connects later gets them within this).
pub const SET_CHECK_NS: u64 = 1_000_000_000;

pub struct ViewOptions {
    pub namespace: Option<String>,
    pub host: String,
    pub port: u16,
    pub manifest: PathBuf,
    pub duration_s: Option<f64>,
}

/// One topic to the viewer: its subscriber, its Foxglove channel and its rate limit.
struct Feed<M: Message> {
    sub: TypedSubscriber<M>,
    channel: Arc<foxglove::RawChannel>,
    period_ns: u64,
    /// When the next sample may go (`omav_kit::due_next`: the topic's rate on average).
    due_ns: u64,
    buf: Vec<u8>,
}

/// What the loop does with every topic, whatever its type.
trait Forward {
    /// Drains the subscriber; sends what its rate allows, and what the scene derives.
    fn forward(&mut self, now_ns: u64, scene: &mut SceneOut) -> Result<u64, RuntimeError>;
}

/// The scene's deriver and its channels.
struct SceneOut {
    scene: Scene,
    channels: Vec<Arc<foxglove::RawChannel>>,
}

impl<M: Message> Forward for Feed<M> {
    fn forward(&mut self, now_ns: u64, out: &mut SceneOut) -> Result<u64, RuntimeError> {
        let mut sent = 0;
        let (channel, period, due, buf) = (&self.channel, self.period_ns, &mut self.due_ns, &mut self.buf);
        drain(&mut self.sub, |m| {
            if now_ns >= *due {
                *due = omav_kit::due_next(*due, now_ns, period);
                m.encode_cdr(buf);
                channel.log(buf);
                sent += 1;
            }
            // The scene has its own rate limits, by the message's publish time.
            for k in 0..out.scene.derive(&m, m.header().publish_ns) {
                let (d, bytes) = out.scene.derived(k);
                out.channels[d.channel as usize].log(bytes);
            }
        })?;
        Ok(sent)
    }
}

fn channel(topic: &str, schema_name: &str, definition: String) -> Result<Arc<foxglove::RawChannel>> {
    foxglove::ChannelBuilder::new(topic)
        .message_encoding("cdr")
        .schema(foxglove::Schema::new(schema_name, "ros2msg", definition.into_bytes()))
        .build_raw()
        .with_context(|| format!("cannot open the viewer's channel {topic}"))
}

/// The scenario a running set flies: the one its services were started with (relative to
/// their working directory).
fn scenario_of(ns: &str) -> Result<PathBuf> {
    let found = omav_supervisor::watch::find_services(Some(ns)).context("cannot read /proc")?;
    for f in &found {
        if let Some(w) = f.args.windows(2).find(|w| w[0] == "--scenario") {
            let p = PathBuf::from(&w[1]);
            if p.is_absolute() {
                return Ok(p);
            }
            let cwd = std::fs::read_link(format!("/proc/{}/cwd", f.pid)).with_context(|| format!("cannot read the working directory of {} (pid {})", f.service, f.pid))?;
            return Ok(cwd.join(p));
        }
    }
    anyhow::bail!("no service of set `{ns}` names its scenario")
}

pub fn view(o: &ViewOptions) -> Result<()> {
    let ns = crate::the_set(o.namespace.as_deref())?;
    let manifest = omav_kit::manifest::load(&o.manifest)?.manifest;
    let path = scenario_of(&ns)?;
    let res = omav_experiment::resolve(&path).with_context(|| format!("the scenario of set `{ns}`"))?;
    let p = Ports::new("omav-view", &ns)?;
    let wake = p.wake_listener("view")?;
    let mut feeds: Vec<Box<dyn Forward>> = Vec::new();
    macro_rules! feed {
        ($c:expr, $ty:ty) => {
            feed::<$ty>(&mut feeds, &p, &$c, &manifest)?;
        };
    }
    for_each_topic!(feed);
    let mut out = SceneOut { scene: Scene::with_rate(omav_experiment::scene_setup(&res), SCENE_VIEW_HZ), channels: Vec::with_capacity(scene::N_CHANNELS) };
    for (topic, schema) in scene::CHANNELS {
        out.channels.push(channel(topic, schema, scene::schema_definition(schema))?);
    }
    let server = foxglove::WebSocketServer::new().name(format!("omav {ns}")).bind(&o.host, o.port).start_blocking().with_context(|| format!("cannot serve on {}:{}", o.host, o.port))?;
    // One line a script can wait for: where to connect.
    println!("omav view: set {ns}, ws://{}:{} ({} topics and {} scene channels; Foxglove: open a connection, Foxglove WebSocket)", o.host, server.port(), feeds.len(), out.channels.len());
    let start = monotonic_ns();
    let stop = o.duration_s.map(|d| start + (d * 1e9) as u64);
    let mut checked = start;
    let mut sent = 0u64;
    let end = run_loop(&wake, POLL, || {
        let now = monotonic_ns();
        for f in feeds.iter_mut() {
            sent += f.forward(now, &mut out)?;
        }
        if now.saturating_sub(checked) > SET_CHECK_NS {
            checked = now;
            out.scene.repeat_statics();
            if omav_supervisor::watch::find_services(Some(&ns)).unwrap_or_default().is_empty() {
                return Ok(false);
            }
        }
        Ok(stop.is_none_or(|s| now < s))
    })?;
    let _ = server.stop();
    let why = match end {
        LoopEnd::Interrupt | LoopEnd::Terminate => "stopped",
        _ => "the set ended or the time was up",
    };
    // The reader of the first line may be gone (a script that only wanted the port).
    use std::io::Write;
    let _ = writeln!(std::io::stdout(), "omav view: {why}; {sent} messages of ours sent in {:.1} s", (monotonic_ns() - start) as f64 * 1e-9);
    Ok(())
}

/// Adds topic `t`'s feed at its manifest rate (the acks of the lockstep are not data).
fn feed<M: Message>(feeds: &mut Vec<Box<dyn Forward>>, p: &Ports, t: &Topic<M>, manifest: &omav_kit::manifest::Manifest) -> Result<()> {
    if t.name == omav_messages::topics::SIM_ACK.name {
        return Ok(());
    }
    let hz = manifest.topic.iter().find(|e| e.name == t.name).and_then(|e| e.view_hz).unwrap_or(DEFAULT_VIEW_HZ);
    let sub = p.subscriber(t, qos_of(t.name)).with_context(|| format!("cannot subscribe to {}", t.name))?;
    let channel = channel(&format!("/{}", t.name), &M::ros_full_name(), M::ros2msg_schema())?;
    feeds.push(Box::new(Feed { sub, channel, period_ns: (1e9 / hz) as u64, due_ns: 0, buf: Vec::with_capacity(4096) }));
    Ok(())
}
