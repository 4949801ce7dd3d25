//! The OMAV's wire protocols, as pure codecs (bytes in, typed messages and counted errors
//! out; no sockets): what the drivers and the plant put on the wire instead of the `hw/*`
//! topics.
//!
//! - [`mavlink`]: MAVLink 2 between the companion computer and the flight controller, with
//!   the OMAV dialect generated from `mavlink/omav.xml`: HEARTBEAT and HIGHRES_IMU in, the
//!   12 rotor speeds and 6 tilt angles out (OMAV_ACTUATOR_SETPOINT), arming and failsafe
//!   commands (COMMAND_LONG, answered by COMMAND_ACK). Every datagram is one frame: a bad CRC, a truncated frame,
//!   an unknown message or a sequence gap is counted, never passed on.
//! - [`dynamixel`]: Dynamixel Protocol 2.0 to the delta arm's joint servos on a serial bus:
//!   the codec, a stream deframer, the master's requests and an emulated chain of servos.
//! - [`natnet`]: NatNet 4.1 from the motion-capture server: the connect handshake, the
//!   rigid-body model description and the frames; frame-number gaps, stale frames and
//!   untracked bodies are counted.

pub mod dynamixel;
pub mod ethercat;
pub mod mavlink;
pub mod natnet;
