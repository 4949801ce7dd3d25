//! `imu-driver` on the wire: HIGHRES_IMU and the flight controller's heartbeat from its
//! MAVLink endpoint, through the same driver core as the topic's frames. Its own heartbeat
//! (every [`COMPANION_HEARTBEAT_NS`]) tells the flight controller where to send.

use omav_kit::wire::{bind_local, publish_addr, wait_addr, MavEndpoint, Peer, COMP_IMU_DRIVER, FC_MAVLINK, IMU_DRIVER_MAVLINK};
use omav_kit::{counters, drain, driver, open, Acks, LinkOut, Out, Ready, Service, ServiceArgs, ServiceError, IDLE_INTERVAL, TOPIC_QOS};
use omav_messages::topics as t;
use omav_messages::{fc, link};
use omav_runtime::{monotonic_ns, LoopEnd};
use omav_wire::mavlink as mav;

/// The companion's heartbeat period (ns).
pub const COMPANION_HEARTBEAT_NS: u64 = 1_000_000_000;

pub fn run(args: &ServiceArgs) -> Result<LoopEnd, ServiceError> {
    let me = Service::ImuDriver.name();
    let (p, wake) = open(args, me)?;
    let mut core = omav_drivers::ImuDriver::default();
    let mut s_clock = p.subscriber(&t::SIM_CLOCK, &TOPIC_QOS)?;
    let mut out = Out::new(&p, &t::SENSORS_IMU, &TOPIC_QOS, false, me)?;
    let mut acks = Acks::new(&p, Service::ImuDriver.id(), me)?;
    let mut ready = Ready::default();
    let link = bind_local()?;
    let fc_addr = wait_addr(&args.run_dir, FC_MAVLINK)?;
    // The flight controller takes frames from this socket only.
    publish_addr(&args.run_dir, IMU_DRIVER_MAVLINK, link.local_addr()?)?;
    let fc_peer = [Peer::flight_controller(fc_addr)];
    let mut ep = MavEndpoint::new(COMP_IMU_DRIVER, omav_kit::wire::signing(args, omav_kit::wire::LINK_ID_IMU_DRIVER)?);
    let mut link_out = LinkOut::new(&p, link::MAVLINK_FC, me)?;
    let hb = mav::companion_heartbeat();
    ep.send(&link, &hb, fc_addr);
    let (mut now, mut rejections, mut hb_at, mut fc_mode) = (0u64, driver::Rejections::new(Service::ImuDriver), monotonic_ns(), fc::OFFBOARD);
    let end = omav_runtime::run_loop_io(&wake, &[&link], IDLE_INTERVAL, || {
        ready.poke(&mut acks)?;
        drain(&mut s_clock, |c| {
            ready.seen = true;
            now = now.max(c.header.stamp_ns);
        })?;
        let t = monotonic_ns();
        if t.saturating_sub(hb_at) >= COMPANION_HEARTBEAT_NS {
            hb_at = t;
            ep.send(&link, &hb, fc_addr);
        }
        let st = ep.stats;
        link_out.report(if st.frames > 0 { link::UP } else { link::CONNECTING }, st.frames, st.errors(), st.frames_lost, 0)?;
        while let Some((_, m, _)) = ep.recv(&link, &fc_peer)? {
            if let Some(mode) = mav::fc_mode_of(&m) {
                fc_mode = mode;
            } else if let Some(mut hw) = mav::imu_from_mavlink(&m, fc_mode) {
                // The sample entered the stack when this driver received it.
                hw.header.origin_ns = monotonic_ns();
                driver::feed(&mut core, &mut out, &hw, now.max(hw.header.stamp_ns), Some(hw.header.origin_ns), &mut rejections)?;
            }
        }
        Ok(true)
    })?;
    counters::write(args, Service::ImuDriver, &counters::Driver { rejections: rejections.count, mavlink: Some(ep.counters()), ..Default::default() })?;
    Ok(end)
}
