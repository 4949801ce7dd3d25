//! The NatNet client's handshake, free of sockets: connect (again each
//! [`RETRY_NS`] until the server answers), then ask for the model description (again each
//! [`RETRY_NS`] until the vehicle's rigid body is found by name), then take frames.

/// How often an unanswered request is repeated (ns).
pub const RETRY_NS: u64 = 1_000_000_000;

/// What the client must send now.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Request {
    Connect,
    ModelDef,
}

#[derive(Debug, Clone, Default)]
pub struct Session {
    pub connected: bool,
    /// The vehicle's rigid body's streaming id, once the model description named it.
    pub body: Option<i32>,
    asked_at: Option<u64>,
}

impl Session {
    /// The request due at monotonic `now_ns`, if any.
    pub fn due(&mut self, now_ns: u64) -> Option<Request> {
        if self.body.is_some() || self.asked_at.is_some_and(|a| now_ns.saturating_sub(a) < RETRY_NS) {
            return None;
        }
        self.asked_at = Some(now_ns);
        Some(if self.connected { Request::ModelDef } else { Request::Connect })
    }

    /// The server answered the connect: ask for the model at once.
    pub fn on_server_info(&mut self) {
        self.connected = true;
        self.asked_at = None;
    }

    /// The model description: find the body by name.
    pub fn on_model(&mut self, bodies: &[(i32, String)], name: &str) {
        self.body = bodies.iter().find(|(_, n)| n == name).map(|(id, _)| *id);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn connects_then_asks_for_the_model_then_streams() {
        let mut s = Session::default();
        assert_eq!(s.due(10), Some(Request::Connect));
        assert_eq!(s.due(10 + RETRY_NS - 1), None, "not again before the retry period");
        assert_eq!(s.due(10 + RETRY_NS), Some(Request::Connect), "the server did not answer: again");
        s.on_server_info();
        assert_eq!(s.due(10 + RETRY_NS + 1), Some(Request::ModelDef), "at once after the answer");
        s.on_model(&[(3, "table".into())], "omav");
        assert!(s.body.is_none(), "a model without the vehicle's body");
        assert_eq!(s.due(20 + 2 * RETRY_NS), Some(Request::ModelDef));
        s.on_model(&[(3, "table".into()), (1, "omav".into())], "omav");
        assert_eq!(s.body, Some(1));
        assert_eq!(s.due(30 + 3 * RETRY_NS), None, "streaming: nothing to ask");
    }
}
