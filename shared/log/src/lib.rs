//! MCAP logs of every topic, encoded as ROS 2 messages: one channel per topic, a `ros2msg`
//! schema on every channel, CDR payloads, zstd chunks, a summary with a Statistics record, and
//! the run's manifest, parameters and git revision as MCAP metadata. Foxglove, PlotJuggler and
//! the rosbag2 MCAP plugin open these files as they are.
//!
//! `omav experiment --log` and the recorder service write through the same [`McapLog`], so
//! the two produce the same payloads.

pub mod recover;
pub mod scene;
pub mod timing;

use mcap::records::{MessageHeader, Metadata};
use mcap::{Compression, WriteOptions, Writer};
use omav_messages::topics::Topic;
use omav_messages::{for_each_topic, Message, RosType};
use std::collections::BTreeMap;
use std::io::{Seek, Write};

pub use mcap::McapError;

/// Channels in one log: one per topic.
pub const MAX_CHANNELS: usize = 32;
/// Uncompressed chunk size (bytes): large enough for good zstd ratios, small enough that a
/// crash loses little.
pub const CHUNK_SIZE_BYTES: u64 = 1 << 20;

/// zstd worker threads: none. The default (one per physical CPU) compresses in large jobs on
/// threads of their own, so closing a chunk waits for a whole job (the recorder stalled past
/// its 200 ms heartbeat at every flush, on two cores beside the flight chain); single-threaded
/// zstd compresses as the messages come, in the writer's thread, and closes a chunk at once.
pub const COMPRESSION_THREADS: u32 = 0;

/// Why logging failed.
#[derive(Debug)]
pub enum LogError {
    /// The MCAP writer failed (I/O or format).
    Mcap(McapError),
    /// A message was logged on a topic this log has no channel for.
    UnknownTopic(&'static str),
}

impl std::fmt::Display for LogError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            LogError::Mcap(e) => write!(f, "MCAP: {e}"),
            LogError::UnknownTopic(t) => write!(f, "no channel for topic {t}"),
        }
    }
}

impl std::error::Error for LogError {}

impl From<McapError> for LogError {
    fn from(e: McapError) -> Self {
        LogError::Mcap(e)
    }
}

/// An MCAP writer with a channel for every topic.
pub struct McapLog<W: Write + Seek> {
    writer: Writer<W>,
    channels: [(&'static str, u16, u32); MAX_CHANNELS],
    n_channels: usize,
    buf: Vec<u8>,
    finished: bool,
    /// The standard ROS 2 channels derived from ours ([`scene`]): the deriver, and each
    /// scene channel's id and sequence.
    scene: Option<(scene::Scene, [(u16, u32); scene::N_CHANNELS])>,
}

/// rosbag2's QoS profile for `/tf_static` (reliable, transient local: a late subscriber of a
/// replay still gets the static transforms).
const TF_STATIC_QOS: &str = "- history: 1\n  depth: 1\n  reliability: 1\n  durability: 1\n  deadline:\n    sec: 0\n    nsec: 0\n  lifespan:\n    sec: 0\n    nsec: 0\n  liveliness: 1\n  liveliness_lease_duration:\n    sec: 0\n    nsec: 0\n  avoid_ros_namespace_conventions: false\n";

impl<W: Write + Seek> McapLog<W> {
    /// Opens the log and registers every topic's schema and channel.
    pub fn new(w: W) -> Result<Self, LogError> {
        let opts = WriteOptions::new().profile("ros2").compression(Some(Compression::Zstd)).compression_threads(COMPRESSION_THREADS).chunk_size(Some(CHUNK_SIZE_BYTES));
        let writer = Writer::with_options(w, opts)?;
        let mut log = Self { writer, channels: [("", 0, 0); MAX_CHANNELS], n_channels: 0, buf: Vec::with_capacity(4096), finished: false, scene: None };
        macro_rules! reg {
            ($c:expr, $t:ty) => {
                log.register::<$t>($c.name)?;
            };
        }
        for_each_topic!(reg);
        Ok(log)
    }

    /// Opens the log with the scene's standard ROS 2 channels beside ours ([`scene`]): what
    /// `omav experiment --log` and the recorder write.
    pub fn with_scene(w: W, setup: scene::SceneSetup) -> Result<Self, LogError> {
        let mut log = Self::new(w)?;
        let mut ids = [(0u16, 0u32); scene::N_CHANNELS];
        for (k, (topic, schema)) in scene::CHANNELS.iter().enumerate() {
            let s = log.writer.add_schema(schema, "ros2msg", scene::schema_definition(schema).as_bytes())?;
            let mut meta = BTreeMap::new();
            let qos = if *topic == "/tf_static" { TF_STATIC_QOS } else { "" };
            meta.insert("offered_qos_profiles".to_string(), qos.to_string());
            ids[k] = (log.writer.add_channel(s, topic, "cdr", &meta)?, 0);
        }
        log.scene = Some((scene::Scene::new(setup), ids));
        Ok(log)
    }

    fn register<M: RosType>(&mut self, topic: &'static str) -> Result<(), LogError> {
        let schema = self.writer.add_schema(&M::ros_full_name(), "ros2msg", M::ros2msg_schema().as_bytes())?;
        // rosbag2 reads the QoS profile from channel metadata; an empty list means defaults.
        let mut meta = BTreeMap::new();
        meta.insert("offered_qos_profiles".to_string(), String::new());
        let ch = self.writer.add_channel(schema, &format!("/{topic}"), "cdr", &meta)?;
        self.channels[self.n_channels] = (topic, ch, 0);
        self.n_channels += 1;
        Ok(())
    }

    /// Adds a metadata record (`name` → key/value pairs), e.g. the manifest or parameters.
    pub fn metadata(&mut self, name: &str, pairs: BTreeMap<String, String>) -> Result<(), LogError> {
        self.writer.write_metadata(&Metadata { name: name.to_string(), metadata: pairs })?;
        Ok(())
    }

    /// Logs one message; its log time is its header's `publish_ns`.
    pub fn log<M: Message>(&mut self, topic: &Topic<M>, msg: &M) -> Result<(), LogError> {
        let i = self.channels[..self.n_channels].iter().position(|c| c.0 == topic.name).ok_or(LogError::UnknownTopic(topic.name))?;
        msg.encode_cdr(&mut self.buf);
        let h = msg.header();
        let (_, id, seq) = &mut self.channels[i];
        *seq = seq.wrapping_add(1);
        let header = MessageHeader { channel_id: *id, sequence: *seq, log_time: h.publish_ns, publish_time: h.publish_ns };
        self.writer.write_to_known_channel(&header, &self.buf)?;
        if let Some((scene, ids)) = &mut self.scene {
            for k in 0..scene.derive(msg, h.publish_ns) {
                let (d, bytes) = scene.derived(k);
                let (id, seq) = &mut ids[d.channel as usize];
                *seq = seq.wrapping_add(1);
                let header = MessageHeader { channel_id: *id, sequence: *seq, log_time: d.log_ns, publish_time: d.log_ns };
                self.writer.write_to_known_channel(&header, bytes)?;
            }
        }
        Ok(())
    }

    /// Closes the current chunk and flushes it to the file: a writer killed after this loses
    /// nothing logged before it (the recorder flushes once a second).
    pub fn flush(&mut self) -> Result<(), LogError> {
        self.writer.flush()?;
        Ok(())
    }

    /// Writes the summary (statistics, indexes) and the footer.
    pub fn finish(mut self) -> Result<(), LogError> {
        self.finished = true;
        self.writer.finish()?;
        Ok(())
    }
}

/// The largest uncompressed chunk a reader of these logs accepts (bytes): the recorder writes
/// [`CHUNK_SIZE_BYTES`]; a header claiming more is corrupt (the `mcap` crate would allocate
/// what it claims and abort the process on a bit-flipped size).
pub const MAX_UNCOMPRESSED_CHUNK_BYTES: u64 = 64 * CHUNK_SIZE_BYTES;

/// How much of an MCAP file can be handed to a reader safely: the length of its prefix of
/// whole top-level records whose chunks claim a sane uncompressed size and pass their CRC, and
/// why it stops short of the end (a torn record, a corrupt chunk header, a chunk whose content
/// is corrupt) if it does. The CRC matters because `mcap`'s message stream reads a chunk's
/// inner records as it decompresses, before it can check the CRC, and allocates whatever a
/// corrupt inner length claims (a bit flip in a chunk's compressed bytes aborted `omav plot`).
pub fn readable_prefix(bytes: &[u8]) -> (usize, Option<String>) {
    const CHUNK: u8 = 0x06;
    let magic = mcap::MAGIC.len();
    if !bytes.starts_with(mcap::MAGIC) {
        return (0, Some("no MCAP magic at its start".into()));
    }
    let mut at = magic;
    while at < bytes.len() {
        if bytes.len() - at == magic && bytes[at..].starts_with(mcap::MAGIC) {
            return (bytes.len(), None);
        }
        if bytes.len() - at < 9 {
            return (at, Some(format!("a torn record at byte {at}")));
        }
        let op = bytes[at];
        let len = u64::from_le_bytes(bytes[at + 1..at + 9].try_into().expect("8 bytes"));
        let body = at + 9;
        if len > (bytes.len() - body) as u64 {
            return (at, Some(format!("the record at byte {at} claims {len} bytes, {} are left", bytes.len() - body)));
        }
        if op == CHUNK && len >= 24 {
            let claimed = u64::from_le_bytes(bytes[body + 16..body + 24].try_into().expect("8 bytes"));
            if claimed > MAX_UNCOMPRESSED_CHUNK_BYTES {
                return (at, Some(format!("the chunk at byte {at} claims {claimed} bytes uncompressed: its header is corrupt")));
            }
            if let Err(e) = chunk_is_sound(&bytes[at..body + len as usize]) {
                return (at, Some(format!("the chunk at byte {at} is corrupt ({e})")));
            }
        }
        at = body + len as usize;
    }
    (at, None)
}

/// One chunk record (opcode, length and body), decompressed whole within
/// [`MAX_UNCOMPRESSED_CHUNK_BYTES`] and checked against its CRC before any record in it is read.
fn chunk_is_sound(record: &[u8]) -> Result<(), McapError> {
    use mcap::sans_io::{LinearReadEvent, LinearReader, LinearReaderOptions};
    let options = LinearReaderOptions::default()
        .with_skip_start_magic(true)
        .with_skip_end_magic(true)
        .with_validate_chunk_crcs(true)
        .with_prevalidate_chunk_crcs(true)
        .with_record_length_limit(MAX_UNCOMPRESSED_CHUNK_BYTES as usize);
    let mut reader = LinearReader::new_with_options(options);
    let mut fed = 0;
    while let Some(event) = reader.next_event() {
        if let LinearReadEvent::ReadRequest(want) = event? {
            let n = want.min(record.len() - fed);
            reader.insert(n).copy_from_slice(&record[fed..fed + n]);
            reader.notify_read(n);
            fed += n;
        }
    }
    Ok(())
}

/// Decodes a payload by its schema name, for checkers and tests: Ok when it is a complete,
/// valid CDR message of that type.
pub fn decode_by_schema(schema_name: &str, data: &[u8]) -> Result<(), String> {
    macro_rules! try_type {
        ($c:expr, $t:ty) => {
            if schema_name == <$t as RosType>::ros_full_name() {
                return <$t as RosType>::decode_cdr(data).map(|_| ()).map_err(|e| e.to_string());
            }
        };
    }
    for_each_topic!(try_type);
    Err(format!("unknown schema {schema_name}"))
}

#[cfg(test)]
mod tests {
    use super::*;
    use omav_messages::topics;
    use omav_messages::*;
    use std::io::Cursor;

    #[test]
    fn a_corrupt_chunk_size_stops_the_readable_prefix_before_it() {
        let mut cur = std::io::Cursor::new(Vec::new());
        let mut log = McapLog::new(&mut cur).unwrap();
        for k in 0..3000u64 {
            let c = omav_messages::SimClock { header: omav_messages::Header { seq: k, stamp_ns: k, origin_ns: 0, publish_ns: k }, tick: k, dt_ns: 1 };
            log.log(&omav_messages::topics::SIM_CLOCK, &c).unwrap();
            if k == 999 {
                log.flush().unwrap();
            }
        }
        log.finish().unwrap();
        let mut bytes = cur.into_inner();
        assert_eq!(readable_prefix(&bytes), (bytes.len(), None));
        // The second chunk's uncompressed size, bit-flipped far past any real chunk.
        let mut chunks = Vec::new();
        let mut at = 8;
        while at + 9 <= bytes.len() - 8 {
            if bytes[at] == 0x06 {
                chunks.push(at);
            }
            at += 9 + u64::from_le_bytes(bytes[at + 1..at + 9].try_into().unwrap()) as usize;
        }
        assert!(chunks.len() >= 2, "{chunks:?}");
        let good = bytes.clone();
        bytes[chunks[1] + 9 + 16 + 6] ^= 0x40;
        let (n, why) = readable_prefix(&bytes);
        assert_eq!(n, chunks[1]);
        assert!(why.unwrap().contains("corrupt"));
        // A flip inside the second chunk's compressed records (its header intact): the prefix
        // stops before it too, and what it gives reads to the end without an error. The
        // message stream would otherwise read the garbage's inner lengths before the CRC.
        for (bit, off) in [(0x01u8, 40usize), (0x80, 200), (0x10, 600)] {
            let mut bytes = good.clone();
            let len = u64::from_le_bytes(bytes[chunks[1] + 1..chunks[1] + 9].try_into().unwrap()) as usize;
            assert!(off < len, "{off} within the chunk's {len} bytes");
            bytes[chunks[1] + 9 + off] ^= bit;
            let (n, why) = readable_prefix(&bytes);
            assert_eq!(n, chunks[1], "flip at {off}: {why:?}");
            assert!(why.unwrap().contains("corrupt"));
            let read: Result<Vec<_>, _> = mcap::MessageStream::new_with_options(&bytes[..n], mcap::read::Options::IgnoreEndMagic | mcap::read::Options::ValidateChunkCrcs).unwrap().collect();
            assert_eq!(read.unwrap().len(), 1000, "every message of the good chunk reads");
        }
    }

    #[test]
    fn log_reads_back_with_schemas_statistics_and_decodable_messages() {
        let mut cur = Cursor::new(Vec::new());
        {
            let mut log = McapLog::new(&mut cur).unwrap();
            let mut meta = BTreeMap::new();
            meta.insert("seed".to_string(), "1".to_string());
            log.metadata("run", meta).unwrap();
            for k in 0..100u64 {
                let mut ft = SensorsFt::default();
                ft.header.seq = k + 1;
                ft.header.publish_ns = k * 1_000_000;
                ft.force_b_n = [k as f64, 0.0, 1.0];
                log.log(&topics::SENSORS_FT, &ft).unwrap();
                let mut t = SimTruth::default();
                t.header.publish_ns = k * 1_000_000;
                t.q_wb = Q_IDENTITY;
                log.log(&topics::SIM_TRUTH, &t).unwrap();
            }
            log.finish().unwrap();
        }
        let bytes = cur.into_inner();
        let summary = mcap::Summary::read(&bytes).unwrap().expect("summary");
        let stats = summary.stats.expect("statistics record");
        assert_eq!(stats.message_count, 200);
        assert_eq!(summary.channels.len(), topics::all().len());
        for ch in summary.channels.values() {
            let s = ch.schema.as_ref().expect("schema on every channel");
            assert_eq!(s.encoding, "ros2msg");
            assert_eq!(ch.message_encoding, "cdr");
        }
        let mut n = 0;
        for m in mcap::MessageStream::new(&bytes).unwrap() {
            let m = m.unwrap();
            let s = m.channel.schema.as_ref().unwrap();
            decode_by_schema(&s.name, &m.data).unwrap();
            if m.channel.topic == "/sensors/ft" {
                let ft = SensorsFt::decode_cdr(&m.data).unwrap();
                assert_eq!(ft.force_b_n[0], (m.sequence - 1) as f64);
            }
            n += 1;
        }
        assert_eq!(n, 200);
    }
}
