//! The supervisor of the process set (`omav up`): it spawns the services of a manifest,
//! watches each one's death (at once, by waitpid or pidfd), stall (heartbeat deadlines) and
//! topics (deadline misses, [`poll`]), restarts what fails per the manifest, injects scripted faults,
//! and publishes `system/mode` and `system/health` ([`watch`]). Beside it, [`collector`]
//! gathers the run's figures from the topics and [`latency`] measures a running set.

pub mod collector;
pub mod latency;
pub mod operator;
pub mod poll;
pub mod preflight;
pub mod watch;
pub mod witness;
