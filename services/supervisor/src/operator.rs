//! The operator's control of a flight, as a pure state machine: the commands of `omav ctl`
//! (status, arm, takeoff, start, pause, resume, abort, land) against the phase the flight is
//! in, arming gated by the preflight checks, a fault while running holding the task until the
//! operator resumes it, and a lost operator (no command, `status` included, for the configured
//! time) aborting the flight. The supervisor serves the commands and publishes the phase in
//! `system/mode.operator`; the trajectory runs the task's clock by it, the controller holds
//! backed off on ABORTED, the bridge keeps the rotors stopped on DISARMED and asks the flight
//! controller to land on LANDING.

use omav_messages::operator::*;
use omav_messages::{lost, mode};

/// The set as the supervisor sees it when a command comes or at a tick.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct SetState {
    /// `system/mode.mode` and `.reason`.
    pub mode: u8,
    pub reason: u32,
    /// The failsafe holds the vehicle (FAILSAFE, the bridge at HOLD or beyond, or a loss the
    /// controller answers with a hold): a task may neither start nor go on. A DEGRADED set
    /// that flies on (the IMU or the recorder lost, a deadline missed once) is not holding.
    pub holding: bool,
}

impl SetState {
    pub const NOMINAL: Self = Self { mode: mode::NOMINAL, reason: 0, holding: false };
}

/// What a command did: accepted or refused, and the sentence the operator reads.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Answer {
    pub accepted: bool,
    pub text: String,
}

/// A phase change the supervisor logs and puts in the run's JSON.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Transition {
    pub at_ns: u64,
    pub from: u8,
    pub to: u8,
    /// The command that made it (None: a fault, or the operator lost).
    pub command: Option<u8>,
}

/// How long the landing route from the task's time takes (s): `LandingRoute::plan`'s.
pub type LandingTime = Box<dyn Fn(f64) -> f64 + Send>;

/// After the landing route's end, the vehicle stands this long on its legs before it is
/// disarmed (ns): short, because on its legs the controller's errors cannot close and its
/// disturbance rejection would wind up (in a 2 s wait it tipped the simulated vehicle over).
pub const LANDED_SETTLE_NS: u64 = 300_000_000;

/// The operator's side of the flight.
pub struct OperatorCore {
    phase: u8,
    /// No command for this long while in the air aborts the flight (0: never).
    lost_after_ns: u64,
    last_heard_ns: u64,
    /// The task's clock: the time run before `running_since_ns`, and since when it runs
    /// (TAKEOFF up to [`Self::takeoff_end_s`], RUNNING); published in `system/mode.task_s`,
    /// which the trajectory follows (a restarted trajectory takes up the task where it was).
    task_acc_s: f64,
    running_since_ns: Option<u64>,
    takeoff_end_s: f64,
    /// Taken over from a dead supervisor: the phase is not known until the bridge's first
    /// command says whether the rotors turn (DISARMED if not, else ABORTED).
    unresolved: bool,
    /// Since when the phase is the one it is (its time, `system/mode.phase_s`).
    phase_since_ns: u64,
    landing_time: LandingTime,
    /// The landing route's duration (s), once landing.
    landing_s: f64,
    pub transitions: Vec<Transition>,
}

/// Phases in which the vehicle may be in the air under the task.
fn airborne(phase: u8) -> bool {
    matches!(phase, TAKEOFF | RUNNING | PAUSED | HELD)
}

impl OperatorCore {
    /// `operated`: the set waits for the operator (DISARMED), else it flies on its own (AUTO).
    /// `lost_after_ns`: the lost-operator time (0: off).
    /// `takeoff_end_s`: the task's time at the end of its first segment (its takeoff).
    pub fn new(operated: bool, lost_after_ns: u64, takeoff_end_s: f64, now_ns: u64) -> Self {
        Self::with_landing(operated, lost_after_ns, takeoff_end_s, Box::new(|_| 10.0), now_ns)
    }

    /// [`Self::new`] with the landing route's duration by the task's time.
    pub fn with_landing(operated: bool, lost_after_ns: u64, takeoff_end_s: f64, landing_time: LandingTime, now_ns: u64) -> Self {
        Self {
            phase: if operated { DISARMED } else { AUTO },
            lost_after_ns,
            last_heard_ns: now_ns,
            task_acc_s: 0.0,
            running_since_ns: None,
            takeoff_end_s,
            unresolved: false,
            phase_since_ns: now_ns,
            landing_time,
            landing_s: 0.0,
            transitions: Vec::with_capacity(64),
        }
    }

    /// The time in the current phase at `now_ns` (s): in LANDING, the time along the route.
    pub fn phase_s(&self, now_ns: u64) -> f64 {
        now_ns.saturating_sub(self.phase_since_ns) as f64 * 1e-9
    }

    /// An operated set taken over from a dead supervisor, which knew where the operator had
    /// the flight: DISARMED until [`Self::on_rotors`] says, from the bridge's next command,
    /// whether the vehicle was armed (then ABORTED: held backed off, `land` lands).
    pub fn adopted(lost_after_ns: u64, takeoff_end_s: f64, landing_time: LandingTime, now_ns: u64) -> Self {
        Self { unresolved: true, ..Self::with_landing(true, lost_after_ns, takeoff_end_s, landing_time, now_ns) }
    }

    /// The bridge's command: whether the rotors turn (resolves an adopted set's phase).
    pub fn on_rotors(&mut self, turning: bool, now_ns: u64) {
        if std::mem::take(&mut self.unresolved) && turning {
            tracing::warn!("an operated set taken over with its rotors turning: aborted (held backed off; `land` lands)");
            self.go(ABORTED, now_ns, None);
        }
    }

    pub fn phase(&self) -> u8 {
        self.phase
    }

    /// The task's time at `now_ns` (AUTO: 0, the trajectory runs on the set's clock).
    pub fn task_s(&self, now_ns: u64) -> f64 {
        let elapsed = self.running_since_ns.map_or(0.0, |t0| now_ns.saturating_sub(t0) as f64 * 1e-9);
        omav_experiment::flight::task_time(self.phase, self.task_acc_s, elapsed, self.takeoff_end_s).0
    }

    fn go(&mut self, to: u8, now_ns: u64, command: Option<u8>) {
        if to != self.phase {
            self.task_acc_s = self.task_s(now_ns);
            self.running_since_ns = matches!(to, TAKEOFF | RUNNING).then_some(now_ns);
            self.phase_since_ns = now_ns;
            if to == LANDING {
                self.landing_s = (self.landing_time)(self.task_acc_s);
            }
            tracing::warn!(from = phase_name(self.phase), to = phase_name(to), command = command.map(|c| COMMAND_NAMES[c as usize]), "operator phase {}", phase_name(to));
            self.transitions.push(Transition { at_ns: now_ns, from: self.phase, to, command });
            self.phase = to;
        }
    }

    /// One command. `failing`: the preflight checks that fail now (each "name: value"), read
    /// only by `arm`; `set`: the set's state now.
    pub fn command(&mut self, cmd: u8, now_ns: u64, failing: &[String], set: SetState) -> Answer {
        let (set_mode, reason) = (set.mode, set.reason);
        self.last_heard_ns = now_ns;
        let p = self.phase;
        let ok = |s: &mut Self, to: u8, text: String| {
            s.go(to, now_ns, Some(cmd));
            Answer { accepted: true, text }
        };
        let no = |text: String| Answer { accepted: false, text };
        let here = phase_name(p);
        if p == AUTO && cmd != CMD_STATUS {
            return no("this set flies its task on its own (start it with `omav up --operator` to fly it by command)".into());
        }
        match cmd {
            CMD_STATUS => Answer { accepted: true, text: format!("{here}, mode {}{}", mode::name(set_mode), lost_text(reason)) },
            CMD_ARM => match p {
                DISARMED if failing.is_empty() => ok(self, ARMED, "armed: preflight passed".into()),
                DISARMED => no(format!("not ready to arm: {}", failing.join("; "))),
                _ => no(format!("already armed ({here})")),
            },
            CMD_TAKEOFF => match p {
                ARMED => ok(self, TAKEOFF, "taking off: the task's first segment".into()),
                DISARMED => no("arm first".into()),
                _ => no(format!("not on the ground ({here})")),
            },
            CMD_START => match p {
                TAKEOFF if !set.holding => ok(self, RUNNING, "task started".into()),
                TAKEOFF => no(format!("the set is {}{}: not starting the task", mode::name(set_mode), lost_text(reason))),
                DISARMED | ARMED => no("take off first".into()),
                _ => no(format!("the task has started ({here}): resume goes on after a pause")),
            },
            CMD_PAUSE => match p {
                RUNNING => ok(self, PAUSED, "paused: holding where the task is".into()),
                _ => no(format!("the task is not running ({here})")),
            },
            CMD_RESUME => match p {
                PAUSED | HELD if !set.holding => ok(self, RUNNING, "resumed".into()),
                PAUSED | HELD => no(format!("the set is {}{}: not resuming", mode::name(set_mode), lost_text(reason))),
                _ => no(format!("nothing to resume ({here})")),
            },
            CMD_ABORT => match p {
                _ if airborne(p) => ok(self, ABORTED, "aborted: holding backed off the surface, the contact released; `land` lands".into()),
                ARMED => ok(self, DISARMED, "aborted on the ground: disarmed".into()),
                ABORTED => no("already aborted: `land` lands".into()),
                _ => no(format!("nothing to abort ({here})")),
            },
            CMD_LAND => match p {
                ABORTED => {
                    let a = ok(self, LANDING, String::new());
                    Answer { text: format!("landing: back to the task's start and down on it, {:.1} s; disarmed once down", self.landing_s), ..a }
                }
                _ if airborne(p) => ok(self, ABORTED, "backing off the surface first, the contact released; `land` again lands".into()),
                ARMED => ok(self, DISARMED, "on the ground: disarmed".into()),
                LANDING => no("already landing".into()),
                _ => no(format!("not flying ({here})")),
            },
            other => no(format!("unknown command {other}")),
        }
    }

    /// Once per supervisor tick: a failsafe hold while the task runs holds the task (HELD,
    /// until the operator resumes); a lost operator aborts the flight.
    pub fn tick(&mut self, now_ns: u64, set: SetState) {
        if self.phase == LANDING && self.phase_s(now_ns) * 1e9 > self.landing_s * 1e9 + LANDED_SETTLE_NS as f64 {
            tracing::warn!("landed: disarmed");
            self.go(DISARMED, now_ns, None);
            // Down on the task's start: the next flight flies the task from its beginning
            // (and the reference on the ground is the start's, the tool retracted, not the
            // pose where the task was left: an arm stretched for it would lever the vehicle
            // over on its legs).
            self.task_acc_s = 0.0;
        }
        if self.phase == RUNNING && set.holding {
            self.go(HELD, now_ns, None);
        }
        if self.lost_after_ns > 0 && airborne(self.phase) && now_ns.saturating_sub(self.last_heard_ns) > self.lost_after_ns {
            tracing::error!(silent_ms = (now_ns - self.last_heard_ns) / 1_000_000, "the operator is lost: aborting");
            self.go(ABORTED, now_ns, None);
        }
    }
}

/// " (lost FT, MOCAP)", or nothing.
fn lost_text(reason: u32) -> String {
    if reason == 0 {
        return String::new();
    }
    let names = [
        (lost::FT, "FT"),
        (lost::IMU, "IMU"),
        (lost::MOCAP, "MOCAP"),
        (lost::ESTIMATE, "ESTIMATE"),
        (lost::SETPOINT, "SETPOINT"),
        (lost::CONTROL, "CONTROL"),
        (lost::ACTUATORS, "ACTUATORS"),
        (lost::RECORDER, "RECORDER"),
        (lost::PLANT, "PLANT"),
        (lost::CLOCK, "CLOCK"),
        (lost::ARM, "ARM"),
    ];
    let v: Vec<&str> = names.iter().filter(|(b, _)| reason & b != 0).map(|(_, n)| *n).collect();
    format!(" (lost {})", v.join(", "))
}

#[cfg(test)]
mod tests {
    use super::*;

    const MS: u64 = 1_000_000;

    fn run(c: &mut OperatorCore, cmd: &str, now: u64) -> Answer {
        c.command(command_of(cmd).unwrap(), now, &[], SetState::NOMINAL)
    }

    #[test]
    fn a_flight_by_command_from_arming_to_landing() {
        let mut c = OperatorCore::new(true, 0, 3.5, 0);
        assert_eq!(c.phase(), DISARMED);
        for (cmd, to) in [("arm", ARMED), ("takeoff", TAKEOFF), ("start", RUNNING), ("pause", PAUSED), ("resume", RUNNING), ("abort", ABORTED), ("land", LANDING)] {
            let a = run(&mut c, cmd, 0);
            assert!(a.accepted, "{cmd}: {a:?}");
            assert_eq!(c.phase(), to, "{cmd}");
        }
        assert_eq!(c.transitions.len(), 7);
        assert!(!run(&mut c, "land", 0).accepted, "already landing");
    }

    #[test]
    fn arming_is_refused_with_every_failing_check_and_accepted_when_they_pass() {
        let mut c = OperatorCore::new(true, 0, 3.5, 0);
        let failing = vec!["rate sensors/mocap: 0.0 Hz".to_string(), "ekf converged: σ position 0.05 m".to_string()];
        let a = c.command(CMD_ARM, 0, &failing, SetState::NOMINAL);
        assert!(!a.accepted);
        assert!(a.text.contains("sensors/mocap") && a.text.contains("ekf converged"), "{a:?}");
        assert_eq!(c.phase(), DISARMED);
        assert!(c.command(CMD_ARM, 0, &[], SetState::NOMINAL).accepted);
    }

    #[test]
    fn commands_out_of_order_are_refused_and_say_why() {
        let mut c = OperatorCore::new(true, 0, 3.5, 0);
        for (cmd, why) in [("takeoff", "arm first"), ("start", "take off first"), ("pause", "not running"), ("resume", "nothing to resume"), ("land", "not flying"), ("abort", "nothing to abort")] {
            let a = run(&mut c, cmd, 0);
            assert!(!a.accepted && a.text.contains(why), "{cmd}: {a:?}");
            assert_eq!(c.phase(), DISARMED, "{cmd}");
        }
        assert!(run(&mut c, "status", 0).accepted);
        let mut auto = OperatorCore::new(false, 0, 3.5, 0);
        assert!(!run(&mut auto, "arm", 0).accepted && run(&mut auto, "status", 0).accepted);
        assert_eq!(auto.phase(), AUTO);
    }

    #[test]
    fn a_fault_holds_the_task_until_the_operator_resumes_on_a_nominal_set() {
        let mut c = OperatorCore::new(true, 0, 3.5, 0);
        for cmd in ["arm", "takeoff", "start"] {
            run(&mut c, cmd, 0);
        }
        let degraded = SetState { mode: mode::DEGRADED, reason: lost::IMU, holding: false };
        c.tick(1, degraded);
        assert_eq!(c.phase(), RUNNING, "a DEGRADED set that flies on runs the task on");
        let held = SetState { mode: mode::DEGRADED, reason: lost::MOCAP, holding: true };
        c.tick(1, held);
        assert_eq!(c.phase(), HELD);
        assert_eq!(c.transitions.last().unwrap().command, None);
        let a = c.command(CMD_RESUME, 2, &[], held);
        assert!(!a.accepted && a.text.contains("MOCAP"), "{a:?}");
        c.tick(3, SetState::NOMINAL);
        assert_eq!(c.phase(), HELD, "the set's recovery alone does not resume the task");
        assert!(run(&mut c, "resume", 4).accepted);
        assert_eq!(c.phase(), RUNNING);
    }

    #[test]
    fn a_lost_operator_aborts_a_flight_and_a_status_heartbeat_keeps_it() {
        let mut c = OperatorCore::new(true, 500 * MS, 3.5, 0);
        for cmd in ["arm", "takeoff", "start"] {
            run(&mut c, cmd, 0);
        }
        run(&mut c, "status", 400 * MS);
        c.tick(800 * MS, SetState::NOMINAL);
        assert_eq!(c.phase(), RUNNING, "heard 400 ms ago");
        c.tick(901 * MS, SetState::NOMINAL);
        assert_eq!(c.phase(), ABORTED);
        // On the ground, silence is harmless.
        let mut g = OperatorCore::new(true, 500 * MS, 3.5, 0);
        g.tick(10_000 * MS, SetState::NOMINAL);
        assert_eq!(g.phase(), DISARMED);
        // Off by default.
        let mut off = OperatorCore::new(true, 0, 3.5, 0);
        for cmd in ["arm", "takeoff", "start"] {
            run(&mut off, cmd, 0);
        }
        off.tick(1_000_000 * MS, SetState::NOMINAL);
        assert_eq!(off.phase(), RUNNING);
    }

    #[test]
    fn the_tasks_clock_runs_in_takeoff_up_to_its_end_and_while_running_only() {
        let s = 1_000 * MS;
        let mut c = OperatorCore::new(true, 0, 3.5, 0);
        run(&mut c, "arm", s);
        assert_eq!(c.task_s(2 * s), 0.0, "armed on the ground: the task waits");
        run(&mut c, "takeoff", 2 * s);
        assert!((c.task_s(4 * s) - 2.0).abs() < 1e-9);
        assert_eq!(c.task_s(10 * s), 3.5, "holds at the takeoff's end");
        run(&mut c, "start", 10 * s);
        assert!((c.task_s(11 * s) - 4.5).abs() < 1e-9, "goes on from the takeoff's end");
        run(&mut c, "pause", 11 * s);
        assert!((c.task_s(20 * s) - 4.5).abs() < 1e-9, "paused: still");
        run(&mut c, "resume", 20 * s);
        assert!((c.task_s(21 * s) - 5.5).abs() < 1e-9);
        c.tick(21 * s, SetState { mode: mode::FAILSAFE, reason: lost::CONTROL, holding: true });
        assert!((c.task_s(30 * s) - 5.5).abs() < 1e-9, "held by the fault: still");
    }

    #[test]
    fn a_set_taken_over_is_aborted_if_its_rotors_turn_and_disarmed_if_not() {
        let mut c = OperatorCore::adopted(0, 3.5, Box::new(|_| 10.0), 0);
        c.on_rotors(true, 1);
        assert_eq!(c.phase(), ABORTED);
        c.on_rotors(false, 2);
        assert_eq!(c.phase(), ABORTED, "resolved once");
        let mut g = OperatorCore::adopted(0, 3.5, Box::new(|_| 10.0), 0);
        g.on_rotors(false, 1);
        assert_eq!(g.phase(), DISARMED);
    }

    #[test]
    fn land_in_flight_backs_off_first_and_abort_on_the_ground_disarms() {
        let mut c = OperatorCore::new(true, 0, 3.5, 0);
        for cmd in ["arm", "takeoff", "start"] {
            run(&mut c, cmd, 0);
        }
        assert!(run(&mut c, "land", 0).text.contains("again"));
        assert_eq!(c.phase(), ABORTED);
        assert!(run(&mut c, "land", 0).accepted);
        assert_eq!(c.phase(), LANDING);
        // Down after the route (10 s here) and the settling: disarmed.
        c.tick(10_200 * MS, SetState::NOMINAL);
        assert_eq!(c.phase(), LANDING);
        c.tick(10_301 * MS, SetState::NOMINAL);
        assert_eq!(c.phase(), DISARMED);
        assert_eq!(c.task_s(10_400 * MS), 0.0, "a new flight begins the task again");
        let mut g = OperatorCore::new(true, 0, 3.5, 0);
        run(&mut g, "arm", 0);
        assert!(run(&mut g, "abort", 0).accepted);
        assert_eq!(g.phase(), DISARMED);
    }
}
