//! Dynamixel Protocol 2.0 (ROBOTIS), the delta arm's three joint servos on one half-duplex
//! serial bus (a U2D2 or an RS-485 adapter on the vehicle; a pseudo-terminal on the rig): the
//! packet codec, a byte-stream deframer, the master's requests (ping, write, sync write of
//! goal positions, sync read of present positions) and the servos' side, a chain of emulated
//! X-series servos with their control table, which the rig's plant plays.
//!
//! A packet is `FF FF FD 00 | ID | LEN (2, LE) | INSTRUCTION | [ERROR] | PARAMS | CRC (2, LE)`:
//! LEN counts what follows it (instruction, error on a status, parameters, CRC), the CRC is
//! CRC-16 with polynomial 0x8005 (not reflected, from 0) over everything before it, and
//! inside the instruction and parameters every `FF FF FD` is followed by a stuffed `FD` that
//! the receiver removes. The Python `dynamixel_sdk` is the independent check of this module
//! (tools/omav/tests/wire.rs drives the rig's servos with it).

/// The packet header (with its reserved byte).
pub const HEADER: [u8; 4] = [0xFF, 0xFF, 0xFD, 0x00];
/// Every servo takes a packet to this id; only ping and the sync instructions answer it.
pub const BROADCAST_ID: u8 = 0xFE;
/// The highest id a servo can have.
pub const MAX_ID: u8 = 0xFC;
/// The longest parameter block this codec takes or sends, unstuffed (a sync write of
/// [`MAX_SERVOS`] four-byte values is 4 + 5·8 = 44 bytes; a read of the whole control table's
/// first 128 bytes fits too).
pub const MAX_PARAMS: usize = 160;
/// The longest packet on the line: header, id, length, instruction, error, every parameter
/// byte stuffed at worst (one in three), CRC.
pub const MAX_PACKET: usize = 10 + MAX_PARAMS + MAX_PARAMS / 3 + 1;
/// Servos on one bus that the chain and the sync requests hold (the delta arm has three).
pub const MAX_SERVOS: usize = 8;
/// The deframer's buffer: a few packets' worth (a sync read's three answers are 45 bytes).
pub const STREAM_BUFFER: usize = 1024;

/// Instructions (the e-manual's Protocol 2.0 table).
pub mod inst {
    pub const PING: u8 = 0x01;
    pub const READ: u8 = 0x02;
    pub const WRITE: u8 = 0x03;
    /// A servo's answer.
    pub const STATUS: u8 = 0x55;
    pub const SYNC_READ: u8 = 0x82;
    pub const SYNC_WRITE: u8 = 0x83;
}

/// A status packet's error byte: bit 7 is the hardware alert, bits 0–6 the result.
pub mod err {
    pub const RESULT_FAIL: u8 = 0x01;
    pub const INSTRUCTION: u8 = 0x02;
    pub const CRC: u8 = 0x03;
    pub const DATA_RANGE: u8 = 0x04;
    pub const DATA_LENGTH: u8 = 0x05;
    pub const DATA_LIMIT: u8 = 0x06;
    pub const ACCESS: u8 = 0x07;
    /// The servo has a hardware error (its HARDWARE_ERROR_STATUS says which).
    pub const ALERT: u8 = 0x80;
}

/// The X-series control table (XM430-W350), the addresses this stack uses.
pub mod table {
    /// The model number XM430-W350 answers a ping with.
    pub const MODEL_XM430_W350: u16 = 1020;
    /// The firmware version the emulated servo reports.
    pub const FIRMWARE: u8 = 46;
    pub const MODEL_NUMBER: u16 = 0; // 2 bytes
    pub const FIRMWARE_VERSION: u16 = 6;
    pub const ID: u16 = 7;
    pub const BAUD_RATE: u16 = 8;
    pub const OPERATING_MODE: u16 = 11;
    /// Operating mode 3: position control (one turn).
    pub const POSITION_MODE: u8 = 3;
    pub const TORQUE_ENABLE: u16 = 64;
    pub const HARDWARE_ERROR_STATUS: u16 = 70;
    pub const GOAL_POSITION: u16 = 116; // 4 bytes
    pub const MOVING: u16 = 122;
    pub const PRESENT_VELOCITY: u16 = 128; // 4 bytes, 0.229 rpm a unit
    pub const PRESENT_POSITION: u16 = 132; // 4 bytes
    /// The control table's RAM ends here (the emulated table is this long).
    pub const SIZE: usize = 228;
    /// The EEPROM area: written only with the torque off.
    pub const EEPROM_END: u16 = 64;
    /// The read-only area of the RAM (the present values, the realtime tick, moving).
    pub const READ_ONLY: core::ops::RangeInclusive<u16> = 120..=147;
    /// Position counts a turn, and the count at the horn's centre (the joint's zero).
    pub const COUNTS_PER_REV: i32 = 4096;
    pub const CENTRE: i32 = 2048;
    /// Present velocity's unit (rad/s): 0.229 rpm.
    pub const VELOCITY_UNIT_RADPS: f64 = 0.229 * std::f64::consts::TAU / 60.0;
}

/// A joint angle (rad, 0 at the horn's centre) as a position count, and back.
pub fn count_of_rad(rad: f64) -> i32 {
    table::CENTRE + (rad / std::f64::consts::TAU * table::COUNTS_PER_REV as f64).round() as i32
}

pub fn rad_of_count(count: i32) -> f64 {
    (count - table::CENTRE) as f64 * std::f64::consts::TAU / table::COUNTS_PER_REV as f64
}

const fn crc_table() -> [u16; 256] {
    let mut t = [0u16; 256];
    let mut i = 0;
    while i < 256 {
        let mut c = (i as u16) << 8;
        let mut k = 0;
        while k < 8 {
            c = if c & 0x8000 != 0 { (c << 1) ^ 0x8005 } else { c << 1 };
            k += 1;
        }
        t[i] = c;
        i += 1;
    }
    t
}
const CRC_TABLE: [u16; 256] = crc_table();

/// The protocol's CRC-16 (polynomial 0x8005, from 0, not reflected) of `data`.
pub fn crc16(data: &[u8]) -> u16 {
    data.iter().fold(0u16, |c, &b| (c << 8) ^ CRC_TABLE[(((c >> 8) as u8) ^ b) as usize])
}

/// Appends one packet to `out`: an instruction (`error` None) or a status (`error` its byte).
/// Parameters are stuffed; the length and the CRC are computed over the stuffed bytes.
pub fn encode(out: &mut Vec<u8>, id: u8, instruction: u8, error: Option<u8>, params: &[u8]) {
    let at = out.len();
    out.extend_from_slice(&HEADER);
    out.push(id);
    out.extend_from_slice(&[0, 0]);
    let body = out.len();
    out.push(instruction);
    if let Some(e) = error {
        out.push(e);
    }
    for &b in params {
        out.push(b);
        let n = out.len();
        if n - body >= 3 && out[n - 3..] == [0xFF, 0xFF, 0xFD] {
            out.push(0xFD);
        }
    }
    let len = (out.len() - body + 2) as u16;
    out[at + 5..at + 7].copy_from_slice(&len.to_le_bytes());
    let crc = crc16(&out[at..]);
    out.extend_from_slice(&crc.to_le_bytes());
}

/// A ping of `id` (or of every servo, [`BROADCAST_ID`]).
pub fn encode_ping(out: &mut Vec<u8>, id: u8) {
    encode(out, id, inst::PING, None, &[]);
}

/// A write of `data` at `address` of servo `id`.
pub fn encode_write(out: &mut Vec<u8>, id: u8, address: u16, data: &[u8]) {
    let mut p = [0u8; MAX_PARAMS];
    let n = 2 + data.len().min(MAX_PARAMS - 2);
    p[..2].copy_from_slice(&address.to_le_bytes());
    p[2..n].copy_from_slice(&data[..n - 2]);
    encode(out, id, inst::WRITE, None, &p[..n]);
}

/// A read of `len` bytes at `address` of servo `id`.
pub fn encode_read(out: &mut Vec<u8>, id: u8, address: u16, len: u16) {
    let a = address.to_le_bytes();
    let l = len.to_le_bytes();
    encode(out, id, inst::READ, None, &[a[0], a[1], l[0], l[1]]);
}

/// One sync write of a four-byte value at `address` to each `(id, value)`: no servo answers.
pub fn encode_sync_write_u32(out: &mut Vec<u8>, address: u16, values: &[(u8, i32)]) {
    let mut p = [0u8; 4 + 5 * MAX_SERVOS];
    p[..2].copy_from_slice(&address.to_le_bytes());
    p[2..4].copy_from_slice(&4u16.to_le_bytes());
    let values = &values[..values.len().min(MAX_SERVOS)];
    for (k, (id, v)) in values.iter().enumerate() {
        p[4 + 5 * k] = *id;
        p[5 + 5 * k..9 + 5 * k].copy_from_slice(&v.to_le_bytes());
    }
    encode(out, BROADCAST_ID, inst::SYNC_WRITE, None, &p[..4 + 5 * values.len()]);
}

/// One sync read of `len` bytes at `address` from each of `ids`: each answers in turn, in
/// this order.
pub fn encode_sync_read(out: &mut Vec<u8>, address: u16, len: u16, ids: &[u8]) {
    let mut p = [0u8; 4 + MAX_SERVOS];
    p[..2].copy_from_slice(&address.to_le_bytes());
    p[2..4].copy_from_slice(&len.to_le_bytes());
    let ids = &ids[..ids.len().min(MAX_SERVOS)];
    p[4..4 + ids.len()].copy_from_slice(ids);
    encode(out, BROADCAST_ID, inst::SYNC_READ, None, &p[..4 + ids.len()]);
}

/// One packet, its parameters unstuffed.
#[derive(Clone, Copy)]
pub struct Packet {
    pub id: u8,
    pub instruction: u8,
    /// A status packet's error byte (0 on an instruction).
    pub error: u8,
    params: [u8; MAX_PARAMS],
    len: usize,
}

impl core::fmt::Debug for Packet {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        f.debug_struct("Packet").field("id", &self.id).field("instruction", &self.instruction).field("error", &self.error).field("params", &self.params()).finish()
    }
}

impl Packet {
    pub fn params(&self) -> &[u8] {
        &self.params[..self.len]
    }

    /// A status packet's four-byte value (a present position, ...), if it carries one.
    pub fn value_i32(&self) -> Option<i32> {
        (self.instruction == inst::STATUS && self.len == 4).then(|| i32::from_le_bytes([self.params[0], self.params[1], self.params[2], self.params[3]]))
    }

    /// A ping's answer: the model number and the firmware version.
    pub fn ping_answer(&self) -> Option<(u16, u8)> {
        (self.instruction == inst::STATUS && self.len == 3).then(|| (u16::from_le_bytes([self.params[0], self.params[1]]), self.params[2]))
    }
}

/// Finds packets in a byte stream, however the reads cut it: read into [`Self::space`], say
/// how many bytes with [`Self::filled`], take packets with [`Self::next`] until None. Bytes
/// that are no packet's (line noise, a wrong baud rate, a torn packet's remains) are skipped
/// and counted; a header whose packet fails its CRC gives up one byte only, so a false header
/// in noise never swallows the packet after it. Allocated once.
pub struct Deframer {
    buf: Box<[u8; STREAM_BUFFER]>,
    start: usize,
    end: usize,
    /// Bytes given up looking for a packet.
    pub skipped_bytes: u64,
    /// Headers whose packet failed its CRC.
    pub crc_errors: u64,
    /// Packets whose length no packet of this codec has (over [`MAX_PACKET`], under 3).
    pub bad_lengths: u64,
    /// Reads that left a packet begun but not finished.
    pub split_packets: u64,
    /// Packets taken.
    pub packets: u64,
}

impl Default for Deframer {
    fn default() -> Self {
        Self::new()
    }
}

impl Deframer {
    pub fn new() -> Self {
        Self { buf: Box::new([0; STREAM_BUFFER]), start: 0, end: 0, skipped_bytes: 0, crc_errors: 0, bad_lengths: 0, split_packets: 0, packets: 0 }
    }

    /// Where the next read goes (never empty: a full buffer's oldest bytes are given up).
    pub fn space(&mut self) -> &mut [u8] {
        if self.start > 0 {
            self.buf.copy_within(self.start..self.end, 0);
            self.end -= self.start;
            self.start = 0;
        }
        if self.end == STREAM_BUFFER {
            self.skipped_bytes += self.end as u64;
            self.end = 0;
        }
        &mut self.buf[self.end..]
    }

    pub fn filled(&mut self, n: usize) {
        self.end = (self.end + n).min(STREAM_BUFFER);
    }

    /// Copies `bytes` in; returns how many fit.
    pub fn push(&mut self, bytes: &[u8]) -> usize {
        let space = self.space();
        let n = bytes.len().min(space.len());
        space[..n].copy_from_slice(&bytes[..n]);
        self.filled(n);
        n
    }

    /// Bytes waiting for the rest of their packet.
    pub fn pending(&self) -> usize {
        self.end - self.start
    }

    /// Gives up what waits (a line that hung up, a request given up on), counted.
    pub fn clear(&mut self) {
        self.skipped_bytes += self.pending() as u64;
        self.start = 0;
        self.end = 0;
    }

    /// The next whole, checked packet; None until one is (not an iterator: None means "not
    /// yet", and the next read may bring one).
    #[allow(clippy::should_implement_trait)]
    pub fn next(&mut self) -> Option<Packet> {
        loop {
            let unread = &self.buf[self.start..self.end];
            let Some(at) = unread.windows(4).position(|w| w == HEADER) else {
                // Keep a tail that may be a header's beginning.
                let keep = unread.len().min(3);
                let keep = (0..=keep).rev().find(|&k| unread[unread.len() - k..] == HEADER[..k]).unwrap_or(0);
                self.skipped_bytes += (unread.len() - keep) as u64;
                self.start = self.end - keep;
                return None;
            };
            self.skipped_bytes += at as u64;
            self.start += at;
            let unread = &self.buf[self.start..self.end];
            if unread.len() < 7 {
                return self.wait();
            }
            let len = u16::from_le_bytes([unread[5], unread[6]]) as usize;
            if !(3..=MAX_PACKET - 7).contains(&len) {
                self.bad_lengths += 1;
                self.give_up_one();
                continue;
            }
            if unread.len() < 7 + len {
                return self.wait();
            }
            let total = 7 + len;
            let crc = u16::from_le_bytes([unread[total - 2], unread[total - 1]]);
            if crc16(&unread[..total - 2]) != crc {
                self.crc_errors += 1;
                self.give_up_one();
                continue;
            }
            let body = &unread[7..total - 2];
            let mut p = Packet { id: unread[4], instruction: body[0], error: 0, params: [0; MAX_PARAMS], len: 0 };
            let mut from = 1;
            if p.instruction == inst::STATUS {
                let Some(&e) = body.get(1) else {
                    self.bad_lengths += 1;
                    self.start += total;
                    continue;
                };
                p.error = e;
                from = 2;
            }
            // Unstuffing: an FD after FF FF FD (counted from the instruction) is dropped.
            let mut fit = true;
            for i in from..body.len() {
                if i >= 3 && body[i] == 0xFD && body[i - 3..i] == [0xFF, 0xFF, 0xFD] {
                    continue;
                }
                if p.len == MAX_PARAMS {
                    fit = false;
                    break;
                }
                p.params[p.len] = body[i];
                p.len += 1;
            }
            self.start += total;
            if !fit {
                self.bad_lengths += 1;
                continue;
            }
            self.packets += 1;
            return Some(p);
        }
    }

    fn give_up_one(&mut self) {
        self.start += 1;
        self.skipped_bytes += 1;
    }

    fn wait(&mut self) -> Option<Packet> {
        self.split_packets += 1;
        None
    }
}

/// One emulated X-series servo: its control table, as the bus sees it.
#[derive(Debug, Clone)]
pub struct Servo {
    table: [u8; table::SIZE],
}

impl Servo {
    /// A servo with `id`, in position mode, torque off, at the horn's centre.
    pub fn new(id: u8) -> Self {
        let mut s = Self { table: [0; table::SIZE] };
        s.put(table::MODEL_NUMBER, &table::MODEL_XM430_W350.to_le_bytes());
        s.put(table::FIRMWARE_VERSION, &[table::FIRMWARE]);
        s.put(table::ID, &[id]);
        s.put(table::BAUD_RATE, &[3]); // 1 Mbps
        s.put(table::OPERATING_MODE, &[table::POSITION_MODE]);
        s.set_present(table::CENTRE, 0.0);
        s.put(table::GOAL_POSITION, &table::CENTRE.to_le_bytes());
        s
    }

    fn put(&mut self, address: u16, data: &[u8]) {
        self.table[address as usize..address as usize + data.len()].copy_from_slice(data);
    }

    fn i32_at(&self, address: u16) -> i32 {
        let a = address as usize;
        i32::from_le_bytes([self.table[a], self.table[a + 1], self.table[a + 2], self.table[a + 3]])
    }

    pub fn id(&self) -> u8 {
        self.table[table::ID as usize]
    }

    /// A ping's answer: the model number and the firmware version.
    fn ping_answer(&self) -> [u8; 3] {
        [self.table[0], self.table[1], self.table[table::FIRMWARE_VERSION as usize]]
    }

    pub fn torque_on(&self) -> bool {
        self.table[table::TORQUE_ENABLE as usize] == 1
    }

    pub fn goal_position(&self) -> i32 {
        self.i32_at(table::GOAL_POSITION)
    }

    /// What the servo's encoder reads now (a count) and how fast it turns (rad/s).
    pub fn set_present(&mut self, count: i32, velocity_radps: f64) {
        self.put(table::PRESENT_POSITION, &count.to_le_bytes());
        let v = (velocity_radps / table::VELOCITY_UNIT_RADPS).round() as i32;
        self.put(table::PRESENT_VELOCITY, &v.to_le_bytes());
        let moving = (v != 0 || count != self.goal_position()) as u8;
        self.put(table::MOVING, &[moving]);
    }

    /// A read of the table: the bytes, or the error byte.
    fn read(&self, address: u16, len: u16) -> Result<&[u8], u8> {
        let (a, n) = (address as usize, len as usize);
        if n == 0 || n > MAX_PARAMS {
            return Err(err::DATA_LENGTH);
        }
        self.table.get(a..a + n).ok_or(err::ACCESS)
    }

    /// A write to the table, as an X-series servo checks it: the EEPROM only with the torque
    /// off, the present values never, the torque a 0 or a 1, a goal within one turn.
    fn write(&mut self, address: u16, data: &[u8]) -> Result<(), u8> {
        let end = address as usize + data.len();
        if data.is_empty() || end > table::SIZE {
            return Err(err::ACCESS);
        }
        let touches = |r: core::ops::RangeInclusive<u16>| (address..end as u16).any(|a| r.contains(&a));
        if touches(0..=6) || touches(table::READ_ONLY) || touches(table::HARDWARE_ERROR_STATUS..=table::HARDWARE_ERROR_STATUS) {
            return Err(err::ACCESS);
        }
        if address < table::EEPROM_END && self.torque_on() {
            return Err(err::ACCESS);
        }
        if address <= table::ID && end > table::ID as usize && data[(table::ID - address) as usize] > MAX_ID {
            return Err(err::DATA_RANGE);
        }
        if address <= table::TORQUE_ENABLE && end > table::TORQUE_ENABLE as usize && data[(table::TORQUE_ENABLE - address) as usize] > 1 {
            return Err(err::DATA_RANGE);
        }
        if address <= table::GOAL_POSITION && end >= table::GOAL_POSITION as usize + 4 {
            let o = (table::GOAL_POSITION - address) as usize;
            let g = i32::from_le_bytes([data[o], data[o + 1], data[o + 2], data[o + 3]]);
            if !(0..table::COUNTS_PER_REV).contains(&g) {
                return Err(err::DATA_LIMIT);
            }
        }
        self.put(address, data);
        Ok(())
    }
}

/// What a chain did with the packets it was given.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct ChainStats {
    /// Instructions taken (for one of its servos, or broadcast).
    pub instructions: u64,
    /// Status packets it answered with an error byte (a refused write, a bad read, an
    /// unknown instruction).
    pub refused: u64,
    /// Goal positions written while a servo's torque was on (the servo moves to them).
    pub goals: u64,
}

/// The servos on one bus, answering the master's instructions as the bus would: each
/// addressed servo answers with a status packet (a broadcast ping and a sync read: every
/// servo named, in turn), a sync write and a broadcast write answer nothing.
#[derive(Debug, Clone)]
pub struct Chain {
    pub servos: Vec<Servo>,
    pub stats: ChainStats,
}

impl Chain {
    /// Servos with these ids (at most [`MAX_SERVOS`]).
    pub fn new(ids: &[u8]) -> Self {
        Self { servos: ids.iter().take(MAX_SERVOS).map(|&id| Servo::new(id)).collect(), stats: ChainStats::default() }
    }

    fn index(&self, id: u8) -> Option<usize> {
        self.servos.iter().position(|s| s.id() == id)
    }

    fn status(&mut self, out: &mut Vec<u8>, id: u8, result: Result<&[u8], u8>) {
        match result {
            Ok(p) => encode(out, id, inst::STATUS, Some(0), p),
            Err(e) => {
                self.stats.refused += 1;
                encode(out, id, inst::STATUS, Some(e), &[]);
            }
        }
    }

    /// Takes one instruction packet; appends the answers to `out`. Packets for no servo of
    /// this chain (another id, a status) are ignored, as the bus ignores them.
    pub fn handle(&mut self, p: &Packet, out: &mut Vec<u8>) {
        if p.instruction == inst::STATUS {
            return;
        }
        let target = if p.id == BROADCAST_ID { None } else { Some(self.index(p.id)) };
        if target == Some(None) {
            return;
        }
        self.stats.instructions += 1;
        let prm = p.params();
        let u16_at = |i: usize| prm.get(i..i + 2).map(|b| u16::from_le_bytes([b[0], b[1]]));
        match (p.instruction, target) {
            (inst::PING, Some(Some(i))) => {
                let b = self.servos[i].ping_answer();
                self.status(out, p.id, Ok(&b));
            }
            (inst::PING, None) => {
                for i in 0..self.servos.len() {
                    let (id, b) = (self.servos[i].id(), self.servos[i].ping_answer());
                    self.status(out, id, Ok(&b));
                }
            }
            (inst::READ, Some(Some(i))) => {
                let (id, r) = match (u16_at(0), u16_at(2)) {
                    (Some(a), Some(n)) if prm.len() == 4 => {
                        let mut b = [0u8; MAX_PARAMS];
                        let r = self.servos[i].read(a, n).map(|d| {
                            b[..d.len()].copy_from_slice(d);
                            d.len()
                        });
                        (p.id, r.map(|n| (b, n)))
                    }
                    _ => (p.id, Err(err::DATA_LENGTH)),
                };
                match r {
                    Ok((b, n)) => self.status(out, id, Ok(&b[..n])),
                    Err(e) => self.status(out, id, Err(e)),
                }
            }
            (inst::WRITE, t) => {
                let r = match u16_at(0) {
                    Some(a) if prm.len() > 2 => Ok(a),
                    _ => Err(err::DATA_LENGTH),
                };
                let apply = |s: &mut Servo, stats: &mut ChainStats| {
                    let a = r?;
                    s.write(a, &prm[2..])?;
                    if a <= table::GOAL_POSITION && a as usize + prm.len() - 2 >= table::GOAL_POSITION as usize + 4 && s.torque_on() {
                        stats.goals += 1;
                    }
                    Ok(())
                };
                match t {
                    Some(Some(i)) => {
                        let res = apply(&mut self.servos[i], &mut self.stats);
                        self.status(out, p.id, res.map(|_| &[][..]));
                    }
                    // A broadcast write: every servo takes it, none answers.
                    _ => {
                        for i in 0..self.servos.len() {
                            if apply(&mut self.servos[i], &mut self.stats).is_err() {
                                self.stats.refused += 1;
                            }
                        }
                    }
                }
            }
            (inst::SYNC_WRITE, None) => {
                let (Some(a), Some(n)) = (u16_at(0), u16_at(2)) else {
                    self.stats.refused += 1;
                    return;
                };
                let n = n as usize;
                if n == 0 || !(prm.len() - 4).is_multiple_of(n + 1) {
                    self.stats.refused += 1;
                    return;
                }
                for item in prm[4..].chunks(n + 1) {
                    if let Some(i) = self.index(item[0]) {
                        match self.servos[i].write(a, &item[1..]) {
                            Ok(()) if a == table::GOAL_POSITION && self.servos[i].torque_on() => self.stats.goals += 1,
                            Ok(()) => {}
                            Err(_) => self.stats.refused += 1,
                        }
                    }
                }
            }
            (inst::SYNC_READ, None) => {
                let (Some(a), Some(n)) = (u16_at(0), u16_at(2)) else {
                    self.stats.refused += 1;
                    return;
                };
                for &id in &prm[4..] {
                    let Some(i) = self.index(id) else { continue };
                    let mut b = [0u8; MAX_PARAMS];
                    let r = self.servos[i].read(a, n).map(|d| {
                        b[..d.len()].copy_from_slice(d);
                        d.len()
                    });
                    match r {
                        Ok(len) => self.status(out, id, Ok(&b[..len])),
                        Err(e) => self.status(out, id, Err(e)),
                    }
                }
            }
            (_, Some(Some(_))) => self.status(out, p.id, Err(err::INSTRUCTION)),
            _ => self.stats.refused += 1,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn packets(bytes: &[u8]) -> Vec<Packet> {
        let mut d = Deframer::new();
        d.push(bytes);
        std::iter::from_fn(|| d.next()).collect()
    }

    #[test]
    fn the_e_manuals_ping_and_its_answer_are_byte_for_byte() {
        // ROBOTIS e-manual, Protocol 2.0, "Ping": the instruction to ID 1 and the answer of an
        // XM430-W210 (model 1030, firmware 0x26).
        let mut out = Vec::new();
        encode_ping(&mut out, 1);
        assert_eq!(out, [0xFF, 0xFF, 0xFD, 0x00, 0x01, 0x03, 0x00, 0x01, 0x19, 0x4E]);
        out.clear();
        encode(&mut out, 1, inst::STATUS, Some(0), &[0x06, 0x04, 0x26]);
        assert_eq!(out, [0xFF, 0xFF, 0xFD, 0x00, 0x01, 0x07, 0x00, 0x55, 0x00, 0x06, 0x04, 0x26, 0x65, 0x5D]);
        let p = packets(&out);
        assert_eq!(p.len(), 1);
        assert_eq!(p[0].ping_answer(), Some((1030, 0x26)));
    }

    #[test]
    fn a_header_inside_the_parameters_is_stuffed_and_unstuffed() {
        let mut out = Vec::new();
        let data = [0xFF, 0xFF, 0xFD, 0x01, 0xFF, 0xFF, 0xFD];
        encode_write(&mut out, 3, 0x0100, &data);
        // Two stuffed bytes: the length counts them, the receiver drops them.
        assert_eq!(out.windows(4).filter(|w| *w == [0xFF, 0xFF, 0xFD, 0xFD]).count(), 2);
        assert_eq!(u16::from_le_bytes([out[5], out[6]]) as usize, 1 + 2 + data.len() + 2 + 2);
        let p = packets(&out);
        assert_eq!(p.len(), 1, "{out:x?}");
        assert_eq!(&p[0].params()[2..], &data);
    }

    #[test]
    fn packets_cut_anywhere_or_in_noise_are_found_and_the_noise_counted() {
        let mut bytes = Vec::new();
        for id in 1..=3 {
            encode(&mut bytes, id, inst::STATUS, Some(0), &count_of_rad(0.1 * id as f64).to_le_bytes());
        }
        for cut in [1, 2, 3, 5, 7, 14, 100] {
            let mut d = Deframer::new();
            let mut got = 0;
            for c in bytes.chunks(cut) {
                d.push(c);
                while d.next().is_some() {
                    got += 1;
                }
            }
            assert_eq!((got, d.skipped_bytes, d.crc_errors), (3, 0, 0), "reads of {cut}");
        }
        // Noise with false headers, a flipped bit in one packet: the other two survive.
        let mut noisy = vec![0xFF, 0xFF, 0xFD, 0x00, 0x07, 0x20, 0x00, 0x13, 0xFF, 0x00];
        let mut bad = bytes.clone();
        bad[16] ^= 0x01; // inside the second packet
        noisy.extend_from_slice(&bad);
        let mut d = Deframer::new();
        d.push(&noisy);
        let got: Vec<u8> = std::iter::from_fn(|| d.next()).map(|p| p.id).collect();
        assert_eq!(got, [1, 3]);
        assert!(d.crc_errors >= 1 && d.skipped_bytes >= 10, "{} crc, {} skipped", d.crc_errors, d.skipped_bytes);
    }

    #[test]
    fn a_chain_answers_a_sync_read_in_order_and_takes_a_sync_write_with_the_torque_on() {
        let mut chain = Chain::new(&[1, 2, 3]);
        let mut out = Vec::new();
        // Goals before the torque: taken (the table holds them) but not counted as moves.
        encode_sync_write_u32(&mut out, table::GOAL_POSITION, &[(1, 1000), (2, 2000), (3, 3000)]);
        encode_write(&mut out, BROADCAST_ID, table::TORQUE_ENABLE, &[1]);
        encode_sync_write_u32(&mut out, table::GOAL_POSITION, &[(1, 1100), (2, 2100), (3, 3100)]);
        encode_sync_read(&mut out, table::GOAL_POSITION, 4, &[3, 1, 2]);
        let mut answers = Vec::new();
        for p in packets(&out) {
            chain.handle(&p, &mut answers);
        }
        let a = packets(&answers);
        assert_eq!(a.iter().map(|p| (p.id, p.value_i32())).collect::<Vec<_>>(), [(3, Some(3100)), (1, Some(1100)), (2, Some(2100))]);
        assert_eq!(chain.stats.goals, 3);
        assert!(chain.servos.iter().all(Servo::torque_on));
    }

    #[test]
    fn the_servo_refuses_what_an_x_series_refuses() {
        let mut chain = Chain::new(&[1]);
        let mut ask = |build: &dyn Fn(&mut Vec<u8>)| {
            let mut out = Vec::new();
            build(&mut out);
            let mut ans = Vec::new();
            for p in packets(&out) {
                chain.handle(&p, &mut ans);
            }
            packets(&ans).first().map(|p| p.error)
        };
        assert_eq!(ask(&|o| encode_write(o, 1, table::PRESENT_POSITION, &[0, 0, 0, 0])), Some(err::ACCESS));
        assert_eq!(ask(&|o| encode_write(o, 1, table::GOAL_POSITION, &5000i32.to_le_bytes())), Some(err::DATA_LIMIT));
        assert_eq!(ask(&|o| encode_write(o, 1, table::TORQUE_ENABLE, &[2])), Some(err::DATA_RANGE));
        assert_eq!(ask(&|o| encode_write(o, 1, table::ID, &[BROADCAST_ID])), Some(err::DATA_RANGE), "no servo takes the broadcast id");
        assert_eq!(ask(&|o| encode_write(o, 1, table::TORQUE_ENABLE, &[1])), Some(0));
        assert_eq!(ask(&|o| encode_write(o, 1, table::OPERATING_MODE, &[1])), Some(err::ACCESS), "EEPROM with the torque on");
        assert_eq!(ask(&|o| encode(o, 1, 0x7F, None, &[])), Some(err::INSTRUCTION));
        assert_eq!(ask(&|o| encode_read(o, 1, 220, 20)), Some(err::ACCESS));
        assert_eq!(ask(&|o| encode_ping(o, 2)), None, "no servo 2 on this bus: nobody answers");
    }

    #[test]
    fn counts_and_radians_round_trip_at_the_encoders_resolution() {
        for r in [-1.2, -0.3, 0.0, 0.001, 0.7] {
            assert!((rad_of_count(count_of_rad(r)) - r).abs() <= std::f64::consts::PI / 4096.0 + 1e-12);
        }
        assert_eq!(count_of_rad(0.0), 2048);
    }
}
