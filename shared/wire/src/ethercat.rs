//! EtherCAT for the Bota Rokubi FT sensor: the frame codec (Ethernet II, EtherType 0x88A4,
//! the EtherCAT header and its datagrams) and a simulated Rokubi SubDevice that answers them
//! as an ESC would: its register file and process RAM, the station address, the AL state
//! machine, the SII EEPROM interface, sync managers and FMMUs (logical addressing), and CoE
//! SDO over the mailbox for the objects the Bota driver uses. Pure: frames in, frames out;
//! the plant puts it on a raw socket (or a master's in-process PduTx/PduRx).
//!
//! The process data is the Rokubi's 77-byte TxPDO (`TxPdoA` of Bota's driver): status,
//! warnings/errors/fatals, Fx..Mz, the saturation word, accelerometer (g), gyro (deg/s),
//! temperature and an orientation estimate, and a 1-byte RxPDO (a digital output).

/// EtherType of EtherCAT.
pub const ETHERTYPE: u16 = 0x88A4;
/// Ethernet header (destination, source, EtherType).
pub const ETH_HEADER: usize = 14;
/// A datagram's header (command, index, address, length, IRQ) and its working counter.
pub const DATAGRAM_HEADER: usize = 10;
pub const WKC_BYTES: usize = 2;
/// The ESC's address space: registers below 0x1000, process RAM above.
pub const ESC_MEMORY: usize = 0x10000;
/// The Rokubi's identity.
pub const VENDOR_ID: u32 = 0xB07A;
pub const PRODUCT_CODE: u32 = 1;
pub const REVISION: u32 = 0x0001_0000;
/// The TxPDO's size (bytes) and its layout's offsets.
pub const TXPDO_BYTES: usize = 77;
pub const RXPDO_BYTES: usize = 1;

/// Mailbox and process-data sync managers' physical addresses and sizes.
pub const MBX_OUT: u16 = 0x1000;
pub const MBX_IN: u16 = 0x1080;
pub const MBX_SIZE: u16 = 128;
pub const PDO_OUT: u16 = 0x1100;
pub const PDO_IN: u16 = 0x1180;

/// ESC registers used here.
pub mod reg {
    pub const TYPE: u16 = 0x0000;
    pub const FMMU_COUNT: u16 = 0x0004;
    pub const SM_COUNT: u16 = 0x0005;
    pub const RAM_SIZE: u16 = 0x0006;
    pub const FEATURES: u16 = 0x0008;
    pub const STATION_ADDRESS: u16 = 0x0010;
    pub const STATION_ALIAS: u16 = 0x0012;
    pub const DL_STATUS: u16 = 0x0110;
    pub const AL_CONTROL: u16 = 0x0120;
    pub const AL_STATUS: u16 = 0x0130;
    pub const AL_STATUS_CODE: u16 = 0x0134;
    pub const EEPROM_CONFIG: u16 = 0x0500;
    pub const EEPROM_CONTROL: u16 = 0x0502;
    pub const EEPROM_ADDRESS: u16 = 0x0504;
    pub const EEPROM_DATA: u16 = 0x0508;
    pub const FMMU0: u16 = 0x0600;
    pub const SM0: u16 = 0x0800;
}

/// AL states.
pub mod al {
    pub const INIT: u8 = 1;
    pub const PREOP: u8 = 2;
    pub const BOOT: u8 = 3;
    pub const SAFEOP: u8 = 4;
    pub const OP: u8 = 8;
    /// AL status bit: an error is pending (acknowledged by AL control bit 4).
    pub const ERROR: u16 = 0x10;
    /// AL status codes.
    pub const CODE_INVALID_STATE_CHANGE: u16 = 0x0011;
    pub const CODE_BOOTSTRAP_NOT_SUPPORTED: u16 = 0x0013;
    pub const CODE_INVALID_MAILBOX_CONFIG: u16 = 0x0016;
    pub const CODE_INVALID_SM_CONFIG: u16 = 0x0017;
}

/// Datagram commands.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[repr(u8)]
pub enum Command {
    Nop = 0,
    Aprd = 1,
    Apwr = 2,
    Aprw = 3,
    Fprd = 4,
    Fpwr = 5,
    Fprw = 6,
    Brd = 7,
    Bwr = 8,
    Brw = 9,
    Lrd = 10,
    Lwr = 11,
    Lrw = 12,
    Armw = 13,
    Frmw = 14,
}

impl Command {
    pub fn from_u8(c: u8) -> Option<Self> {
        use Command::*;
        Some(match c {
            0 => Nop,
            1 => Aprd,
            2 => Apwr,
            3 => Aprw,
            4 => Fprd,
            5 => Fpwr,
            6 => Fprw,
            7 => Brd,
            8 => Bwr,
            9 => Brw,
            10 => Lrd,
            11 => Lwr,
            12 => Lrw,
            13 => Armw,
            14 => Frmw,
            _ => return None,
        })
    }
}

/// Why a frame is not an EtherCAT frame this SubDevice can answer.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum FrameError {
    /// Shorter than its headers say.
    Truncated { len: usize },
    /// Not EtherType 0x88A4.
    NotEthercat(u16),
    /// The EtherCAT header's type is not 1 (datagrams).
    NotDatagrams(u8),
    /// An unknown command code.
    Command(u8),
}

impl std::fmt::Display for FrameError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            FrameError::Truncated { len } => write!(f, "frame of {len} bytes is shorter than its headers say"),
            FrameError::NotEthercat(t) => write!(f, "EtherType {t:#06x}, not EtherCAT's 0x88a4"),
            FrameError::NotDatagrams(t) => write!(f, "EtherCAT header type {t}, not 1 (datagrams)"),
            FrameError::Command(c) => write!(f, "unknown datagram command {c}"),
        }
    }
}

impl std::error::Error for FrameError {}

/// One datagram's place in a frame.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Datagram {
    pub command: Command,
    pub index: u8,
    /// ADP and ADO (position/node addressing), or the logical address.
    pub address: u32,
    /// Offset of its data in the frame, and the data's length.
    pub data_at: usize,
    pub len: usize,
    pub more_follows: bool,
}

impl Datagram {
    pub fn adp(&self) -> u16 {
        self.address as u16
    }
    pub fn ado(&self) -> u16 {
        (self.address >> 16) as u16
    }
    /// Offset of its working counter in the frame.
    pub fn wkc_at(&self) -> usize {
        self.data_at + self.len
    }
}

/// The datagrams of an Ethernet frame, in order (at most `out.len()`); their count.
pub fn datagrams(frame: &[u8], out: &mut [Option<Datagram>]) -> Result<usize, FrameError> {
    if frame.len() < ETH_HEADER + 2 {
        return Err(FrameError::Truncated { len: frame.len() });
    }
    let et = u16::from_be_bytes([frame[12], frame[13]]);
    if et != ETHERTYPE {
        return Err(FrameError::NotEthercat(et));
    }
    let h = u16::from_le_bytes([frame[14], frame[15]]);
    let kind = (h >> 12) as u8;
    if kind != 1 {
        return Err(FrameError::NotDatagrams(kind));
    }
    let total = (h & 0x07FF) as usize;
    let end = ETH_HEADER + 2 + total;
    if frame.len() < end {
        return Err(FrameError::Truncated { len: frame.len() });
    }
    let mut at = ETH_HEADER + 2;
    let mut n = 0;
    loop {
        if at + DATAGRAM_HEADER + WKC_BYTES > end || n >= out.len() {
            return Err(FrameError::Truncated { len: frame.len() });
        }
        let command = Command::from_u8(frame[at]).ok_or(FrameError::Command(frame[at]))?;
        let address = u32::from_le_bytes([frame[at + 2], frame[at + 3], frame[at + 4], frame[at + 5]]);
        let l = u16::from_le_bytes([frame[at + 6], frame[at + 7]]);
        let len = (l & 0x07FF) as usize;
        let data_at = at + DATAGRAM_HEADER;
        if data_at + len + WKC_BYTES > end {
            return Err(FrameError::Truncated { len: frame.len() });
        }
        let d = Datagram { command, index: frame[at + 1], address, data_at, len, more_follows: l & 0x8000 != 0 };
        out[n] = Some(d);
        n += 1;
        at = data_at + len + WKC_BYTES;
        if !d.more_follows {
            return Ok(n);
        }
    }
}

/// The Rokubi's reading, as its TxPDO carries it.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct Reading {
    pub status: u8,
    /// Bit 0 ADC saturated, 1 accelerometer saturated, 2 gyro saturated, 3 ADC out of sync,
    /// 4 sensing range exceeded, 5 over-temperature warning, 6 supply voltage fatal.
    pub warnings_errors_fatals: u32,
    pub force_n: [f32; 3],
    pub torque_nm: [f32; 3],
    pub force_torque_saturated: u16,
    pub accel_g: [f32; 3],
    pub accel_saturated: u8,
    pub gyro_dps: [f32; 3],
    pub gyro_saturated: u8,
    pub temperature_c: f32,
    pub orientation_xyzw: [f32; 4],
}

impl Reading {
    pub fn encode(&self, out: &mut [u8; TXPDO_BYTES]) {
        let mut at = 0;
        let mut put = |b: &[u8]| {
            out[at..at + b.len()].copy_from_slice(b);
            at += b.len();
        };
        put(&[self.status]);
        put(&self.warnings_errors_fatals.to_le_bytes());
        for v in self.force_n.iter().chain(&self.torque_nm) {
            put(&v.to_le_bytes());
        }
        put(&self.force_torque_saturated.to_le_bytes());
        for v in &self.accel_g {
            put(&v.to_le_bytes());
        }
        put(&[self.accel_saturated]);
        for v in &self.gyro_dps {
            put(&v.to_le_bytes());
        }
        put(&[self.gyro_saturated]);
        put(&self.temperature_c.to_le_bytes());
        for v in &self.orientation_xyzw {
            put(&v.to_le_bytes());
        }
    }

    pub fn decode(b: &[u8; TXPDO_BYTES]) -> Self {
        let f = |i: usize| f32::from_le_bytes([b[i], b[i + 1], b[i + 2], b[i + 3]]);
        Reading {
            status: b[0],
            warnings_errors_fatals: u32::from_le_bytes([b[1], b[2], b[3], b[4]]),
            force_n: [f(5), f(9), f(13)],
            torque_nm: [f(17), f(21), f(25)],
            force_torque_saturated: u16::from_le_bytes([b[29], b[30]]),
            accel_g: [f(31), f(35), f(39)],
            accel_saturated: b[43],
            gyro_dps: [f(44), f(48), f(52)],
            gyro_saturated: b[56],
            temperature_c: f(57),
            orientation_xyzw: [f(61), f(65), f(69), f(73)],
        }
    }
}

/// What the SubDevice has seen and done.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct SubDeviceStats {
    pub frames: u64,
    pub datagrams: u64,
    /// Frames it could not parse (not counted in `frames`).
    pub bad_frames: u64,
    pub logical_cycles: u64,
    pub sdo_requests: u64,
    pub sdo_aborts: u64,
    pub eeprom_reads: u64,
    pub al_transitions: u64,
    pub al_errors: u64,
}

/// The configuration the master can set by SDO (Bota's objects).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Config {
    /// 0x8000:01–06, added to the reading (the tare).
    pub offsets: [f32; 6],
    /// 0x8006:01–04: sinc filter size, FIR disable, fast enable, CHOP enable.
    pub sinc: u16,
    pub fir_disable: u8,
    pub fast: u8,
    pub chop: u8,
    /// 0x8004, 0x8005, 0x8007, 0x8008: accelerometer and gyro ranges and filters.
    pub accel_range: u8,
    pub gyro_range: u8,
    pub accel_filter: u8,
    pub gyro_filter: u8,
    /// 0x8010:01–06: calibration active, temperature compensation, IMU active, coordinate
    /// system, inertia compensation, orientation estimation.
    pub sensor: [u8; 6],
    /// 0x8011:00, read only: the output rate (Hz).
    pub rate_hz: i16,
    /// 0x8030:01: the last command (1 = save), 0x8030:02 its status (0 = done).
    pub command: u8,
    pub saves: u32,
}

impl Default for Config {
    fn default() -> Self {
        // Bota's shipped defaults (rokubimini_sensor.yaml).
        Self {
            offsets: [0.0; 6],
            sinc: 512,
            fir_disable: 1,
            fast: 0,
            chop: 0,
            accel_range: 3,
            gyro_range: 3,
            accel_filter: 1,
            gyro_filter: 3,
            sensor: [1, 0, 1, 0, 0, 0],
            rate_hz: 1000,
            command: 0,
            saves: 0,
        }
    }
}

/// The TxPDO's mapping (0x1A00): object 0x6000, sub-indices 1–22, bit lengths.
const TXPDO_MAP: [(u8, u8, u8); 22] = [
    (1, 0x05, 8),   // status
    (2, 0x07, 32),  // warnings, errors, fatals
    (3, 0x08, 32),  // Fx
    (4, 0x08, 32),  // Fy
    (5, 0x08, 32),  // Fz
    (6, 0x08, 32),  // Mx
    (7, 0x08, 32),  // My
    (8, 0x08, 32),  // Mz
    (9, 0x06, 16),  // force-torque saturated
    (10, 0x08, 32), // accel x
    (11, 0x08, 32),
    (12, 0x08, 32),
    (13, 0x05, 8),  // accel saturated
    (14, 0x08, 32), // gyro x
    (15, 0x08, 32),
    (16, 0x08, 32),
    (17, 0x05, 8),  // gyro saturated
    (18, 0x08, 32), // temperature
    (19, 0x08, 32), // orientation x
    (20, 0x08, 32),
    (21, 0x08, 32),
    (22, 0x08, 32),
];

/// SDO abort codes.
pub mod abort {
    pub const TOGGLE: u32 = 0x0503_0000;
    pub const UNSUPPORTED: u32 = 0x0601_0000;
    pub const READ_ONLY: u32 = 0x0601_0002;
    pub const NO_OBJECT: u32 = 0x0602_0000;
    pub const LENGTH: u32 = 0x0607_0010;
    pub const NO_SUBINDEX: u32 = 0x0609_0011;
    pub const STATE: u32 = 0x0800_0022;
}

/// The simulated Rokubi: an ESC's memory, its SII EEPROM and its object dictionary.
pub struct SubDevice {
    mem: Vec<u8>,
    eeprom: Vec<u16>,
    pub serial: u32,
    pub config: Config,
    pub stats: SubDeviceStats,
    mbx_counter: u8,
    datagrams: [Option<Datagram>; 32],
}

fn wr16(m: &mut [u8], at: u16, v: u16) {
    m[at as usize..at as usize + 2].copy_from_slice(&v.to_le_bytes());
}
fn rd16(m: &[u8], at: u16) -> u16 {
    u16::from_le_bytes([m[at as usize], m[at as usize + 1]])
}

/// CRC-8 of the SII's first 14 bytes (polynomial 0x07, initial 0xFF), its word 7.
fn sii_crc(bytes: &[u8]) -> u8 {
    let mut crc = 0xFFu8;
    for b in bytes {
        crc ^= b;
        for _ in 0..8 {
            crc = if crc & 0x80 != 0 { (crc << 1) ^ 0x07 } else { crc << 1 };
        }
    }
    crc
}

/// The SII EEPROM image (words): identity, mailbox, and the categories strings, general,
/// FMMU, sync managers, TxPDO and RxPDO.
fn sii(serial: u32) -> Vec<u16> {
    let mut b = vec![0u8; 0x80];
    // Word 0x00..0x06: PDI control and configuration (none: no PDI), alias 0.
    let crc = sii_crc(&b[..14]);
    b[14] = crc;
    let put32 = |b: &mut Vec<u8>, word: usize, v: u32| b[word * 2..word * 2 + 4].copy_from_slice(&v.to_le_bytes());
    put32(&mut b, 0x08, VENDOR_ID);
    put32(&mut b, 0x0A, PRODUCT_CODE);
    put32(&mut b, 0x0C, REVISION);
    put32(&mut b, 0x0E, serial);
    let put16 = |b: &mut Vec<u8>, word: usize, v: u16| b[word * 2..word * 2 + 2].copy_from_slice(&v.to_le_bytes());
    put16(&mut b, 0x18, MBX_OUT);
    put16(&mut b, 0x19, MBX_SIZE);
    put16(&mut b, 0x1A, MBX_IN);
    put16(&mut b, 0x1B, MBX_SIZE);
    put16(&mut b, 0x1C, 0x0004); // mailbox protocols: CoE
    put16(&mut b, 0x3E, 1); // EEPROM size: (1 + 1) KiBit
    put16(&mut b, 0x3F, 1); // version
    let cat = |b: &mut Vec<u8>, kind: u16, mut data: Vec<u8>| {
        if data.len() % 2 == 1 {
            data.push(0);
        }
        b.extend_from_slice(&kind.to_le_bytes());
        b.extend_from_slice(&((data.len() / 2) as u16).to_le_bytes());
        b.extend_from_slice(&data);
    };
    // Strings: 1 the name, 2 the order code.
    let mut s = vec![2u8];
    for t in ["Rokubi", "BFT-ROKS-ECAT-M8"] {
        s.push(t.len() as u8);
        s.extend_from_slice(t.as_bytes());
    }
    cat(&mut b, 10, s);
    // General: order string 2, name string 1, CoE with SDO (bit 0) and SDO info (bit 1).
    let mut g = vec![0u8; 32];
    g[2] = 2;
    g[3] = 1;
    g[5] = 0x03;
    cat(&mut b, 30, g);
    // FMMUs: 0 outputs, 1 inputs, 2 mailbox status.
    cat(&mut b, 40, vec![1, 2, 3, 0xFF]);
    // Sync managers: start, length, control, status, enable, type.
    let mut sm = Vec::new();
    for (start, len, ctrl, kind) in [(MBX_OUT, MBX_SIZE, 0x26u8, 1u8), (MBX_IN, MBX_SIZE, 0x22, 2), (PDO_OUT, RXPDO_BYTES as u16, 0x64, 3), (PDO_IN, TXPDO_BYTES as u16, 0x20, 4)] {
        sm.extend_from_slice(&start.to_le_bytes());
        sm.extend_from_slice(&len.to_le_bytes());
        sm.extend_from_slice(&[ctrl, 0, 1, kind]);
    }
    cat(&mut b, 41, sm);
    // TxPDO 0x1A00 on SM3.
    let mut tx = Vec::new();
    tx.extend_from_slice(&0x1A00u16.to_le_bytes());
    tx.extend_from_slice(&[TXPDO_MAP.len() as u8, 3, 0, 0, 0, 0]);
    for (sub, dtype, bits) in TXPDO_MAP {
        tx.extend_from_slice(&0x6000u16.to_le_bytes());
        tx.extend_from_slice(&[sub, 0, dtype, bits, 0, 0]);
    }
    cat(&mut b, 50, tx);
    // RxPDO 0x1600 on SM2: the digital output.
    let mut rx = Vec::new();
    rx.extend_from_slice(&0x1600u16.to_le_bytes());
    rx.extend_from_slice(&[1, 2, 0, 0, 0, 0]);
    rx.extend_from_slice(&0x7000u16.to_le_bytes());
    rx.extend_from_slice(&[1, 0, 0x05, 8, 0, 0]);
    cat(&mut b, 51, rx);
    b.extend_from_slice(&[0xFF, 0xFF]);
    while b.len() < 512 {
        b.push(0xFF);
    }
    b.chunks(2).map(|c| u16::from_le_bytes([c[0], c[1]])).collect()
}

impl SubDevice {
    /// A Rokubi in INIT, with Bota's default configuration.
    pub fn new(serial: u32) -> Self {
        let mut mem = vec![0u8; ESC_MEMORY];
        mem[reg::TYPE as usize] = 0x11; // an ET1100-like ESC
        mem[reg::FMMU_COUNT as usize] = 3;
        mem[reg::SM_COUNT as usize] = 4;
        mem[reg::RAM_SIZE as usize] = 8;
        wr16(&mut mem, reg::FEATURES, 0); // no distributed clocks
        wr16(&mut mem, reg::DL_STATUS, 0x0210); // port 0: link up, communication established
        wr16(&mut mem, reg::AL_STATUS, al::INIT as u16);
        wr16(&mut mem, reg::EEPROM_CONTROL, 0x0040); // 8-byte reads
        let mut s = Self { mem, eeprom: sii(serial), serial, config: Config::default(), stats: SubDeviceStats::default(), mbx_counter: 0, datagrams: [None; 32] };
        // Until the first sample, the TxPDO says "ADC out of sync" (bit 3): there is no
        // measurement yet, as at a real sensor's power-up.
        s.set_reading(&Reading { warnings_errors_fatals: 1 << 3, ..Default::default() });
        s
    }

    pub fn state(&self) -> u8 {
        (rd16(&self.mem, reg::AL_STATUS) & 0x0F) as u8
    }

    pub fn station_address(&self) -> u16 {
        rd16(&self.mem, reg::STATION_ADDRESS)
    }

    /// The sensor's new reading: the offsets (the tare) are added, as the Rokubi does, and it
    /// goes to the input sync manager's buffer for the next logical read.
    pub fn set_reading(&mut self, r: &Reading) {
        let mut r = *r;
        for i in 0..3 {
            r.force_n[i] += self.config.offsets[i];
            r.torque_nm[i] += self.config.offsets[3 + i];
        }
        let mut buf = [0u8; TXPDO_BYTES];
        r.encode(&mut buf);
        self.mem[PDO_IN as usize..PDO_IN as usize + TXPDO_BYTES].copy_from_slice(&buf);
    }

    /// The output the master wrote (the RxPDO's digital output).
    pub fn output(&self) -> u8 {
        self.mem[PDO_OUT as usize]
    }

    /// Answers an Ethernet frame in place, as the frame passes through the ESC: every
    /// datagram addressed to it is read or written and its working counter raised, the
    /// position of auto-increment datagrams is incremented, and the source MAC marked (the
    /// master ignores frames with its own source). Err: not a frame for it (counted).
    pub fn process(&mut self, frame: &mut [u8]) -> Result<(), FrameError> {
        let mut list = self.datagrams;
        let n = match datagrams(frame, &mut list) {
            Ok(n) => n,
            Err(e) => {
                self.stats.bad_frames += 1;
                return Err(e);
            }
        };
        self.stats.frames += 1;
        for d in list.iter().take(n).flatten() {
            self.stats.datagrams += 1;
            let wkc = self.datagram(d, frame);
            let at = d.wkc_at();
            let old = u16::from_le_bytes([frame[at], frame[at + 1]]);
            frame[at..at + 2].copy_from_slice(&old.wrapping_add(wkc).to_le_bytes());
        }
        frame[6] |= 0x02;
        Ok(())
    }

    /// One datagram; returns what it adds to the working counter.
    fn datagram(&mut self, d: &Datagram, frame: &mut [u8]) -> u16 {
        use Command::*;
        let (adp, ado) = (d.adp(), d.ado());
        let here = match d.command {
            Aprd | Apwr | Aprw | Armw => adp == 0,
            Fprd | Fpwr | Fprw | Frmw => adp == self.station_address(),
            Brd | Bwr | Brw => true,
            _ => false,
        };
        // Position addressing counts down the ring: each ESC increments the position.
        if matches!(d.command, Aprd | Apwr | Aprw | Armw | Brd | Bwr | Brw) {
            let p = adp.wrapping_add(1).to_le_bytes();
            frame[d.data_at - 8..d.data_at - 6].copy_from_slice(&p);
        }
        let data = d.data_at..d.data_at + d.len;
        match d.command {
            Nop => 0,
            Aprd | Fprd | Brd if here => {
                self.read(ado, &mut frame[data], d.command == Brd);
                1
            }
            Apwr | Fpwr | Bwr if here => {
                let bytes: [u8; 2048] = copy_in(&frame[data.clone()]);
                self.write(ado, &bytes[..d.len]);
                1
            }
            Aprw | Fprw | Brw if here => {
                let bytes: [u8; 2048] = copy_in(&frame[data.clone()]);
                self.read(ado, &mut frame[data], false);
                self.write(ado, &bytes[..d.len]);
                3
            }
            Armw | Frmw if here => {
                self.read(ado, &mut frame[data], false);
                1
            }
            Armw | Frmw => {
                let bytes: [u8; 2048] = copy_in(&frame[data.clone()]);
                self.write(ado, &bytes[..d.len]);
                1
            }
            Lrd | Lwr | Lrw => self.logical(d, frame),
            _ => 0,
        }
    }

    fn read(&mut self, ado: u16, out: &mut [u8], or: bool) {
        let start = ado as usize;
        let end = (start + out.len()).min(ESC_MEMORY);
        for (i, b) in out.iter_mut().enumerate().take(end - start) {
            let v = self.mem[start + i];
            *b = if or { *b | v } else { v };
        }
        // Reading the input mailbox to its last byte empties it.
        let last = (MBX_IN + MBX_SIZE - 1) as usize;
        if start <= last && last < end {
            self.mem[(reg::SM0 + 8 + 5) as usize] &= !0x08;
        }
    }

    /// A write to the ESC's memory, with the side effects of the registers it covers.
    fn write(&mut self, ado: u16, bytes: &[u8]) {
        let start = ado as usize;
        let end = (start + bytes.len()).min(ESC_MEMORY);
        // What the master may not write: the ESC's identity, DL and AL status, the EEPROM's
        // data, the sync managers' status bytes.
        let mut keep = [0u8; 0x20];
        keep.copy_from_slice(&self.mem[0..0x20]);
        let keep_dl = rd16(&self.mem, reg::DL_STATUS);
        let keep_al = [rd16(&self.mem, reg::AL_STATUS), rd16(&self.mem, reg::AL_STATUS_CODE)];
        let mut keep_ee = [0u8; 8];
        keep_ee.copy_from_slice(&self.mem[reg::EEPROM_DATA as usize..reg::EEPROM_DATA as usize + 8]);
        let keep_sm: [u8; 4] = core::array::from_fn(|i| self.mem[(reg::SM0 + 8 * i as u16 + 5) as usize]);
        self.mem[start..end].copy_from_slice(&bytes[..end - start]);
        let station = [self.mem[0x10], self.mem[0x11], self.mem[0x12], self.mem[0x13]];
        self.mem[0..0x20].copy_from_slice(&keep);
        self.mem[0x10..0x14].copy_from_slice(&station);
        wr16(&mut self.mem, reg::DL_STATUS, keep_dl);
        wr16(&mut self.mem, reg::AL_STATUS, keep_al[0]);
        wr16(&mut self.mem, reg::AL_STATUS_CODE, keep_al[1]);
        self.mem[reg::EEPROM_DATA as usize..reg::EEPROM_DATA as usize + 8].copy_from_slice(&keep_ee);
        for (i, v) in keep_sm.iter().enumerate() {
            self.mem[(reg::SM0 + 8 * i as u16 + 5) as usize] = *v;
        }
        let covers = |a: u16| start <= a as usize && (a as usize) < end;
        if covers(reg::AL_CONTROL) {
            self.al_request(rd16(&self.mem, reg::AL_CONTROL));
        }
        if covers(reg::EEPROM_CONTROL + 1) {
            self.eeprom_command();
        }
        let mbx_last = MBX_OUT + MBX_SIZE - 1;
        if covers(mbx_last) && self.state() != al::INIT {
            self.mailbox();
        }
    }

    fn sm(&self, i: u16) -> (u16, u16, bool) {
        let at = reg::SM0 + 8 * i;
        (rd16(&self.mem, at), rd16(&self.mem, at + 2), self.mem[(at + 6) as usize] & 1 != 0)
    }

    fn al_request(&mut self, ctrl: u16) {
        let want = (ctrl & 0x0F) as u8;
        let status = rd16(&self.mem, reg::AL_STATUS);
        let now = (status & 0x0F) as u8;
        let mut error = status & al::ERROR != 0;
        if error && ctrl & 0x10 == 0 && want != al::INIT {
            return; // an error stands until acknowledged (or INIT is asked)
        }
        error = false;
        let fail = |s: &mut Self, code: u16| {
            wr16(&mut s.mem, reg::AL_STATUS, now as u16 | al::ERROR);
            wr16(&mut s.mem, reg::AL_STATUS_CODE, code);
            s.stats.al_errors += 1;
        };
        let next = match (now, want) {
            (_, al::INIT) => Some(al::INIT),
            (_, al::BOOT) => {
                fail(self, al::CODE_BOOTSTRAP_NOT_SUPPORTED);
                return;
            }
            (al::INIT | al::PREOP, al::PREOP) => {
                let (s0, l0, e0) = self.sm(0);
                let (s1, l1, e1) = self.sm(1);
                if !(s0 == MBX_OUT && l0 == MBX_SIZE && e0 && s1 == MBX_IN && l1 == MBX_SIZE && e1) {
                    fail(self, al::CODE_INVALID_MAILBOX_CONFIG);
                    return;
                }
                Some(al::PREOP)
            }
            (al::PREOP | al::SAFEOP | al::OP, al::SAFEOP) => {
                let (s3, l3, e3) = self.sm(3);
                let (s2, l2, _) = self.sm(2);
                if !(s3 == PDO_IN && l3 as usize == TXPDO_BYTES && e3 && (l2 == 0 || (s2 == PDO_OUT && l2 as usize == RXPDO_BYTES))) {
                    fail(self, al::CODE_INVALID_SM_CONFIG);
                    return;
                }
                Some(al::SAFEOP)
            }
            (al::SAFEOP | al::OP, al::OP) => Some(al::OP),
            (al::SAFEOP | al::OP, al::PREOP) => Some(al::PREOP),
            _ => None,
        };
        match next {
            Some(s) => {
                if s != now {
                    self.stats.al_transitions += 1;
                }
                wr16(&mut self.mem, reg::AL_STATUS, s as u16 | if error { al::ERROR } else { 0 });
                wr16(&mut self.mem, reg::AL_STATUS_CODE, 0);
            }
            None => fail(self, al::CODE_INVALID_STATE_CHANGE),
        }
    }

    fn eeprom_command(&mut self) {
        let ctrl = rd16(&self.mem, reg::EEPROM_CONTROL);
        if (ctrl >> 8) & 0x07 == 1 {
            let word = u32::from_le_bytes([self.mem[0x504], self.mem[0x505], self.mem[0x506], self.mem[0x507]]) as usize;
            for i in 0..4 {
                let w = self.eeprom.get(word + i).copied().unwrap_or(0xFFFF);
                wr16(&mut self.mem, reg::EEPROM_DATA + 2 * i as u16, w);
            }
            self.stats.eeprom_reads += 1;
        }
        // Done at once: not busy, no error, 8-byte reads.
        wr16(&mut self.mem, reg::EEPROM_CONTROL, 0x0040);
    }

    /// A CoE request in the output mailbox: answer it in the input mailbox.
    fn mailbox(&mut self) {
        let m = &self.mem[MBX_OUT as usize..(MBX_OUT + MBX_SIZE) as usize];
        let len = u16::from_le_bytes([m[0], m[1]]) as usize;
        let kind = m[5] & 0x0F;
        let counter = (m[5] >> 4) & 0x07;
        if kind != 3 || len < 10 || len + 6 > MBX_SIZE as usize {
            return; // not CoE, or not an SDO: nothing to answer
        }
        let service = m[7] >> 4;
        let (cmd, index, sub) = (m[8], u16::from_le_bytes([m[9], m[10]]), m[11]);
        let mut data = [0u8; 4];
        data.copy_from_slice(&m[12..16]);
        let extra: [u8; 96] = core::array::from_fn(|i| m.get(16 + i).copied().unwrap_or(0));
        if service != 2 {
            return;
        }
        self.stats.sdo_requests += 1;
        let mut resp = [0u8; 128];
        let resp_len = match cmd >> 5 {
            2 => self.sdo_upload(index, sub, &mut resp),
            1 => {
                let n = if cmd & 0x02 != 0 {
                    if cmd & 0x01 != 0 {
                        4 - ((cmd >> 2) & 0x03) as usize
                    } else {
                        4
                    }
                } else {
                    u32::from_le_bytes(data) as usize
                };
                let mut value = [0u8; 96];
                let n = n.min(96);
                value[..n].copy_from_slice(if cmd & 0x02 != 0 { &data[..n.min(4)] } else { &extra[..n] });
                self.sdo_download(index, sub, &value[..n], &mut resp)
            }
            _ => sdo_abort(index, sub, abort::UNSUPPORTED, &mut resp),
        };
        if resp[0] == 0x80 {
            self.stats.sdo_aborts += 1;
        }
        // Mailbox header, CoE header (SDO response), then the SDO.
        self.mbx_counter = if counter == 0 { self.mbx_counter % 7 + 1 } else { counter };
        let out = &mut self.mem[MBX_IN as usize..(MBX_IN + MBX_SIZE) as usize];
        out.fill(0);
        out[0..2].copy_from_slice(&((2 + resp_len) as u16).to_le_bytes());
        out[5] = 3 | (self.mbx_counter << 4);
        out[6..8].copy_from_slice(&(3u16 << 12).to_le_bytes());
        out[8..8 + resp_len].copy_from_slice(&resp[..resp_len]);
        self.mem[(reg::SM0 + 8 + 5) as usize] |= 0x08;
    }

    /// The value of an object, little-endian, and whether the master may write it.
    fn object(&self, index: u16, sub: u8, out: &mut [u8; 64]) -> Result<(usize, bool), u32> {
        let c = &self.config;
        let mut n = 0;
        let mut put = |b: &[u8]| {
            out[n..n + b.len()].copy_from_slice(b);
            n += b.len();
        };
        let rw = match (index, sub) {
            (0x1000, 0) => {
                put(&0u32.to_le_bytes());
                false
            }
            (0x1018, 0) => {
                put(&[4]);
                false
            }
            (0x1018, 1..=4) => {
                put(&[VENDOR_ID, PRODUCT_CODE, REVISION, self.serial][sub as usize - 1].to_le_bytes());
                false
            }
            (0x1C00, 0) => {
                put(&[4]);
                false
            }
            (0x1C00, 1..=4) => {
                put(&[sub]);
                false
            }
            (0x1C12, 0) | (0x1C13, 0) | (0x1600, 0) => {
                put(&[1]);
                false
            }
            (0x1C12, 1) => {
                put(&0x1600u16.to_le_bytes());
                false
            }
            (0x1C13, 1) => {
                put(&0x1A00u16.to_le_bytes());
                false
            }
            (0x1600, 1) => {
                put(&0x7000_0108u32.to_le_bytes());
                false
            }
            (0x1A00, 0) => {
                put(&[TXPDO_MAP.len() as u8]);
                false
            }
            (0x1A00, s @ 1..=22) => {
                let (sub6000, _, bits) = TXPDO_MAP[s as usize - 1];
                put(&((0x6000u32 << 16) | ((sub6000 as u32) << 8) | bits as u32).to_le_bytes());
                false
            }
            (0x8000, 0) | (0x8010, 0) => {
                put(&[6]);
                false
            }
            (0x8000, s @ 1..=6) => {
                put(&c.offsets[s as usize - 1].to_le_bytes());
                true
            }
            (0x8006, 0) => {
                put(&[4]);
                false
            }
            (0x8006, 1) => {
                put(&c.sinc.to_le_bytes());
                true
            }
            (0x8006, 2) => {
                put(&[c.fir_disable]);
                true
            }
            (0x8006, 3) => {
                put(&[c.fast]);
                true
            }
            (0x8006, 4) => {
                put(&[c.chop]);
                true
            }
            (0x8004, 0) => {
                put(&[c.accel_range]);
                true
            }
            (0x8005, 0) => {
                put(&[c.gyro_range]);
                true
            }
            (0x8007, 0) => {
                put(&[c.accel_filter]);
                true
            }
            (0x8008, 0) => {
                put(&[c.gyro_filter]);
                true
            }
            (0x8010, s @ 1..=6) => {
                put(&[c.sensor[s as usize - 1]]);
                true
            }
            (0x8011, 0) => {
                put(&c.rate_hz.to_le_bytes());
                false
            }
            (0x8030, 0) => {
                put(&[2]);
                false
            }
            (0x8030, 1) => {
                put(&[c.command]);
                true
            }
            (0x8030, 2) => {
                put(&[0]);
                false
            }
            (0x1000 | 0x1018 | 0x1C00 | 0x1C12 | 0x1C13 | 0x1600 | 0x1A00 | 0x8000 | 0x8004..=0x8008 | 0x8010 | 0x8011 | 0x8030, _) => return Err(abort::NO_SUBINDEX),
            _ => return Err(abort::NO_OBJECT),
        };
        Ok((n, rw))
    }

    fn sdo_upload(&self, index: u16, sub: u8, resp: &mut [u8; 128]) -> usize {
        let mut v = [0u8; 64];
        match self.object(index, sub, &mut v) {
            Err(code) => sdo_abort(index, sub, code, resp),
            Ok((n, _)) => {
                resp[1..3].copy_from_slice(&index.to_le_bytes());
                resp[3] = sub;
                // Expedited, size indicated: 0x4F, 0x4B, 0x47, 0x43 for 1–4 bytes.
                resp[0] = 0x43 | (((4 - n) as u8) << 2);
                resp[4..4 + n].copy_from_slice(&v[..n]);
                8
            }
        }
    }

    fn sdo_download(&mut self, index: u16, sub: u8, value: &[u8], resp: &mut [u8; 128]) -> usize {
        let mut v = [0u8; 64];
        let (n, rw) = match self.object(index, sub, &mut v) {
            Err(code) => return sdo_abort(index, sub, code, resp),
            Ok(x) => x,
        };
        if !rw {
            return sdo_abort(index, sub, abort::READ_ONLY, resp);
        }
        if value.len() != n {
            return sdo_abort(index, sub, abort::LENGTH, resp);
        }
        let u8v = value[0];
        let c = &mut self.config;
        match (index, sub) {
            (0x8000, s) => c.offsets[s as usize - 1] = f32::from_le_bytes([value[0], value[1], value[2], value[3]]),
            (0x8006, 1) => c.sinc = u16::from_le_bytes([value[0], value[1]]),
            (0x8006, 2) => c.fir_disable = u8v,
            (0x8006, 3) => c.fast = u8v,
            (0x8006, 4) => c.chop = u8v,
            (0x8004, _) => c.accel_range = u8v,
            (0x8005, _) => c.gyro_range = u8v,
            (0x8007, _) => c.accel_filter = u8v,
            (0x8008, _) => c.gyro_filter = u8v,
            (0x8010, s) => c.sensor[s as usize - 1] = u8v,
            (0x8030, 1) => {
                c.command = u8v;
                if u8v == 1 {
                    c.saves += 1;
                }
            }
            _ => return sdo_abort(index, sub, abort::READ_ONLY, resp),
        }
        resp[0] = 0x60;
        resp[1..3].copy_from_slice(&index.to_le_bytes());
        resp[3] = sub;
        8
    }

    /// Logical datagrams through the FMMUs: inputs read in SAFE-OP and OP, outputs written in
    /// OP. Returns the working counter's increment (read 1, write 2).
    fn logical(&mut self, d: &Datagram, frame: &mut [u8]) -> u16 {
        let state = self.state();
        let (lo, hi) = (d.address as u64, d.address as u64 + d.len as u64);
        let (mut read, mut wrote) = (false, false);
        for i in 0..3u16 {
            let at = (reg::FMMU0 + 16 * i) as usize;
            let f = &self.mem[at..at + 16];
            if f[12] & 1 == 0 {
                continue;
            }
            let start = u32::from_le_bytes([f[0], f[1], f[2], f[3]]) as u64;
            let len = u16::from_le_bytes([f[4], f[5]]) as u64;
            let phys = u16::from_le_bytes([f[8], f[9]]) as usize;
            let kind = f[11];
            let (a, b) = (lo.max(start), hi.min(start + len));
            if a >= b {
                continue;
            }
            let (frame_at, mem_at, n) = (d.data_at + (a - lo) as usize, phys + (a - start) as usize, (b - a) as usize);
            if mem_at + n > ESC_MEMORY {
                continue;
            }
            let reads = matches!(d.command, Command::Lrd | Command::Lrw);
            let writes = matches!(d.command, Command::Lwr | Command::Lrw);
            if kind & 1 != 0 && reads && (state == al::SAFEOP || state == al::OP) {
                frame[frame_at..frame_at + n].copy_from_slice(&self.mem[mem_at..mem_at + n]);
                read = true;
            }
            if kind & 2 != 0 && writes && state == al::OP {
                let bytes: [u8; 2048] = copy_in(&frame[frame_at..frame_at + n]);
                self.mem[mem_at..mem_at + n].copy_from_slice(&bytes[..n]);
                wrote = true;
            }
        }
        if read || wrote {
            self.stats.logical_cycles += 1;
        }
        read as u16 + 2 * wrote as u16
    }
}

fn copy_in<const N: usize>(src: &[u8]) -> [u8; N] {
    let mut b = [0u8; N];
    let n = src.len().min(N);
    b[..n].copy_from_slice(&src[..n]);
    b
}

fn sdo_abort(index: u16, sub: u8, code: u32, resp: &mut [u8; 128]) -> usize {
    resp[0] = 0x80;
    resp[1..3].copy_from_slice(&index.to_le_bytes());
    resp[3] = sub;
    resp[4..8].copy_from_slice(&code.to_le_bytes());
    8
}

/// Builds EtherCAT frames (for the drivers' tests, the fuzz seeds and the plant's tools): one
/// Ethernet frame from the master's MAC with the datagrams pushed.
#[derive(Debug, Clone, Default)]
pub struct FrameBuilder {
    pub bytes: Vec<u8>,
    last_header: Option<usize>,
}

impl FrameBuilder {
    pub fn new() -> Self {
        let mut bytes = vec![0xFF; 6];
        bytes.extend_from_slice(&[0x10; 6]);
        bytes.extend_from_slice(&ETHERTYPE.to_be_bytes());
        bytes.extend_from_slice(&[0, 0]);
        Self { bytes, last_header: None }
    }

    /// Appends a datagram; returns the offset of its data.
    pub fn push(&mut self, command: Command, index: u8, address: u32, data: &[u8]) -> usize {
        if let Some(h) = self.last_header {
            self.bytes[h + 7] |= 0x80; // the previous one: more follows
        }
        let at = self.bytes.len();
        self.bytes.push(command as u8);
        self.bytes.push(index);
        self.bytes.extend_from_slice(&address.to_le_bytes());
        self.bytes.extend_from_slice(&(data.len() as u16).to_le_bytes());
        self.bytes.extend_from_slice(&[0, 0]);
        self.bytes.extend_from_slice(data);
        self.bytes.extend_from_slice(&[0, 0]);
        self.last_header = Some(at);
        let total = (self.bytes.len() - ETH_HEADER - 2) as u16;
        self.bytes[14..16].copy_from_slice(&(total | 0x1000).to_le_bytes());
        at + DATAGRAM_HEADER
    }
}

/// Node address (ADP) and register (ADO) as a datagram address.
pub fn node(adp: u16, ado: u16) -> u32 {
    adp as u32 | (ado as u32) << 16
}

#[cfg(test)]
mod tests {
    use super::*;

    /// One datagram through the SubDevice: (its data, its working counter).
    fn one(s: &mut SubDevice, c: Command, address: u32, data: &[u8]) -> (Vec<u8>, u16) {
        let mut f = FrameBuilder::new();
        let at = f.push(c, 0, address, data);
        s.process(&mut f.bytes).unwrap();
        let d = f.bytes[at..at + data.len()].to_vec();
        let w = u16::from_le_bytes([f.bytes[at + data.len()], f.bytes[at + data.len() + 1]]);
        (d, w)
    }

    fn eeprom_u32(s: &mut SubDevice, word: u16) -> u32 {
        let a = node(0x1000, reg::EEPROM_CONTROL);
        let mut cmd = vec![0x00, 0x01];
        cmd.extend_from_slice(&(word as u32).to_le_bytes());
        assert_eq!(one(s, Command::Fpwr, a, &cmd).1, 1);
        let (d, _) = one(s, Command::Fprd, node(0x1000, reg::EEPROM_DATA), &[0; 4]);
        u32::from_le_bytes([d[0], d[1], d[2], d[3]])
    }

    fn sm(start: u16, len: u16, ctrl: u8) -> [u8; 8] {
        let mut b = [0u8; 8];
        b[0..2].copy_from_slice(&start.to_le_bytes());
        b[2..4].copy_from_slice(&len.to_le_bytes());
        b[4] = ctrl;
        b[6] = 1;
        b
    }

    fn al(s: &mut SubDevice, state: u8) -> u16 {
        one(s, Command::Fpwr, node(0x1000, reg::AL_CONTROL), &[state, 0]);
        let (d, _) = one(s, Command::Fprd, node(0x1000, reg::AL_STATUS), &[0; 2]);
        u16::from_le_bytes([d[0], d[1]])
    }

    /// An SDO upload through the mailbox: the response's bytes after the CoE header.
    fn sdo(s: &mut SubDevice, req: [u8; 8]) -> Vec<u8> {
        let mut m = vec![0u8; MBX_SIZE as usize];
        m[0..2].copy_from_slice(&10u16.to_le_bytes());
        m[5] = 3 | (1 << 4);
        m[6..8].copy_from_slice(&(2u16 << 12).to_le_bytes());
        m[8..16].copy_from_slice(&req);
        assert_eq!(one(s, Command::Fpwr, node(0x1000, MBX_OUT), &m).1, 1);
        let (st, _) = one(s, Command::Fprd, node(0x1000, reg::SM0 + 8 + 5), &[0]);
        assert_eq!(st[0] & 0x08, 0x08, "the answer is in the input mailbox");
        let (r, _) = one(s, Command::Fprd, node(0x1000, MBX_IN), &[0; MBX_SIZE as usize]);
        let (st, _) = one(s, Command::Fprd, node(0x1000, reg::SM0 + 8 + 5), &[0]);
        assert_eq!(st[0] & 0x08, 0, "reading it empties the mailbox");
        assert_eq!(r[5] & 0x0F, 3);
        assert_eq!(u16::from_le_bytes([r[6], r[7]]) >> 12, 3, "an SDO response");
        r[8..16].to_vec()
    }

    #[test]
    fn discovery_eeprom_states_sdo_and_process_data_as_a_master_sees_them() {
        let mut s = SubDevice::new(4711);
        // Count (BRD), then give it station address 0x1000 by position.
        assert_eq!(one(&mut s, Command::Brd, 0, &[0; 2]).1, 1);
        assert_eq!(one(&mut s, Command::Apwr, node(0, reg::STATION_ADDRESS), &0x1000u16.to_le_bytes()).1, 1);
        assert_eq!(s.station_address(), 0x1000);
        // Position 1 (the next device's) is not this one.
        assert_eq!(one(&mut s, Command::Aprd, node(0xFFFF, reg::TYPE), &[0]).1, 0);
        assert_eq!(eeprom_u32(&mut s, 0x08), VENDOR_ID);
        assert_eq!(eeprom_u32(&mut s, 0x0A), PRODUCT_CODE);
        assert_eq!(eeprom_u32(&mut s, 0x0E), 4711);
        // PRE-OP refused until the mailbox sync managers are set.
        assert_eq!(al(&mut s, al::PREOP), al::INIT as u16 | al::ERROR);
        let mut sms = Vec::new();
        sms.extend_from_slice(&sm(MBX_OUT, MBX_SIZE, 0x26));
        sms.extend_from_slice(&sm(MBX_IN, MBX_SIZE, 0x22));
        one(&mut s, Command::Fpwr, node(0x1000, reg::SM0), &sms);
        // An error stands until acknowledged.
        assert_eq!(al(&mut s, al::PREOP), al::INIT as u16 | al::ERROR);
        assert_eq!(al(&mut s, al::PREOP | 0x10), al::PREOP as u16);
        // CoE: identity, the TxPDO mapping, an abort, a write and its effect.
        assert_eq!(sdo(&mut s, [0x40, 0x18, 0x10, 1, 0, 0, 0, 0])[4..8], VENDOR_ID.to_le_bytes());
        assert_eq!(sdo(&mut s, [0x40, 0x00, 0x1A, 0, 0, 0, 0, 0])[..5], [0x4F, 0x00, 0x1A, 0, 22]);
        assert_eq!(sdo(&mut s, [0x40, 0x34, 0x12, 0, 0, 0, 0, 0])[0], 0x80);
        let mut w = [0x23, 0x00, 0x80, 3, 0, 0, 0, 0];
        w[4..8].copy_from_slice(&(-2.5f32).to_le_bytes());
        assert_eq!(sdo(&mut s, w)[0], 0x60);
        assert_eq!(s.config.offsets[2], -2.5);
        assert_eq!(sdo(&mut s, [0x2B, 0x11, 0x80, 0, 0xE8, 0x03, 0, 0])[4..8], abort::READ_ONLY.to_le_bytes());
        assert_eq!(s.stats.sdo_aborts, 2);
        // SAFE-OP needs the process-data sync managers; then an FMMU maps the inputs.
        assert_eq!(al(&mut s, al::SAFEOP) & al::ERROR, al::ERROR);
        let mut sms = Vec::new();
        sms.extend_from_slice(&sm(PDO_OUT, 1, 0x64));
        sms.extend_from_slice(&sm(PDO_IN, TXPDO_BYTES as u16, 0x20));
        one(&mut s, Command::Fpwr, node(0x1000, reg::SM0 + 16), &sms);
        assert_eq!(al(&mut s, al::SAFEOP | 0x10), al::SAFEOP as u16);
        let mut fmmu = [0u8; 16];
        fmmu[4..6].copy_from_slice(&(TXPDO_BYTES as u16).to_le_bytes());
        fmmu[7] = 7;
        fmmu[8..10].copy_from_slice(&PDO_IN.to_le_bytes());
        fmmu[11] = 1;
        fmmu[12] = 1;
        one(&mut s, Command::Fpwr, node(0x1000, reg::FMMU0), &fmmu);
        let r = Reading { force_n: [1.0, -2.0, 5.0], torque_nm: [0.1, 0.2, 0.3], temperature_c: 31.5, ..Default::default() };
        s.set_reading(&r);
        assert_eq!(al(&mut s, al::OP), al::OP as u16);
        let (d, w) = one(&mut s, Command::Lrd, 0, &[0; TXPDO_BYTES]);
        assert_eq!(w, 1);
        let got = Reading::decode(&d.try_into().unwrap());
        // The offset written by SDO is added (the tare).
        assert_eq!(got.force_n, [1.0, -2.0, 2.5]);
        assert_eq!(got.temperature_c, 31.5);
        // A jump INIT-less to BOOT is refused with its code.
        assert_eq!(al(&mut s, al::BOOT) & al::ERROR, al::ERROR);
        let (code, _) = one(&mut s, Command::Fprd, node(0x1000, reg::AL_STATUS_CODE), &[0; 2]);
        assert_eq!(u16::from_le_bytes([code[0], code[1]]), al::CODE_BOOTSTRAP_NOT_SUPPORTED);
    }

    #[test]
    fn bad_frames_are_refused_with_their_reason() {
        let mut s = SubDevice::new(1);
        let mut f = FrameBuilder::new();
        f.push(Command::Brd, 0, 0, &[0; 2]);
        let mut short = f.bytes.clone();
        short.truncate(20);
        assert!(matches!(s.process(&mut short), Err(FrameError::Truncated { .. })));
        let mut ip = f.bytes.clone();
        ip[12] = 0x08;
        ip[13] = 0x00;
        assert_eq!(s.process(&mut ip), Err(FrameError::NotEthercat(0x0800)));
        let mut cmd = f.bytes.clone();
        cmd[16] = 99;
        assert_eq!(s.process(&mut cmd), Err(FrameError::Command(99)));
        assert_eq!(s.stats.bad_frames, 3);
        assert_eq!(s.stats.frames, 0);
    }

    #[test]
    fn the_txpdo_is_77_bytes_and_round_trips() {
        assert_eq!(TXPDO_MAP.iter().map(|(_, _, b)| *b as usize).sum::<usize>(), 8 * TXPDO_BYTES);
        let r = Reading {
            status: 1,
            warnings_errors_fatals: 0x10,
            force_n: [1.5, 2.5, 3.5],
            torque_nm: [-0.5, 0.25, 0.125],
            force_torque_saturated: 1,
            accel_g: [0.0, 0.0, 1.0],
            gyro_dps: [3.0, 2.0, 1.0],
            temperature_c: 25.0,
            orientation_xyzw: [0.0, 0.0, 0.0, 1.0],
            ..Default::default()
        };
        let mut b = [0u8; TXPDO_BYTES];
        r.encode(&mut b);
        assert_eq!(Reading::decode(&b), r);
    }
}
