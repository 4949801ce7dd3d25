//! `mocap-driver` on the wire: a NatNet 4.1 client. It connects, asks for the model
//! description to find the vehicle's rigid body by name ([`Session`]), then converts that
//! body's frames through the same driver core as the topic's. Gaps, stale frames and
//! untracked or missing bodies are counted, never passed on; datagrams from anyone but the
//! configured server are counted as foreign; poses pass the [`PoseGate`] first.

use crate::shell::{PoseGate, Request, Sender, Session};
use omav_kit::wire::{bind_local, publish_addr, wait_addr, MOCAP_BODY_NAME, MOCAP_NATNET, NATNET};
use omav_kit::{counters, drain, driver, open, Acks, LinkOut, Out, Ready, Service, ServiceArgs, ServiceError, IDLE_INTERVAL, TOPIC_QOS};
use omav_messages::link;
use omav_messages::topics as t;
use omav_runtime::{monotonic_ns, LoopEnd, RuntimeError};
use omav_wire::natnet as nn;

pub fn run(args: &ServiceArgs) -> Result<LoopEnd, ServiceError> {
    let me = Service::MocapDriver.name();
    let (p, wake) = open(args, me)?;
    let mut core = omav_drivers::MocapDriver::default();
    let mut s_clock = p.subscriber(&t::SIM_CLOCK, &TOPIC_QOS)?;
    let mut out = Out::new(&p, &t::SENSORS_MOCAP, &TOPIC_QOS, false, me)?;
    let mut acks = Acks::new(&p, Service::MocapDriver.id(), me)?;
    let mut ready = Ready::default();
    let sock = bind_local()?;
    let server = wait_addr(&args.run_dir, NATNET)?;
    publish_addr(&args.run_dir, MOCAP_NATNET, sock.local_addr()?)?;
    let mut buf = Vec::with_capacity(512);
    let mut rx = vec![0u8; nn::MAX_PACKET];
    let mut stats = nn::StreamStats::default();
    let mut link_out = LinkOut::new(&p, link::NATNET_MOCAP, me)?;
    let (mut session, mut now, mut rejections, mut send_errors) = (Session::new(server), 0u64, driver::Rejections::new(Service::MocapDriver), 0u64);
    let (mut gate, mut foreign) = (PoseGate::default(), 0u64);
    let io = |e: std::io::Error| RuntimeError::Io { topic: "natnet", reason: e.to_string() };
    let end = omav_runtime::run_loop_io(&wake, &[&sock], IDLE_INTERVAL, || {
        ready.poke(&mut acks)?;
        drain(&mut s_clock, |c| {
            ready.seen = true;
            now = now.max(c.header.stamp_ns);
        })?;
        let st = stats;
        link_out.report(if session.body.is_some() { link::UP } else { link::CONNECTING }, st.frames, st.errors + st.stale + st.untracked + st.missing_body, st.frames_lost, 0)?;
        if let Some(req) = session.due(monotonic_ns()) {
            match req {
                Request::ModelDef => {
                    buf.clear();
                    buf.extend_from_slice(&nn::NAT_REQUEST_MODELDEF.to_le_bytes());
                    buf.extend_from_slice(&[0, 0]);
                }
                Request::Connect => nn::encode_connect(&mut buf),
            }
            // A refused send is retried with the request; counted.
            if sock.send_to(&buf, server).is_err() {
                send_errors += 1;
            }
        }
        while let Some((n, from)) = sock.try_recv(&mut rx).map_err(io)? {
            let d = &rx[..n];
            let sender = session.sender(from);
            match (sender, nn::split(d).map(|(id, _)| id)) {
                (Sender::Foreign, _) => foreign += 1,
                (Sender::Server, Ok(nn::NAT_SERVERINFO)) => match nn::decode_serverinfo(d) {
                    Ok(info) => session.on_server_info(info.data_port),
                    Err(_) => stats.errors += 1,
                },
                (Sender::Server, Ok(nn::NAT_MODELDEF)) => match nn::decode_modeldef(d) {
                    Ok(bodies) => session.on_model(&bodies, MOCAP_BODY_NAME),
                    Err(_) => stats.errors += 1,
                },
                (Sender::Data, Ok(nn::NAT_FRAMEOFDATA)) => {
                    let Some(id) = session.body else { continue };
                    if let Some(mut hw) = stats.receive(d, id).filter(|hw| gate.admit(hw.frame_number, hw.position_w_m)) {
                        hw.header.origin_ns = monotonic_ns();
                        driver::feed(&mut core, &mut out, &hw, now.max(hw.header.stamp_ns), Some(hw.header.origin_ns), &mut rejections)?;
                    }
                }
                _ => stats.errors += 1,
            }
        }
        Ok(true)
    })?;
    let s = stats;
    let natnet = counters::NatNetClient {
        connected: session.connected,
        body_found: session.body.is_some(),
        frames: s.frames,
        gaps: s.gaps,
        frames_lost: s.frames_lost,
        stale: s.stale,
        untracked: s.untracked,
        missing_body: s.missing_body,
        errors: s.errors + send_errors,
        foreign,
        jumps: gate.jumps,
        acquiring: gate.held,
    };
    counters::write(args, Service::MocapDriver, &counters::Driver { rejections: rejections.count, natnet: Some(natnet), ..Default::default() })?;
    Ok(end)
}
