//! `imu-driver` on the wire: HIGHRES_IMU and the flight controller's heartbeat over MAVLink 2,
//! through the same driver core as the topic's frames. Over UDP (the simulator's flight
//! controller on the loopback, or a flight controller's UDP port, `--device mavlink:udp:`)
//! its own heartbeat (every [`COMPANION_HEARTBEAT_NS`]) tells the flight controller where to
//! send. On a serial line (`--device mavlink:serial:`) it only reads: the bridge writes the
//! line (`omav_kit::line`).

use omav_kit::device::DeviceSpec;
use omav_kit::line::{run_on_line, MavLine};
use omav_kit::wire::{bind_towards, publish_addr, wait_addr, MavEndpoint, Peer, COMP_IMU_DRIVER, FC_MAVLINK, IMU_DRIVER_MAVLINK};
use omav_kit::{counters, driver, open, ClockIn, LinkOut, Out, Service, ServiceArgs, ServiceError, IDLE_INTERVAL, TOPIC_QOS};
use omav_messages::topics as t;
use omav_messages::{fc, link, SensorsImu};
use omav_runtime::{monotonic_ns, LineAccess, LoopEnd, RuntimeError};
use omav_wire::mavlink as mav;

/// The companion's heartbeat period (ns).
pub const COMPANION_HEARTBEAT_NS: u64 = 1_000_000_000;

/// What both transports share: the ports, the driver core and the flight controller's mode.
struct Shell {
    core: omav_drivers::ImuDriver,
    clock: ClockIn,
    out: Out<SensorsImu>,
    link_out: LinkOut,
    rejections: driver::Rejections,
    fc_mode: u8,
    /// COMMAND_ACKs from the flight controller: accepted, refused.
    fc_acks: (u64, u64),
}

impl Shell {
    /// The clock and readiness, at every wake-up.
    fn tick(&mut self) -> Result<(), RuntimeError> {
        self.clock.tick()
    }

    /// One frame from the flight controller.
    fn on_frame(&mut self, m: &mav::MavMessage) -> Result<(), RuntimeError> {
        if let Some(mode) = mav::fc_mode_of(m) {
            self.fc_mode = mode;
        } else if let mav::MavMessage::COMMAND_ACK(a) = m {
            // The flight controller's answer to the bridge's command (this end reads the line).
            if a.result == mav::MAV_RESULT_ACCEPTED {
                self.fc_acks.0 += 1;
            } else {
                self.fc_acks.1 += 1;
                tracing::warn!(command = a.command, result = a.result, "the flight controller refused a command");
            }
        } else if let Some(mut hw) = mav::imu_from_mavlink(m, self.fc_mode) {
            // The sample entered the stack when this driver received it.
            hw.header.origin_ns = monotonic_ns();
            if let Some(stamp) = self.clock.stamper.restamp(&mut hw.header.stamp_ns, hw.header.origin_ns) {
                driver::feed(&mut self.core, &mut self.out, &hw, stamp, Some(hw.header.origin_ns), &mut self.rejections)?;
            }
        }
        Ok(())
    }

    fn report(&mut self, open: bool, ep: &MavEndpoint) -> Result<(), RuntimeError> {
        let st = ep.stats;
        let state = if open && st.frames > 0 { link::UP } else { link::CONNECTING };
        self.link_out.report(state, st.frames, st.errors(), st.frames_lost, 0)
    }
}

pub fn run(args: &ServiceArgs) -> Result<LoopEnd, ServiceError> {
    let me = Service::ImuDriver.name();
    let (p, wake) = open(args, me)?;
    let mut sh = Shell {
        core: omav_drivers::ImuDriver::default(),
        clock: ClockIn::new(&p, Service::ImuDriver, args)?,
        out: Out::new(&p, &t::SENSORS_IMU, &TOPIC_QOS, false, me)?,
        link_out: LinkOut::new(&p, link::MAVLINK_FC, me)?,
        rejections: driver::Rejections::new(Service::ImuDriver),
        fc_mode: fc::OFFBOARD,
        fc_acks: (0, 0),
    };
    let mut ep = MavEndpoint::new(COMP_IMU_DRIVER, omav_kit::wire::signing(args, omav_kit::wire::LINK_ID_IMU_DRIVER)?);
    let fc = |addr| Peer::flight_controller(addr);
    let (end, serial) = match args.mavlink_device() {
        Some(DeviceSpec::MavlinkSerial { path, baud }) => {
            omav_kit::line::wait_for_rig_line(path, &args.run_dir)?;
            let mut line = MavLine::new(DeviceSpec::tty_path(path, &args.run_dir), *baud, LineAccess::Read);
            // On a line the peer has no address: its ids are what is checked.
            let peer = fc("0.0.0.0:0".parse().expect("a literal address"));
            let end = run_on_line(&wake, &mut line, IDLE_INTERVAL, |l, line| {
                sh.tick()?;
                if let Some(l) = l {
                    while let Some((_, m)) = line.recv(l, &mut ep, &peer)? {
                        sh.on_frame(&m)?;
                    }
                }
                sh.report(l.is_some(), &ep)?;
                Ok(true)
            })?;
            (end, Some(line.counters))
        }
        Some(DeviceSpec::MavlinkUdp { addr }) => (udp(args, &wake, &mut sh, &mut ep, *addr, false)?, None),
        _ => (udp(args, &wake, &mut sh, &mut ep, wait_addr(&args.run_dir, FC_MAVLINK)?, true)?, None),
    };
    let mut mavlink = ep.counters();
    mavlink.serial = serial;
    (mavlink.acks_accepted, mavlink.acks_refused) = sh.fc_acks;
    counters::write(args, Service::ImuDriver, &counters::Driver { rejections: sh.rejections.count, unclocked: sh.clock.stamper.unclocked, mavlink: Some(mavlink), ..Default::default() })?;
    Ok(end)
}

/// Over UDP to the flight controller at `fc_addr`; `publish`: the simulator's flight
/// controller pins its peer to the address this socket writes in the run directory.
fn udp(args: &ServiceArgs, wake: &omav_runtime::Wake, sh: &mut Shell, ep: &mut MavEndpoint, fc_addr: std::net::SocketAddr, publish: bool) -> Result<LoopEnd, ServiceError> {
    let link = bind_towards(fc_addr)?;
    if publish {
        // The flight controller takes frames from this socket only.
        publish_addr(&args.run_dir, IMU_DRIVER_MAVLINK, link.local_addr()?)?;
    }
    let fc_peer = [Peer::flight_controller(fc_addr)];
    let hb = mav::companion_heartbeat();
    ep.send(&link, &hb, fc_addr);
    let mut hb_at = monotonic_ns();
    Ok(omav_runtime::run_loop_io(wake, &[&link], IDLE_INTERVAL, || {
        sh.tick()?;
        let t = monotonic_ns();
        if t.saturating_sub(hb_at) >= COMPANION_HEARTBEAT_NS {
            hb_at = t;
            ep.send(&link, &hb, fc_addr);
        }
        sh.report(true, ep)?;
        while let Some((_, m, _)) = ep.recv(&link, &fc_peer)? {
            sh.on_frame(&m)?;
        }
        Ok(true)
    })?)
}
