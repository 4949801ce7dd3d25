//! The FT driver's EtherCAT MainDevice: ethercrab brings the Rokubi to PRE-OP, writes its
//! filter by SDO and reads its rate, goes to OP, tares it (averages at rest, writes the
//! offsets in PRE-OP as Bota's driver does, back to OP) and cycles its process data, on a
//! thread of the driver with its own executor. Each cycle's TxPDO, its
//! working counter and the group's state go to the driver's loop through a bounded channel;
//! a lost frame (no answer within ethercrab's PDU timeout), a wrong working counter, a
//! sensor error bit or saturation is counted and never passed on as a valid sample.
//!
//! The transport is the simulation's virtual wire (Ethernet frames in UDP datagrams on the
//! loopback), driven through ethercrab's PduTx/PduRx; on the vehicle it is
//! `ethercrab::std::tx_rx_task` on the NIC named in the manifest (needs CAP_NET_RAW).

use ethercrab::{MainDevice, MainDeviceConfig, PduStorage, Timeouts};
use omav_wire::ethercat::{Reading, TXPDO_BYTES};
use std::net::{SocketAddr, UdpSocket};
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::mpsc::{Receiver, SyncSender};
use std::sync::Arc;

/// EtherCAT frames in flight at once, and the largest PDU payload.
const MAX_FRAMES: usize = 16;
const MAX_PDU_DATA: usize = PduStorage::element_size(1100);
/// The process data image: the Rokubi's 77 input bytes and 1 output byte, with room.
const PDI_LEN: usize = 128;
/// SubDevices in the group (ethercrab needs more than one slot).
const MAX_SUBDEVICES: usize = 2;
/// The cycle (µs): the FT rate.
pub const CYCLE_US: u64 = 1000;
/// The working counter a cycle must return: inputs read (1) and the output written (2).
pub const EXPECTED_WKC: u16 = 3;
/// Cycle results buffered for the driver's loop before the oldest is dropped (and counted).
pub const QUEUE: usize = 64;
/// The F/T filter written in PRE-OP (Bota's objects 0x8006:01–04, sinc size last): sinc 64,
/// FIR off, fast and CHOP off.
pub const SINC: u16 = 64;
/// Rokubi error bits that void a sample: ADC saturated or out of sync, range exceeded,
/// supply voltage (bits 0, 3, 4, 6).
pub const VOID: u32 = 0b101_1001;
/// Discovery attempts, half a second apart, before the link is given up.
pub const INIT_ATTEMPTS: u32 = 20;
/// Cycles in a row with the SubDevice out of OP before it is brought up again (5 ms at 1 kHz:
/// its state as the state check read it, not one lost answer).
pub const LEFT_OP_CYCLES: u32 = 5;
/// Cycles averaged for the tare at start (on the legs, at rest), then written as offsets.
pub const TARE_CYCLES: usize = 200;

static PDU_STORAGE: PduStorage<MAX_FRAMES, MAX_PDU_DATA> = PduStorage::new();

/// What one cycle brought.
#[derive(Debug, Clone, Copy)]
pub enum Cycle {
    /// The link came up: OP reached, with the SubDevice's identity, its output rate (0x8011)
    /// and the tare written (N, N m).
    Op { vendor: u32, product: u32, serial: u32, rate_hz: i16, tare: [f32; 6] },
    /// A cycle's TxPDO with its working counter, and when it came back (monotonic ns).
    Data { reading: Reading, wkc: u16, at_ns: u64 },
    /// A cycle that found the SubDevice out of OP (its AL state): no valid process data.
    NotOp { al_state: u8 },
    /// The SubDevice stayed out of OP for [`LEFT_OP_CYCLES`]: it is being brought up again
    /// (the next [`Cycle::Op`] says it is back).
    LeftOp { al_state: u8 },
    /// A cycle that failed: ethercrab's error (a timeout is a lost frame), or none when the
    /// process image came back the wrong size.
    Lost(Option<ethercrab::error::Error>),
    /// Bring-up failed at this stage, with ethercrab's error where it gave one.
    Failed { stage: &'static str, error: Option<ethercrab::error::Error> },
}

/// Where the MainDevice's frames go.
#[derive(Debug, Clone)]
pub enum Transport {
    /// The simulation's virtual wire: the SubDevice's UDP address.
    Udp(SocketAddr),
    /// A network interface (raw socket, ethercrab's own TX/RX task): a NIC or a veth.
    Interface(String),
}

/// The running MainDevice, as its driver's loop sees it.
pub struct Started {
    /// Each cycle's result.
    pub cycles: Receiver<Cycle>,
    /// Rung at each result: the driver's loop wakes on it.
    pub bell: Arc<omav_runtime::Doorbell>,
    /// Datagrams on the UDP wire from a socket that is not the SubDevice's: dropped.
    pub foreign: Arc<AtomicU64>,
    /// Frames the MainDevice could not match to one in flight: from the SubDevice's socket on
    /// the UDP wire (a late answer to a cycle already booked lost), or anyone's frame of our
    /// EtherType on an interface (a stray master's, an answer to someone else's): dropped.
    pub unmatched: Arc<AtomicU64>,
}

/// The MainDevice thread's end of the cycles' queue: every result sent rings the driver
/// loop's doorbell, so a cycle is published when it returns (taken at the next clock tick,
/// every FT sample reached the estimator a tick late on the vehicle).
struct CycleOut {
    tx: SyncSender<Cycle>,
    bell: Arc<omav_runtime::Doorbell>,
}

impl CycleOut {
    fn send(&self, c: Cycle) -> Result<(), std::sync::mpsc::SendError<Cycle>> {
        let r = self.tx.send(c);
        self.bell.ring();
        r
    }

    fn try_send(&self, c: Cycle) -> Result<(), std::sync::mpsc::TrySendError<Cycle>> {
        let r = self.tx.try_send(c);
        self.bell.ring();
        r
    }
}

/// The MainDevice's socket, bound but silent: its address can be published (the SubDevice
/// answers that socket only) before [`Bound::start`] sends the first frame.
pub struct Bound {
    transport: Transport,
    sock: Option<UdpSocket>,
    /// The UDP wire's own address (the SubDevice's end pins it); none on an interface.
    pub local: Option<SocketAddr>,
}

/// Binds the MainDevice's socket (the UDP wire) without sending anything.
pub fn bind(transport: Transport) -> std::io::Result<Bound> {
    let sock = match &transport {
        // Not connect()ed: the kernel would drop a stranger's datagrams uncounted.
        Transport::Udp(_) => Some(UdpSocket::bind("127.0.0.1:0")?),
        Transport::Interface(_) => None,
    };
    let local = sock.as_ref().map(|s| s.local_addr()).transpose()?;
    Ok(Bound { transport, sock, local })
}

impl Bound {
    /// Starts the MainDevice thread; the driver reads its cycles from [`Started::cycles`],
    /// woken by [`Started::bell`]. Its first frame goes out from here on: a frame sent before
    /// the SubDevice could know this socket was counted foreign (a forged-frame test saw 121
    /// for its 120).
    pub fn start(self) -> std::io::Result<Started> {
        let (tx, rx_out) = std::sync::mpsc::sync_channel::<Cycle>(QUEUE);
        let bell = Arc::new(omav_runtime::Doorbell::new()?);
        let tx_out = CycleOut { tx, bell: bell.clone() };
        let foreign = Arc::new(AtomicU64::new(0));
        let unmatched = Arc::new(AtomicU64::new(0));
        let (f, u) = (foreign.clone(), unmatched.clone());
        let Bound { transport, sock, .. } = self;
        std::thread::Builder::new().name("ethercat".into()).spawn(move || run(transport, sock, tx_out, f, u))?;
        Ok(Started { cycles: rx_out, bell, foreign, unmatched })
    }
}

fn run(transport: Transport, sock: Option<UdpSocket>, out: CycleOut, foreign: Arc<AtomicU64>, unmatched: Arc<AtomicU64>) {
    let Ok((mut tx, mut rx, pdu_loop)) = PDU_STORAGE.try_split() else {
        let _ = out.send(Cycle::Failed { stage: "the PDU storage was split twice", error: None });
        return;
    };
    let md = MainDevice::new(pdu_loop, Timeouts::default(), MainDeviceConfig { dc_static_sync_iterations: 0, ..MainDeviceConfig::default() });
    if let Transport::Interface(iface) = &transport {
        // Our own TX/RX on the raw socket rather than ethercrab's `tx_rx_task`: that task ends
        // at the first frame it cannot match (a stray master's, a hostile host's), and the
        // MainDevice with it, silently. Here such a frame is counted and the cycle goes on.
        let link = match omav_runtime::RawLink::open(iface, omav_wire::ethercat::ETHERTYPE) {
            Ok(l) => l,
            Err(e) => {
                tracing::error!(interface = %iface, error = %e, "cannot open the EtherCAT interface");
                let _ = out.send(Cycle::Failed { stage: "cannot open the EtherCAT interface (raw socket: CAP_NET_RAW?)", error: None });
                return;
            }
        };
        let Ok(sock) = async_io::Async::new(link) else {
            let _ = out.send(Cycle::Failed { stage: "the raw socket could not be made async", error: None });
            return;
        };
        let send = futures_lite::future::poll_fn(|cx| {
            tx.replace_waker(cx.waker());
            while let Some(frame) = tx.next_sendable_frame() {
                let _ = frame.send_blocking(|bytes| {
                    let _ = sock.get_ref().send(bytes);
                    Ok(bytes.len())
                });
            }
            std::task::Poll::<()>::Pending
        });
        let recv = async {
            let mut buf = [0u8; 1600];
            loop {
                let got = sock.read_with(|l| l.try_recv(&mut buf)?.ok_or_else(|| std::io::ErrorKind::WouldBlock.into())).await;
                if let Ok(n) = got {
                    if rx.receive_frame(&buf[..n]).is_err() {
                        unmatched.fetch_add(1, Ordering::Relaxed);
                    }
                }
            }
        };
        futures_lite::future::block_on(futures_lite::future::or(master(&md, &out), futures_lite::future::or(send, recv)));
        return;
    }
    let Transport::Udp(peer) = transport else { return };
    let Some(Ok(sock)) = sock.map(async_io::Async::new) else {
        let _ = out.send(Cycle::Failed { stage: "the UDP socket could not be made async", error: None });
        return;
    };
    let send = futures_lite::future::poll_fn(|cx| {
        tx.replace_waker(cx.waker());
        while let Some(frame) = tx.next_sendable_frame() {
            let _ = frame.send_blocking(|bytes| {
                let _ = sock.get_ref().send_to(bytes, peer);
                Ok(bytes.len())
            });
        }
        std::task::Poll::<()>::Pending
    });
    let recv = async {
        let mut buf = [0u8; 1600];
        loop {
            match sock.recv_from(&mut buf).await {
                Ok((n, from)) if from == peer => {
                    if rx.receive_frame(&buf[..n]).is_err() {
                        unmatched.fetch_add(1, Ordering::Relaxed);
                    }
                }
                Ok(_) => {
                    foreign.fetch_add(1, Ordering::Relaxed);
                }
                Err(_) => {}
            }
        }
    };
    futures_lite::future::block_on(futures_lite::future::or(master(&md, &out), futures_lite::future::or(send, recv)));
}

/// Bring-up, tare and the cycle, on whichever transport; and again, with the tare kept,
/// whenever the SubDevice leaves OP.
async fn master(md: &MainDevice<'_>, out: &CycleOut) {
    let mut tare: Option<[f32; 6]> = None;
    // The SubDevice left OP (a broadcast write of its AL control, a power glitch, a
    // watchdog): it is brought up again with the tare taken at rest at the start (the tool
    // may be in contact now: no new tare in flight).
    while let Session::LeftOp { tare: t } = session(md, out, tare).await {
        tare = Some(t);
    }
}

/// How one bring-up ended.
enum Session {
    /// The SubDevice left OP; the tare that was written.
    LeftOp { tare: [f32; 6] },
    /// Bring-up failed (reported), or the driver's loop is gone.
    Ended,
}

/// Discovery, PRE-OP configuration, OP, the tare (measured at rest the first time, written
/// again as it was afterwards), then the cycle until the SubDevice leaves OP.
async fn session(md: &MainDevice<'_>, out: &CycleOut, known_tare: Option<[f32; 6]>) -> Session {
    // The SubDevice may not be up yet (power-up, or the plant starting): discovery is tried
    // again every half second, for INIT_ATTEMPTS.
    let mut attempt = 0;
    let group = loop {
        let r = md.init_single_group::<MAX_SUBDEVICES, PDI_LEN>(ethercrab::std::ethercat_now).await;
        match r {
            Ok(g) if !g.is_empty() => break g,
            _ if attempt + 1 < INIT_ATTEMPTS => {
                attempt += 1;
                async_io::Timer::after(std::time::Duration::from_millis(500)).await;
            }
            r => {
                let _ = out.send(Cycle::Failed { stage: "discovery and PRE-OP failed", error: r.err() });
                return Session::Ended;
            }
        }
    };
    let (id, rate_hz) = match group.subdevice(md, 0) {
        Ok(sd) => {
            let i = sd.identity();
            // PRE-OP: the filter, sinc size last (its valid range depends on the others);
            // after a drop out of OP, the tare offsets as they were.
            let cfg = async {
                sd.sdo_write(0x8006, 4, 0u8).await?;
                sd.sdo_write(0x8006, 3, 0u8).await?;
                sd.sdo_write(0x8006, 2, 1u8).await?;
                sd.sdo_write(0x8006, 1, SINC).await?;
                if let Some(t) = known_tare {
                    for (k, v) in t.iter().enumerate() {
                        sd.sdo_write(0x8000, k as u8 + 1, *v).await?;
                    }
                }
                sd.sdo_read::<i16>(0x8011, 0).await
            };
            match cfg.await {
                Ok(rate) => ((i.vendor_id, i.product_id, i.serial), rate),
                Err(e) => {
                    let _ = out.send(Cycle::Failed { stage: "the filter SDOs were refused", error: Some(e) });
                    return Session::Ended;
                }
            }
        }
        Err(e) => {
            let _ = out.send(Cycle::Failed { stage: "no SubDevice found", error: Some(e) });
            return Session::Ended;
        }
    };
    let group = match group.into_op(md).await {
        Ok(g) => g,
        Err(e) => {
            let _ = out.send(Cycle::Failed { stage: "SAFE-OP or OP refused", error: Some(e) });
            return Session::Ended;
        }
    };
    let (group, tare) = match known_tare {
        Some(t) => (group, t),
        None => match tare_at_rest(md, group, out).await {
            Some(gt) => gt,
            None => return Session::Ended,
        },
    };
    let _ = out.try_send(Cycle::Op { vendor: id.0, product: id.1, serial: id.2, rate_hz, tare });
    let mut tick = async_io::Timer::interval(std::time::Duration::from_micros(CYCLE_US));
    let mut not_op = 0u32;
    loop {
        futures_lite::StreamExt::next(&mut tick).await;
        let c = match group.tx_rx(md).await {
            // Every cycle also reads the SubDevice's AL status (ethercrab's state check in the
            // same frame): out of OP for LEFT_OP_CYCLES in a row is a link fault.
            Ok(r) if !r.all_op() => {
                not_op += 1;
                let al_state = r.subdevice_states.first().map_or(0, |s| al_code(*s));
                if not_op >= LEFT_OP_CYCLES {
                    let _ = out.try_send(Cycle::LeftOp { al_state });
                    return Session::LeftOp { tare };
                }
                Cycle::NotOp { al_state }
            }
            Ok(r) => {
                not_op = 0;
                match group.subdevice(md, 0) {
                    Ok(sd) => {
                        let io = sd.io_raw();
                        let i = io.inputs();
                        if i.len() == TXPDO_BYTES {
                            Cycle::Data { reading: Reading::decode(i.try_into().expect("77 bytes")), wkc: r.working_counter, at_ns: omav_runtime::monotonic_ns() }
                        } else {
                            Cycle::Lost(None)
                        }
                    }
                    Err(e) => Cycle::Lost(Some(e)),
                }
            }
            Err(e) => Cycle::Lost(Some(e)),
        };
        // A full queue drops this cycle (the driver's loop is behind); a closed one ends it.
        if let Err(std::sync::mpsc::TrySendError::Disconnected(_)) = out.try_send(c) {
            return Session::Ended;
        }
    }
}

/// A SubDevice group in OP.
type OpGroup<const N: usize, const P: usize> = ethercrab::SubDeviceGroup<N, P, ethercrab::DefaultLock, ethercrab::subdevice_group::Op>;

/// The AL state code (1 INIT, 2 PRE-OP, 4 SAFE-OP, 8 OP) of a SubDevice's status.
fn al_code(s: ethercrab::SubDeviceState) -> u8 {
    use ethercrab::SubDeviceState as S;
    match s {
        S::None => 0,
        S::Init => 1,
        S::PreOp => 2,
        S::Bootstrap => 3,
        S::SafeOp => 4,
        S::Op => 8,
        S::Other(c) => c,
    }
}

/// The tare, as Bota's driver does it: average at rest, back to PRE-OP (config mode), write
/// the offsets (0x8000:01-06, the negated means), back to OP. Returns the group in OP and the
/// offsets written.
async fn tare_at_rest<const N: usize, const P: usize>(md: &MainDevice<'_>, group: OpGroup<N, P>, out: &CycleOut) -> Option<(OpGroup<N, P>, [f32; 6])> {
    // The tare, as Bota's driver does it: average at rest, back to PRE-OP (config mode),
    // write the offsets (0x8000:01–06, the negated means), back to OP.
    let mut sum = [0f64; 6];
    let mut n = 0usize;
    while n < TARE_CYCLES {
        async_io::Timer::after(std::time::Duration::from_micros(CYCLE_US)).await;
        if let (Ok(r), Ok(sd)) = (group.tx_rx(md).await, group.subdevice(md, 0)) {
            let io = sd.io_raw();
            if r.working_counter == EXPECTED_WKC && io.inputs().len() == TXPDO_BYTES {
                let rd = Reading::decode(io.inputs().try_into().expect("77 bytes"));
                if rd.warnings_errors_fatals & VOID != 0 {
                    continue; // no valid measurement yet (or a sensor fault): not for the tare
                }
                for k in 0..3 {
                    sum[k] += rd.force_n[k] as f64;
                    sum[3 + k] += rd.torque_nm[k] as f64;
                }
                n += 1;
            }
        }
    }
    let tare: [f32; 6] = core::array::from_fn(|k| -(sum[k] / n as f64) as f32);
    let group = match group.into_safe_op(md).await {
        Ok(g) => g,
        Err(e) => {
            let _ = out.send(Cycle::Failed { stage: "OP to SAFE-OP for the tare refused", error: Some(e) });
            return None;
        }
    };
    let group = match group.into_pre_op(md).await {
        Ok(g) => g,
        Err(e) => {
            let _ = out.send(Cycle::Failed { stage: "SAFE-OP to PRE-OP for the tare refused", error: Some(e) });
            return None;
        }
    };
    if let Ok(sd) = group.subdevice(md, 0) {
        for (k, v) in tare.iter().enumerate() {
            if let Err(e) = sd.sdo_write(0x8000, k as u8 + 1, *v).await {
                let _ = out.send(Cycle::Failed { stage: "the tare SDOs were refused", error: Some(e) });
                return None;
            }
        }
    }
    let group = match group.into_op(md).await {
        Ok(g) => g,
        Err(e) => {
            let _ = out.send(Cycle::Failed { stage: "back to OP after the tare refused", error: Some(e) });
            return None;
        }
    };
    Some((group, tare))
}
