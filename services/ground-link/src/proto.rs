//! What crosses the ground link besides the topics' CDR: the key expressions, the operator
//! command's request and answer (JSON), the link's description (JSON), and the vehicle's gate
//! that refuses a duplicate or stale command. Pure: the shell and the ground tools share it,
//! and the tests feed it bytes.
//!
//! Keys, for vehicle `V`: a topic `T` on `omav/V/T` (CDR of its `omav_msgs` type; each sample's
//! attachment is [`Stamps`]), a scene channel `/C` on `omav/V/_scene/C` (its ROS 2 type's CDR),
//! the link's description on `omav/V/_link/info`, the clock probe on `omav/V/_link/ping`, and
//! the commands on `omav/V/_link/ctl`. No topic name starts with `_`.

use serde::{Deserialize, Serialize};

/// The first segment of every key.
pub const ROOT: &str = "omav";
/// The longest request or answer taken (bytes): a command is a few dozen.
pub const MAX_REQUEST_BYTES: usize = 1024;

pub fn topic_key(vehicle: &str, topic: &str) -> String {
    format!("{ROOT}/{vehicle}/{topic}")
}
/// A scene channel's key (its topic without the leading `/`).
pub fn scene_key(vehicle: &str, channel: &str) -> String {
    format!("{ROOT}/{vehicle}/_scene/{}", channel.trim_start_matches('/'))
}
pub fn info_key(vehicle: &str) -> String {
    format!("{ROOT}/{vehicle}/_link/info")
}
pub fn ping_key(vehicle: &str) -> String {
    format!("{ROOT}/{vehicle}/_link/ping")
}
pub fn ctl_key(vehicle: &str) -> String {
    format!("{ROOT}/{vehicle}/_link/ctl")
}
/// Everything the vehicle sends, for one subscription.
pub fn all_keys(vehicle: &str) -> String {
    format!("{ROOT}/{vehicle}/**")
}

/// The two times a sample carries in its attachment (16 bytes, little-endian): the set's
/// publish time of the message, and the link's send time (both the vehicle's CLOCK_MONOTONIC,
/// ns). With the ping's clock offset, the ground tells the link's own latency from the
/// set's-to-ground one.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Stamps {
    pub publish_ns: u64,
    pub sent_ns: u64,
}

impl Stamps {
    pub fn to_bytes(self) -> [u8; 16] {
        let mut b = [0u8; 16];
        b[..8].copy_from_slice(&self.publish_ns.to_le_bytes());
        b[8..].copy_from_slice(&self.sent_ns.to_le_bytes());
        b
    }
    pub fn from_bytes(b: &[u8]) -> Option<Stamps> {
        let b: &[u8; 16] = b.try_into().ok()?;
        Some(Stamps { publish_ns: u64::from_le_bytes(b[..8].try_into().ok()?), sent_ns: u64::from_le_bytes(b[8..].try_into().ok()?) })
    }
}

/// An operator command from the ground: the link session it was numbered in (from
/// [`LinkInfo::session`]) and its number in it.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CommandRequest {
    pub session: u64,
    pub seq: u64,
    pub command: String,
}

/// The vehicle's answer to a command: by the link (refused before the supervisor saw it) or
/// by the supervisor (accepted or refused, as `omav ctl` prints it).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CommandAnswer {
    pub seq: u64,
    pub accepted: bool,
    /// "link" or "supervisor".
    pub by: String,
    pub phase: String,
    pub mode: String,
    pub task_s: f64,
    pub text: String,
}

/// A topic or scene channel the link sends.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct InfoTopic {
    /// Its name in the set (`estimate/state`) or its channel (`/tf`).
    pub name: String,
    pub key: String,
    /// Its ROS 2 type (`omav_msgs/msg/EstimateState`).
    pub schema: String,
    pub rate_hz: f64,
}

/// The link's description (`omav/V/_link/info`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct LinkInfo {
    pub vehicle: String,
    /// This link process's session: a random number drawn at its start. A command numbered
    /// in another session is stale.
    pub session: u64,
    /// The number the next command must carry at least.
    pub next_seq: u64,
    /// The vehicle's CLOCK_MONOTONIC when it answered (ns).
    pub clock_ns: u64,
    /// The topics, each at its rate.
    pub topics: Vec<InfoTopic>,
    /// The scene's channels (empty when the link sends none).
    pub scene: Vec<InfoTopic>,
}

/// Why the link refused a command before the supervisor saw it.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum Refusal {
    /// Not a [`CommandRequest`] (or too long).
    #[error("malformed command: {0}")]
    Malformed(String),
    /// Numbered in another link session (an earlier link process's, replayed or late).
    #[error("stale: numbered in link session {got}, this link's is {mine} (ask _link/info)")]
    OtherSession { got: u64, mine: u64 },
    /// A number at or below the last one taken: a duplicate or a late command.
    #[error("duplicate or stale: seq {seq}, the last taken was {last}")]
    Stale { seq: u64, last: u64 },
    /// A command the supervisor has not.
    #[error("unknown command `{0}`")]
    Unknown(String),
}

/// What the gate counted (the service's counters).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct GateCounts {
    pub taken: u64,
    pub malformed: u64,
    pub other_session: u64,
    pub stale: u64,
    pub unknown: u64,
}

/// The vehicle's gate on commands: one session, numbers that only grow.
#[derive(Debug, Clone)]
pub struct Gate {
    session: u64,
    last_seq: u64,
    pub counts: GateCounts,
}

impl Gate {
    pub fn new(session: u64) -> Self {
        Self { session, last_seq: 0, counts: GateCounts::default() }
    }
    pub fn session(&self) -> u64 {
        self.session
    }
    pub fn next_seq(&self) -> u64 {
        self.last_seq + 1
    }
    /// Judges a request's bytes: the command's number and code to forward, or why not. A
    /// number once taken is used up, whatever the supervisor then answers.
    pub fn judge(&mut self, bytes: &[u8]) -> Result<(u64, u8), Refusal> {
        let r = self.parse(bytes);
        match &r {
            Ok(_) => self.counts.taken += 1,
            Err(Refusal::Malformed(_)) => self.counts.malformed += 1,
            Err(Refusal::OtherSession { .. }) => self.counts.other_session += 1,
            Err(Refusal::Stale { .. }) => self.counts.stale += 1,
            Err(Refusal::Unknown(_)) => self.counts.unknown += 1,
        }
        r
    }
    fn parse(&mut self, bytes: &[u8]) -> Result<(u64, u8), Refusal> {
        if bytes.len() > MAX_REQUEST_BYTES {
            return Err(Refusal::Malformed(format!("{} bytes (at most {MAX_REQUEST_BYTES})", bytes.len())));
        }
        let req: CommandRequest = serde_json::from_slice(bytes).map_err(|e| Refusal::Malformed(e.to_string()))?;
        if req.session != self.session {
            return Err(Refusal::OtherSession { got: req.session, mine: self.session });
        }
        if req.seq <= self.last_seq {
            return Err(Refusal::Stale { seq: req.seq, last: self.last_seq });
        }
        let cmd = omav_messages::operator::command_of(&req.command).ok_or_else(|| Refusal::Unknown(req.command.clone()))?;
        self.last_seq = req.seq;
        Ok((req.seq, cmd))
    }
}

/// The seq of a request, if its bytes have one (for the answer to a refused one).
pub fn seq_of(bytes: &[u8]) -> u64 {
    serde_json::from_slice::<serde_json::Value>(bytes).ok().and_then(|v| v["seq"].as_u64()).unwrap_or(0)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn req(session: u64, seq: u64, command: &str) -> Vec<u8> {
        serde_json::to_vec(&CommandRequest { session, seq, command: command.into() }).unwrap()
    }

    #[test]
    fn the_gate_takes_growing_numbers_of_its_own_session_only() {
        let mut g = Gate::new(77);
        assert_eq!(g.judge(&req(77, 1, "status")), Ok((1, omav_messages::operator::CMD_STATUS)));
        assert_eq!(g.judge(&req(77, 1, "abort")), Err(Refusal::Stale { seq: 1, last: 1 }), "a duplicate");
        assert_eq!(g.judge(&req(76, 2, "abort")), Err(Refusal::OtherSession { got: 76, mine: 77 }), "an earlier link's");
        assert_eq!(g.judge(&req(77, 5, "abort")), Ok((5, omav_messages::operator::CMD_ABORT)), "numbers may skip");
        assert_eq!(g.judge(&req(77, 3, "land")), Err(Refusal::Stale { seq: 3, last: 5 }), "a late one");
        assert_eq!(g.judge(&req(77, 6, "selfdestruct")), Err(Refusal::Unknown("selfdestruct".into())));
        assert_eq!(g.next_seq(), 6, "an unknown command does not use its number up");
        assert!(matches!(g.judge(b"{\"session\":77,\"seq\":9}"), Err(Refusal::Malformed(_))));
        assert!(matches!(g.judge(b"\xff\xfe"), Err(Refusal::Malformed(_))));
        assert!(matches!(g.judge(&[b' '; MAX_REQUEST_BYTES + 1]), Err(Refusal::Malformed(_))));
        assert!(matches!(g.judge(b"{\"session\":77,\"seq\":9,\"command\":\"arm\",\"as\":\"root\"}"), Err(Refusal::Malformed(_))), "unknown fields");
        assert_eq!(g.counts, GateCounts { taken: 2, malformed: 4, other_session: 1, stale: 2, unknown: 1 });
        assert_eq!(seq_of(&req(77, 42, "x")), 42);
    }

    #[test]
    fn stamps_round_trip_and_keys_are_laid_out() {
        let s = Stamps { publish_ns: 1, sent_ns: u64::MAX };
        assert_eq!(Stamps::from_bytes(&s.to_bytes()), Some(s));
        assert_eq!(Stamps::from_bytes(&[0; 15]), None);
        assert_eq!(topic_key("v1", "estimate/state"), "omav/v1/estimate/state");
        assert_eq!(scene_key("v1", "/tf"), "omav/v1/_scene/tf");
        assert!(omav_messages::topics::all().iter().all(|t| !t.name.starts_with('_')), "no topic meets the link's own keys");
    }
}
