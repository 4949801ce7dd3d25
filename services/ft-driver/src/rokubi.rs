//! `ft-driver` on the wire: the Rokubi over EtherCAT through ethercrab ([`crate::master`]).
//! One sample per simulated tick goes out, stamped with the tick; a lost cycle, a working
//! counter other than 3, or a sensor error bit is counted and the sample dropped; a
//! saturated sample goes out marked saturated (the EKF skips it).

use crate::master::{self, Transport};
use crate::shell::CycleBook;
use omav_kit::wire::{publish_addr, wait_addr, ETHERCAT, FT_ETHERCAT};
use omav_kit::{counters, drain, driver, open, Acks, LinkOut, Out, Ready, Service, ServiceArgs, ServiceError, IDLE_INTERVAL, TOPIC_QOS};
use omav_messages::topics as t;
use omav_messages::{link, Header, HwFt};
use omav_runtime::{monotonic_ns, LoopEnd};

pub fn run(args: &ServiceArgs) -> Result<LoopEnd, ServiceError> {
    let me = Service::FtDriver.name();
    let (p, wake) = open(args, me)?;
    let mut core = omav_drivers::FtDriver::default();
    let mut s_clock = p.subscriber(&t::SIM_CLOCK, &TOPIC_QOS)?;
    let mut out = Out::new(&p, &t::SENSORS_FT, &TOPIC_QOS, false, me)?;
    let mut acks = Acks::new(&p, Service::FtDriver.id(), me)?;
    let mut ready = Ready::default();
    let transport = match args.ethercat_device() {
        Some(interface) => Transport::Interface(interface.to_string()),
        None => Transport::Udp(wait_addr(&args.run_dir, ETHERCAT)?),
    };
    let wire = |what: &'static str| move |source| ServiceError::Wire { what: what.into(), source };
    let bound = master::bind(transport).map_err(wire("cannot bind the EtherCAT MainDevice's socket"))?;
    if let Some(a) = bound.local {
        // The SubDevice's end answers this socket only: published before its first frame.
        publish_addr(&args.run_dir, FT_ETHERCAT, a)?;
    }
    let started = bound.start().map_err(wire("cannot start the EtherCAT MainDevice"))?;
    let cycles = &started.cycles;
    let mut link_out = LinkOut::new(&p, link::ETHERCAT_FT, me)?;
    let (mut book, mut rejections) = (CycleBook::default(), driver::Rejections::new(Service::FtDriver));
    // The vehicle's (its samples at the set's time of their cycle) or the simulator's (one per tick).
    let restamps = args.source.restamps();
    let mut stamper = omav_kit::clock::Stamper::new(restamps);
    let io = omav_runtime::IoSources { doorbell: Some(&started.bell), ..Default::default() };
    let end = omav_runtime::run_loop_on(&wake, io, IDLE_INTERVAL, || {
        ready.poke(&mut acks)?;
        drain(&mut s_clock, |c| {
            ready.seen = true;
            stamper.on_clock(&c);
        })?;
        let mut feed = |r: &omav_wire::ethercat::Reading, stamp: u64, origin: u64| {
            let d = |v: &[f32; 3]| [v[0] as f64, v[1] as f64, v[2] as f64];
            let hw = HwFt {
                header: Header { seq: 0, stamp_ns: stamp, origin_ns: origin, publish_ns: origin },
                force_s_n: d(&r.force_n),
                torque_s_nm: d(&r.torque_nm),
                status: r.warnings_errors_fatals,
                saturated: (r.force_torque_saturated != 0) as u8,
            };
            driver::feed(&mut core, &mut out, &hw, stamp, Some(origin), &mut rejections)
        };
        while let Ok(c) = cycles.try_recv() {
            book.on_cycle(c);
            if restamps {
                // The vehicle: every good cycle, at the set's time it came back.
                if let Some((r, at)) = book.take_cycle() {
                    if let Some(stamp) = stamper.stamp(0, at) {
                        feed(&r, stamp, at)?;
                    }
                }
            }
        }
        let e = &book.c;
        link_out.report(book.state(), e.cycles, e.sensor_errors, e.lost, e.wkc_errors)?;
        // The simulator: one sample per tick, stamped with it (the plant's reading of it).
        if !restamps {
            if let Some(r) = book.take_for_tick(stamper.now) {
                feed(&r, stamper.now, monotonic_ns())?;
            }
        }
        Ok(true)
    })?;
    counters::write(
        args,
        Service::FtDriver,
        &counters::Driver {
            rejections: rejections.count,
            unclocked: stamper.unclocked,
            ethercat: Some(counters::Ethercat {
                foreign: started.foreign.load(std::sync::atomic::Ordering::Relaxed),
                unmatched: started.unmatched.load(std::sync::atomic::Ordering::Relaxed),
                ..book.finish()
            }),
            ..Default::default()
        },
    )?;
    Ok(end)
}
