//! `ground-link`: the set's topics to a ground station over Zenoh, and the operator's
//! commands back. It attaches to the set's topics as `omav view` does (it polls: no publisher
//! of the flight chain wakes it), sends the topics its configuration names at their rates in
//! CDR on `omav/<vehicle>/<topic>` (and the scene's standard ROS 2 channels), and answers
//! commands on `omav/<vehicle>/_link/ctl` through the supervisor's operator service, the
//! path `omav ctl` takes. Not critical: the flight chain never waits for it, a lost network
//! costs it nothing but its samples (Zenoh drops what it cannot send), and its death is a
//! DEGRADED set.
//!
//! Who may connect is Zenoh's: user/password authentication from the configuration's
//! dictionary (a peer without a user of it is refused at the handshake), and Zenoh's access
//! control (default deny) lets every user watch and only the configured operators command.
//! A command carries the link session's number and a sequence number that only grows
//! ([`proto::Gate`]): a duplicate, a late or a replayed one is refused and answered.

pub mod config;
pub mod proto;

use omav_experiment::Resolved;
use omav_kit::{drain, due_next, open, qos_of, Service, ServiceArgs, ServiceError};
use omav_log::scene::{self, Scene};
use omav_messages::topics::Topic;
use omav_messages::{for_each_topic, operator, Message, OperatorReply, OperatorRequest};
use omav_runtime::{monotonic_ns, run_loop, LoopEnd, RuntimeError, TypedSubscriber};
use serde::{Deserialize, Serialize};
use std::time::Duration;
use zenoh::Wait;

/// How often the link drains its subscribers and answers queries: a command waits at most
/// this long for the loop (every subscriber buffer holds 256 ms at 1 kHz).
pub const POLL: Duration = Duration::from_millis(5);
/// How long the link waits for the supervisor's answer to a command.
pub const SUPERVISOR_ANSWER: Duration = Duration::from_millis(1000);
/// How often the answer is looked for.
const ANSWER_POLL: Duration = Duration::from_micros(200);
/// Queries held for the loop (a burst beyond this waits in Zenoh's own queue).
pub const QUERY_QUEUE: usize = 16;
/// The scene's static transforms and markers again every so often (a ground that connects
/// later gets them within this).
pub const STATICS_EVERY_NS: u64 = 1_000_000_000;

/// A link silent this long is closed by either end (Zenoh's lease; its keep-alives go four
/// times a lease), and the ground's client then opens a new session as soon as the vehicle
/// answers again: a cable pulled for longer than this is a reconnection, a shorter one only
/// a gap.
pub const LINK_LEASE_MS: u64 = 2000;

/// The topics the scene derives from (omav_log::scene::Scene::derive): subscribed to when the
/// link sends the scene, whether or not they are sent themselves.
pub const SCENE_INPUTS: [&str; 8] = ["estimate/state", "sim/truth", "reference/setpoint", "arm/joint_state", "sensors/ft", "sensors/imu", "actuators/command", "sensors/workpieces"];

/// The service's end-of-run counters (`ground-link.json`).
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct LinkCounters {
    /// Samples handed to Zenoh (topics and scene).
    pub sent: u64,
    /// Samples Zenoh refused to take (a put error; a congested link drops inside Zenoh).
    pub send_errors: u64,
    /// The commands' gate.
    pub commands: proto::GateCounts,
    /// Commands the supervisor answered, and those it did not answer in time.
    pub answered: u64,
    pub unanswered: u64,
    pub info_queries: u64,
}

/// Why the link could not run (the service's core error).
#[derive(Debug, thiserror::Error)]
pub enum LinkError {
    #[error("the ground-link service needs --link-config (the manifest's run.ground_link)")]
    NoConfig,
    #[error(transparent)]
    Config(#[from] config::LinkConfigError),
    /// Zenoh refused a configuration, a session or a declaration.
    #[error("zenoh: {what}: {why}")]
    Zenoh { what: String, why: String },
}

fn zerr(what: impl Into<String>) -> impl FnOnce(zenoh::Error) -> LinkError {
    let what = what.into();
    move |e| LinkError::Zenoh { what, why: e.to_string() }
}

/// A topic's ROS 2 type name and full `ros2msg` definition.
pub fn schema_of(topic: &str) -> Option<(String, String)> {
    let mut out = None;
    macro_rules! look {
        ($c:expr, $ty:ty) => {
            if out.is_none() && $c.name == topic {
                out = Some((<$ty as omav_messages::RosType>::ros_full_name(), <$ty as omav_messages::RosType>::ros2msg_schema()));
            }
        };
    }
    for_each_topic!(look);
    out
}

/// The vehicle's Zenoh configuration: a peer that listens on the configured endpoints,
/// scouts for nobody (no multicast, no gossip: the ground connects to a known address),
/// authenticates every peer against the dictionary, and whose access control lets every
/// user subscribe to the vehicle's keys and ask for the link's description and clock, and
/// only the operators send commands.
pub fn vehicle_zenoh_config(c: &config::LinkConfig) -> Result<zenoh::Config, LinkError> {
    let v = &c.vehicle;
    let observers: Vec<&String> = c.users.iter().collect();
    let mut policies = vec![serde_json::json!({ "rules": ["watch_in", "watch_out", "ask_in", "ask_out"], "subjects": ["users"] })];
    if !c.operators.is_empty() {
        policies.push(serde_json::json!({ "rules": ["command_in", "command_out"], "subjects": ["operators"] }));
    }
    let mut subjects = vec![serde_json::json!({ "id": "users", "usernames": observers })];
    if !c.operators.is_empty() {
        subjects.push(serde_json::json!({ "id": "operators", "usernames": c.operators }));
    }
    let j = serde_json::json!({
        "mode": "peer",
        "listen": { "endpoints": c.listen },
        "connect": { "endpoints": [] },
        "scouting": { "multicast": { "enabled": false }, "gossip": { "enabled": false } },
        "transport": { "auth": { "usrpwd": { "dictionary_file": c.users_file } }, "link": { "tx": { "lease": LINK_LEASE_MS, "keep_alive": 4 } } },
        "access_control": {
            "enabled": true,
            "default_permission": "deny",
            // Each rule in one direction only: a ground peer may subscribe and ask, never
            // declare a queryable or put on the vehicle's keys (a watcher's queryable on the
            // command key would answer an operator's command in the vehicle's place).
            "rules": [
                { "id": "watch_in", "permission": "allow", "flows": ["ingress"],
                  "messages": ["declare_subscriber"],
                  "key_exprs": [format!("{}/{v}/**", proto::ROOT)] },
                { "id": "watch_out", "permission": "allow", "flows": ["egress"],
                  "messages": ["put", "declare_queryable"],
                  "key_exprs": [format!("{}/{v}/**", proto::ROOT)] },
                { "id": "ask_in", "permission": "allow", "flows": ["ingress"],
                  "messages": ["query"],
                  // (The wildcard: a ground that asks whoever is there, naming no vehicle.)
                  "key_exprs": [proto::info_key(v), proto::ping_key(v), format!("{}/*/_link/info", proto::ROOT)] },
                { "id": "ask_out", "permission": "allow", "flows": ["egress"],
                  "messages": ["reply"],
                  "key_exprs": [proto::info_key(v), proto::ping_key(v)] },
                { "id": "command_in", "permission": "allow", "flows": ["ingress"],
                  "messages": ["query"],
                  "key_exprs": [proto::ctl_key(v)] },
                { "id": "command_out", "permission": "allow", "flows": ["egress"],
                  "messages": ["reply"],
                  "key_exprs": [proto::ctl_key(v)] },
            ],
            "subjects": subjects,
            "policies": policies,
        },
    });
    zenoh::Config::from_json5(&j.to_string()).map_err(zerr(format!("the link configuration of {}", c.file.display())))
}

/// A ground tool's Zenoh configuration: a client of the vehicle at `endpoint`, with the
/// user and password it authenticates with (none: a plain client, which a vehicle with a
/// dictionary refuses); it scouts for nobody, and while the link is down it keeps trying (a
/// client re-opens its session on its own).
pub fn ground_zenoh_config(endpoint: &str, credentials: Option<(&str, &str)>, connect_timeout_ms: u64) -> Result<zenoh::Config, LinkError> {
    let auth = match credentials {
        Some((user, password)) => serde_json::json!({ "usrpwd": { "user": user, "password": password } }),
        None => serde_json::json!({}),
    };
    let j = serde_json::json!({
        "mode": "client",
        "connect": {
            "endpoints": [endpoint],
            "timeout_ms": connect_timeout_ms,
            "exit_on_failure": true,
            "retry": { "period_init_ms": 200, "period_max_ms": 1000, "period_increase_factor": 2 },
        },
        "scouting": { "multicast": { "enabled": false }, "gossip": { "enabled": false } },
        "transport": { "auth": auth, "link": { "tx": { "lease": LINK_LEASE_MS, "keep_alive": 4 } } },
    });
    zenoh::Config::from_json5(&j.to_string()).map_err(zerr(format!("a client of {endpoint}")))
}

/// A random session number (the kernel's).
fn session_number() -> std::io::Result<u64> {
    use std::io::Read;
    let mut b = [0u8; 8];
    std::fs::File::open("/dev/urandom")?.read_exact(&mut b)?;
    // Never 0: a request with no session field is not a session's.
    Ok(u64::from_le_bytes(b).max(1))
}

/// One topic to the ground: its subscriber, its publisher (when the configuration sends it)
/// and its rate.
struct Feed<M: Message> {
    sub: TypedSubscriber<M>,
    out: Option<(zenoh::pubsub::Publisher<'static>, u64)>,
    /// When the next sample may go ([`due_next`]).
    due_ns: u64,
    buf: Vec<u8>,
}

/// The scene's deriver and its publishers.
struct SceneOut {
    scene: Scene,
    publishers: Vec<zenoh::pubsub::Publisher<'static>>,
}

/// What the loop does with every topic, whatever its type.
trait Forward {
    fn forward(&mut self, now_ns: u64, scene: &mut Option<SceneOut>, c: &mut LinkCounters) -> Result<(), RuntimeError>;
}

fn put(p: &zenoh::pubsub::Publisher<'static>, bytes: &[u8], s: proto::Stamps, c: &mut LinkCounters) {
    match p.put(bytes).attachment(s.to_bytes()).wait() {
        Ok(()) => c.sent += 1,
        Err(_) => c.send_errors += 1,
    }
}

impl<M: Message> Forward for Feed<M> {
    fn forward(&mut self, now_ns: u64, scene: &mut Option<SceneOut>, c: &mut LinkCounters) -> Result<(), RuntimeError> {
        let (out, due, buf) = (&self.out, &mut self.due_ns, &mut self.buf);
        drain(&mut self.sub, |m| {
            let publish_ns = m.header().publish_ns;
            if let Some((p, period)) = out {
                if now_ns >= *due {
                    *due = due_next(*due, now_ns, *period);
                    m.encode_cdr(buf);
                    put(p, buf, proto::Stamps { publish_ns, sent_ns: monotonic_ns() }, c);
                }
            }
            if let Some(s) = scene.as_mut() {
                for k in 0..s.scene.derive(&m, publish_ns) {
                    let (d, bytes) = s.scene.derived(k);
                    put(&s.publishers[d.channel as usize], bytes, proto::Stamps { publish_ns, sent_ns: monotonic_ns() }, c);
                }
            }
        })
    }
}

/// The link's description for the ground.
fn info(cfg: &config::LinkConfig, gate: &proto::Gate) -> proto::LinkInfo {
    let topics = cfg
        .topics
        .iter()
        .map(|t| proto::InfoTopic { name: t.name.clone(), key: proto::topic_key(&cfg.vehicle, &t.name), schema: schema_of(&t.name).map(|s| s.0).unwrap_or_default(), rate_hz: t.rate_hz })
        .collect();
    let scene = match cfg.scene_hz > 0.0 {
        true => scene::CHANNELS.iter().map(|(c, s)| proto::InfoTopic { name: c.to_string(), key: proto::scene_key(&cfg.vehicle, c), schema: s.to_string(), rate_hz: cfg.scene_hz }).collect(),
        false => Vec::new(),
    };
    proto::LinkInfo { vehicle: cfg.vehicle.clone(), session: gate.session(), next_seq: gate.next_seq(), clock_ns: monotonic_ns(), topics, scene }
}

type OperatorClient = omav_runtime::RpcClient<OperatorRequest, OperatorReply>;

/// A command through the gate and the supervisor: the answer to send back.
fn command(bytes: &[u8], gate: &mut proto::Gate, client: &OperatorClient, c: &mut LinkCounters) -> proto::CommandAnswer {
    let refused = |seq: u64, text: String| proto::CommandAnswer { seq, accepted: false, by: "link".into(), phase: String::new(), mode: String::new(), task_s: 0.0, text };
    let (seq, cmd) = match gate.judge(bytes) {
        Ok(x) => x,
        Err(r) => return refused(proto::seq_of(bytes), r.to_string()),
    };
    let pending = match client.send_copy(OperatorRequest { command: cmd }) {
        Ok(p) => p,
        Err(e) => return refused(seq, format!("cannot reach the supervisor: {e}")),
    };
    let deadline = monotonic_ns() + SUPERVISOR_ANSWER.as_nanos() as u64;
    loop {
        match pending.receive() {
            Ok(Some(r)) => {
                c.answered += 1;
                let r = *r.payload();
                return proto::CommandAnswer {
                    seq,
                    accepted: r.accepted == 1,
                    by: "supervisor".into(),
                    phase: operator::phase_name(r.phase).into(),
                    mode: omav_messages::mode::name(r.mode).into(),
                    task_s: r.task_s,
                    text: r.text().to_string(),
                };
            }
            Ok(None) if monotonic_ns() < deadline => std::thread::sleep(ANSWER_POLL),
            Ok(None) => {
                c.unanswered += 1;
                return refused(seq, format!("the supervisor did not answer within {} ms (is the set operated?)", SUPERVISOR_ANSWER.as_millis()));
            }
            Err(e) => return refused(seq, format!("the supervisor's answer was lost: {e}")),
        }
    }
}

/// Replies to a query with bytes; a ground that went away meanwhile is not an error.
fn reply(q: &zenoh::query::Query, bytes: Vec<u8>) {
    if let Err(e) = q.reply(q.key_expr().clone(), bytes).wait() {
        tracing::debug!(error = %e, "a reply was not sent");
    }
}

/// `ground-link`: the configured topics to the ground, the commands back.
pub fn run(res: &Resolved, args: &ServiceArgs) -> Result<LoopEnd, ServiceError> {
    let me = Service::GroundLink.name();
    let core = |e: LinkError| ServiceError::core(Service::GroundLink, e);
    let path = args.link_config.as_ref().ok_or(LinkError::NoConfig).map_err(core)?;
    let names: Vec<&str> = omav_messages::topics::all().iter().map(|t| t.name).collect();
    let cfg = config::load(path, &names).map_err(|e| core(e.into()))?;
    let (p, wake) = open(args, me)?;
    let session = zenoh::open(vehicle_zenoh_config(&cfg).map_err(core)?).wait().map_err(|e| core(zerr(format!("cannot open the link on {:?}", cfg.listen))(e)))?;
    let mut gate = proto::Gate::new(session_number()?);
    let mut feeds: Vec<Box<dyn Forward>> = Vec::new();
    macro_rules! feed {
        ($c:expr, $ty:ty) => {
            feed::<$ty>(&mut feeds, &p, &$c, &cfg, &session).map_err(|e| match e {
                FeedError::Runtime(e) => ServiceError::from(e),
                FeedError::Link(e) => core(e),
            })?;
        };
    }
    for_each_topic!(feed);
    let mut scene = match cfg.scene_hz > 0.0 {
        true => {
            let mut publishers = Vec::with_capacity(scene::N_CHANNELS);
            for (c, _) in scene::CHANNELS {
                publishers.push(session.declare_publisher(proto::scene_key(&cfg.vehicle, c)).wait().map_err(|e| core(zerr(format!("publisher {c}"))(e)))?);
            }
            Some(SceneOut { scene: Scene::with_rate(omav_experiment::scene_setup(res), cfg.scene_hz), publishers })
        }
        false => None,
    };
    let qerr = |k: String| move |e: zenoh::Error| core(zerr(format!("queryable {k}"))(e));
    let ctl_q = session.declare_queryable(proto::ctl_key(&cfg.vehicle)).with(zenoh::handlers::FifoChannel::new(QUERY_QUEUE)).wait().map_err(qerr(proto::ctl_key(&cfg.vehicle)))?;
    let info_q = session.declare_queryable(proto::info_key(&cfg.vehicle)).with(zenoh::handlers::FifoChannel::new(QUERY_QUEUE)).wait().map_err(qerr(proto::info_key(&cfg.vehicle)))?;
    // The clock probe answers from Zenoh's own thread: the ground's round trip is the link's,
    // not this loop's poll.
    let _ping = session.declare_queryable(proto::ping_key(&cfg.vehicle)).callback(|q| reply(&q, monotonic_ns().to_le_bytes().to_vec())).wait().map_err(qerr(proto::ping_key(&cfg.vehicle)))?;
    let client: OperatorClient = p.rpc_client::<OperatorRequest, OperatorReply>(operator::SERVICE, &omav_supervisor::watch::OPERATOR_RPC_QOS)?;
    tracing::info!(vehicle = %cfg.vehicle, listen = ?cfg.listen, topics = cfg.topics.len(), scene_hz = cfg.scene_hz, operators = ?cfg.operators, "ground link up");
    let mut counters = LinkCounters::default();
    let mut statics_at = monotonic_ns();
    let end = run_loop(&wake, POLL, || {
        let now = monotonic_ns();
        // Commands first: they are what an operator waits for.
        while let Ok(Some(q)) = ctl_q.try_recv() {
            let bytes = q.payload().map(|b| b.to_bytes().into_owned()).unwrap_or_default();
            let a = command(&bytes, &mut gate, &client, &mut counters);
            tracing::info!(seq = a.seq, accepted = a.accepted, by = %a.by, text = %a.text, "ground command");
            reply(&q, serde_json::to_vec(&a).expect("an answer is plain data"));
        }
        while let Ok(Some(q)) = info_q.try_recv() {
            counters.info_queries += 1;
            reply(&q, serde_json::to_vec(&info(&cfg, &gate)).expect("the description is plain data"));
        }
        for f in feeds.iter_mut() {
            f.forward(now, &mut scene, &mut counters)?;
        }
        if now.saturating_sub(statics_at) > STATICS_EVERY_NS {
            statics_at = now;
            if let Some(s) = scene.as_mut() {
                s.scene.repeat_statics();
            }
        }
        Ok(true)
    })?;
    counters.commands = gate.counts;
    omav_kit::counters::write(args, Service::GroundLink, &counters).map_err(|e| ServiceError::core(Service::GroundLink, e))?;
    if let Err(e) = session.close().wait() {
        tracing::warn!(error = %e, "the link's session did not close cleanly");
    }
    Ok(end)
}

enum FeedError {
    Runtime(RuntimeError),
    Link(LinkError),
}

/// Subscribes to topic `t` when the configuration sends it or the scene derives from it, and
/// declares its publisher when it is sent.
fn feed<M: Message>(feeds: &mut Vec<Box<dyn Forward>>, p: &omav_runtime::Ports, t: &Topic<M>, cfg: &config::LinkConfig, session: &zenoh::Session) -> Result<(), FeedError> {
    let sent = cfg.topics.iter().find(|x| x.name == t.name);
    if sent.is_none() && !(cfg.scene_hz > 0.0 && SCENE_INPUTS.contains(&t.name)) {
        return Ok(());
    }
    let sub = p.subscriber(t, qos_of(t.name)).map_err(FeedError::Runtime)?;
    let out = match sent {
        Some(x) => Some((session.declare_publisher(proto::topic_key(&cfg.vehicle, t.name)).wait().map_err(|e| FeedError::Link(zerr(format!("publisher {}", t.name))(e)))?, x.period_ns)),
        None => None,
    };
    feeds.push(Box::new(Feed { sub, out, due_ns: 0, buf: Vec::with_capacity(4096) }));
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_topic_has_its_schema_and_the_vehicle_config_is_zenohs() {
        for t in omav_messages::topics::all() {
            let (name, def) = schema_of(t.name).unwrap();
            assert!(name.starts_with("omav_msgs/msg/") && !def.is_empty(), "{}", t.name);
        }
        assert!(schema_of("no/such").is_none());
        let c = config::LinkConfig {
            file: "link.toml".into(),
            vehicle: "v1".into(),
            listen: vec!["tcp/127.0.0.1:7447".into()],
            users_file: "/nonexistent/users".into(),
            users: vec!["op".into(), "watch".into()],
            operators: vec!["op".into()],
            scene_hz: 10.0,
            topics: Vec::new(),
        };
        // Zenoh's own parser takes it (access control, usrpwd, no scouting).
        let z = vehicle_zenoh_config(&c).unwrap();
        let acl = z.get_json("access_control").unwrap();
        assert!(acl.contains("\"default_permission\":\"deny\"") && acl.contains("omav/v1/_link/ctl"), "{acl}");
        // No ground peer may declare a queryable or put on the vehicle's keys: only the vehicle
        // answers and sends.
        let acl: serde_json::Value = serde_json::from_str(&acl).unwrap();
        for r in acl["rules"].as_array().unwrap() {
            let ingress = r["flows"].as_array().unwrap().iter().any(|f| f == "ingress");
            let msgs = r["messages"].as_array().unwrap();
            assert!(!(ingress && msgs.iter().any(|m| m == "declare_queryable" || m == "put" || m == "reply")), "{r}");
        }
        // Only the operators' policy holds the command rules.
        let pol = acl["policies"].as_array().unwrap();
        assert!(pol.iter().all(|p| p["rules"].as_array().unwrap().iter().any(|r| r.as_str().unwrap().starts_with("command")) == (p["subjects"][0] == "operators")), "{pol:?}");
        assert!(ground_zenoh_config("tcp/127.0.0.1:7447", Some(("op", "pw")), 1000).is_ok() && ground_zenoh_config("tcp/127.0.0.1:7447", None, 1000).is_ok());
    }
}
