//! The NatNet client's decisions, free of sockets: the handshake ([`Session`]: connect
//! (again each [`RETRY_NS`] until the server answers), then ask for the model description
//! (again each [`RETRY_NS`] until the vehicle's rigid body is found by name), then take
//! frames), who may speak ([`Session::sender`]: the server's command socket and the data
//! port it named, nothing else), and which poses may go on ([`PoseGate`]: none until the
//! stream has been continuous and consistent for [`ACQUIRE_FRAMES`], then none that jumps).

use std::net::SocketAddr;

/// How often an unanswered request is repeated (ns).
pub const RETRY_NS: u64 = 1_000_000_000;

/// What the client must send now.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Request {
    Connect,
    ModelDef,
}

/// Who a datagram came from, as the session sees it.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Sender {
    /// The server's command socket (its answers).
    Server,
    /// The server's data port, once its NAT_SERVERINFO named it (the frames).
    Data,
    /// Anyone else: counted and dropped, never decoded.
    Foreign,
}

#[derive(Debug, Clone)]
pub struct Session {
    /// The configured server's command socket.
    pub server: SocketAddr,
    pub connected: bool,
    /// Where the frames come from: the server's address and the data port it named.
    pub data: Option<SocketAddr>,
    /// The vehicle's rigid body's streaming id, once the model description named it.
    pub body: Option<i32>,
    /// The task's workpieces' rigid bodies' names, by the task's index.
    pub workpiece_names: Vec<String>,
    /// Their streaming ids, once the model description named them (None: not there, each
    /// model description asked again until all are).
    pub workpiece_ids: Vec<Option<i32>>,
    asked_at: Option<u64>,
}

impl Session {
    /// `workpieces`: the task's workpieces' names, looked for among the model's rigid bodies.
    pub fn new(server: SocketAddr, workpieces: &[String]) -> Self {
        Session { server, connected: false, data: None, body: None, workpiece_names: workpieces.to_vec(), workpiece_ids: vec![None; workpieces.len()], asked_at: None }
    }

    /// Whether every rigid body it looks for was named by the model.
    pub fn complete(&self) -> bool {
        self.body.is_some() && self.workpiece_ids.iter().all(Option::is_some)
    }

    /// Who sent a datagram from `from`.
    pub fn sender(&self, from: SocketAddr) -> Sender {
        if from == self.server {
            Sender::Server
        } else if Some(from) == self.data {
            Sender::Data
        } else {
            Sender::Foreign
        }
    }

    /// The request due at monotonic `now_ns`, if any.
    pub fn due(&mut self, now_ns: u64) -> Option<Request> {
        if self.complete() || self.asked_at.is_some_and(|a| now_ns.saturating_sub(a) < RETRY_NS) {
            return None;
        }
        self.asked_at = Some(now_ns);
        Some(if self.connected { Request::ModelDef } else { Request::Connect })
    }

    /// The server answered the connect (naming its data port): ask for the model at once.
    pub fn on_server_info(&mut self, data_port: u16) {
        self.connected = true;
        self.data = Some(SocketAddr::new(self.server.ip(), data_port));
        self.asked_at = None;
    }

    /// The model description: find the vehicle's body (`name`) and the workpieces' by name.
    pub fn on_model(&mut self, bodies: &[(i32, String)], name: &str) {
        let find = |want: &str| bodies.iter().find(|(_, n)| n == want).map(|(id, _)| *id);
        self.body = find(name);
        for (id, n) in self.workpiece_ids.iter_mut().zip(&self.workpiece_names) {
            *id = find(n);
        }
    }
}

/// Frames a pose stream must deliver, continuous and consistent, before any goes on: the EKF
/// initialises from the first pose it gets, so a stranger's frames sent before the real
/// stream began (or a few stray ones) must never be that pose.
pub const ACQUIRE_FRAMES: u32 = 10;
/// The largest move between consecutive frames taken as the same body (m per frame): 5 m/s
/// at the stream's 100 Hz, and 1 cm for the noise. Across a gap of k frames the bound is k
/// times this (the body may have moved while it was not seen).
pub const MAX_STEP_M: f64 = 0.06;

/// The pose stream's plausibility gate: acquisition first, then jump rejection against the
/// last pose passed on (a jump that is real, a re-identified body say, is taken once the
/// frames since the last good one allow it).
#[derive(Debug, Clone, Default)]
pub struct PoseGate {
    /// Consistent frames in a row while acquiring.
    run: u32,
    acquired: bool,
    last: Option<(u64, [f64; 3])>,
    /// Frames that jumped from the last good pose.
    pub jumps: u64,
    /// Frames held back while acquiring.
    pub held: u64,
}

impl PoseGate {
    /// Whether the pose of frame `frame` at `p` may go on.
    pub fn admit(&mut self, frame: u64, p: [f64; 3]) -> bool {
        let consistent = match self.last {
            None => true,
            Some((f0, p0)) => {
                let k = frame.saturating_sub(f0).max(1) as f64;
                let d = ((p[0] - p0[0]).powi(2) + (p[1] - p0[1]).powi(2) + (p[2] - p0[2]).powi(2)).sqrt();
                d <= MAX_STEP_M * k
            }
        };
        if self.acquired {
            if !consistent {
                self.jumps += 1;
                return false;
            }
            self.last = Some((frame, p));
            return true;
        }
        if !consistent {
            // Not the same body as the run so far: start again from this frame.
            self.jumps += 1;
            self.run = 0;
        }
        self.last = Some((frame, p));
        self.run += 1;
        if self.run >= ACQUIRE_FRAMES {
            self.acquired = true;
            return true;
        }
        self.held += 1;
        false
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn only_the_server_and_its_data_port_are_heard() {
        let server: SocketAddr = "127.0.0.1:1510".parse().unwrap();
        let mut s = Session::new(server, &[]);
        assert_eq!(s.sender(server), Sender::Server);
        assert_eq!(s.sender("127.0.0.1:1511".parse().unwrap()), Sender::Foreign, "no data port named yet");
        s.on_server_info(1511);
        assert_eq!(s.sender("127.0.0.1:1511".parse().unwrap()), Sender::Data);
        assert_eq!(s.sender("127.0.0.1:4000".parse().unwrap()), Sender::Foreign);
        assert_eq!(s.sender("127.0.0.2:1511".parse().unwrap()), Sender::Foreign, "the port from another host");
    }

    #[test]
    fn forged_poses_before_the_stream_are_never_passed_on() {
        let mut g = PoseGate::default();
        // Ten forged frames at a false pose, then the real stream 3 m away.
        for k in 0..10 {
            let admitted = g.admit(k, [3.0, 0.0, 0.0]);
            assert_eq!(admitted, k == 9, "the forged run completes its acquisition only at its tenth frame");
            if admitted {
                break;
            }
        }
        let mut g = PoseGate::default();
        for k in 0..5 {
            assert!(!g.admit(k, [3.0, 0.0, 0.0]));
        }
        // The real stream starts: it is not the same body, acquisition starts again.
        for k in 5..14 {
            assert!(!g.admit(k, [0.0, 0.0, 0.1]), "frame {k} held while acquiring");
        }
        assert!(g.admit(14, [0.0, 0.0, 0.1]), "ten consistent frames: acquired");
        assert_eq!(g.jumps, 1);
        // In flight: a forged frame that jumps is refused, the stream goes on.
        assert!(!g.admit(15, [3.0, 0.0, 0.0]));
        assert!(g.admit(16, [0.001, 0.0, 0.1]));
        assert_eq!(g.jumps, 2);
        // After a gap of 20 frames the body may be 20 steps away.
        assert!(g.admit(36, [1.0, 0.0, 0.1]));
    }

    #[test]
    fn connects_then_asks_for_the_model_then_streams() {
        let mut s = Session::new("127.0.0.1:1510".parse().unwrap(), &[]);
        assert_eq!(s.due(10), Some(Request::Connect));
        assert_eq!(s.due(10 + RETRY_NS - 1), None, "not again before the retry period");
        assert_eq!(s.due(10 + RETRY_NS), Some(Request::Connect), "the server did not answer: again");
        s.on_server_info(1511);
        assert_eq!(s.due(10 + RETRY_NS + 1), Some(Request::ModelDef), "at once after the answer");
        s.on_model(&[(3, "table".into())], "omav");
        assert!(s.body.is_none(), "a model without the vehicle's body");
        assert_eq!(s.due(20 + 2 * RETRY_NS), Some(Request::ModelDef));
        s.on_model(&[(3, "table".into()), (1, "omav".into())], "omav");
        assert_eq!(s.body, Some(1));
        assert_eq!(s.due(30 + 3 * RETRY_NS), None, "streaming: nothing to ask");
    }

    #[test]
    fn the_tasks_workpieces_are_found_by_name_and_asked_for_until_all_are() {
        let mut s = Session::new("127.0.0.1:1510".parse().unwrap(), &["wall".to_string(), "table".to_string()]);
        s.on_server_info(1511);
        assert_eq!(s.due(1), Some(Request::ModelDef));
        // The vehicle and the wall are there; the table is not (yet): asked again.
        s.on_model(&[(1, "omav".into()), (100, "wall".into())], "omav");
        assert_eq!((s.body, s.workpiece_ids.clone()), (Some(1), vec![Some(100), None]));
        assert!(!s.complete());
        assert_eq!(s.due(1 + RETRY_NS), Some(Request::ModelDef));
        s.on_model(&[(1, "omav".into()), (100, "wall".into()), (101, "table".into())], "omav");
        assert_eq!(s.workpiece_ids, vec![Some(100), Some(101)]);
        assert!(s.complete());
        assert_eq!(s.due(1 + 2 * RETRY_NS), None);
    }
}
