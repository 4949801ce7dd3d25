//! `omav log recover`: a log whose writer died (a recorder SIGKILLed, a power cut) has no
//! summary, no footer and maybe a torn last chunk, so indexed readers (Foxglove, the `mcap`
//! CLI's `info`, `mcap.reader.make_reader(...).iter_messages()`) read it as empty or refuse
//! it. Its whole chunks are still good: this reads them in order, up to the first record that
//! does not read (or whose CRC fails), and writes them into a new, indexed file with the same
//! channels, schemas and metadata.

use mcap::read::{LinearReader, MessageStream, Options};
use mcap::records::Record;
use mcap::{Compression, WriteOptions, Writer};
use std::io::{Seek, Write};

/// What a recovery kept, and why it stopped.
#[derive(Debug, Clone, PartialEq, Eq, Default)]
pub struct Recovered {
    pub messages: u64,
    pub metadata: u64,
    /// The first and the last message's log time (ns), if any was kept.
    pub first_log_ns: Option<u64>,
    pub last_log_ns: Option<u64>,
    /// The reader's error where it stopped (None: the file read to its end).
    pub stopped_at: Option<String>,
}

/// Why a recovery failed outright.
#[derive(Debug)]
pub enum RecoverError {
    /// Not an MCAP file at all (no magic at its start).
    NotMcap,
    /// Writing the recovered file failed.
    Write(mcap::McapError),
}

impl std::fmt::Display for RecoverError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            RecoverError::NotMcap => write!(f, "not an MCAP file (no MCAP magic at its start)"),
            RecoverError::Write(e) => write!(f, "cannot write the recovered file: {e}"),
        }
    }
}

impl std::error::Error for RecoverError {}

/// Copies every message and metadata record of `bytes` that reads, in order, into `out` as
/// a finished, indexed MCAP (zstd chunks, as the recorder writes them).
pub fn recover<W: Write + Seek>(bytes: &[u8], out: W) -> Result<Recovered, RecoverError> {
    if !bytes.starts_with(mcap::MAGIC) {
        return Err(RecoverError::NotMcap);
    }
    let opts = WriteOptions::new().profile("ros2").compression(Some(Compression::Zstd)).compression_threads(crate::COMPRESSION_THREADS).chunk_size(Some(crate::CHUNK_SIZE_BYTES));
    let mut w = Writer::with_options(out, opts).map_err(RecoverError::Write)?;
    let mut r = Recovered::default();
    // Whole records with sane chunk headers only (see `readable_prefix`).
    let (n, torn) = crate::readable_prefix(bytes);
    let bytes = &bytes[..n];
    // Metadata records sit between the chunks; a torn record ends the scan.
    if let Ok(records) = LinearReader::new_with_options(bytes, Options::IgnoreEndMagic.into()) {
        for rec in records {
            match rec {
                Ok(Record::Metadata(m)) => {
                    w.write_metadata(&m).map_err(RecoverError::Write)?;
                    r.metadata += 1;
                }
                Ok(_) => {}
                Err(_) => break,
            }
        }
    }
    match MessageStream::new_with_options(bytes, Options::IgnoreEndMagic | Options::ValidateChunkCrcs) {
        Ok(stream) => {
            for m in stream {
                match m {
                    Ok(m) => {
                        w.write(&m).map_err(RecoverError::Write)?;
                        r.messages += 1;
                        r.first_log_ns.get_or_insert(m.log_time);
                        r.last_log_ns = Some(m.log_time);
                    }
                    Err(e) => {
                        r.stopped_at = Some(e.to_string());
                        break;
                    }
                }
            }
        }
        Err(e) => r.stopped_at = Some(e.to_string()),
    }
    if r.stopped_at.is_none() {
        r.stopped_at = torn;
    }
    w.finish().map_err(RecoverError::Write)?;
    Ok(r)
}

#[cfg(test)]
mod tests {
    use super::*;
    use omav_messages::topics as t;

    /// A log of `n` clocks, flushed (a chunk closed) every `per_chunk`, never finished.
    fn killed_log(n: u64, per_chunk: u64) -> Vec<u8> {
        let mut cur = std::io::Cursor::new(Vec::new());
        {
            let mut log = crate::McapLog::new(&mut cur).unwrap();
            log.metadata("run", [("seed".to_string(), "3".to_string())].into()).unwrap();
            for k in 0..n {
                let c = omav_messages::SimClock { header: omav_messages::Header { seq: k, stamp_ns: k * 1_000_000, origin_ns: 0, publish_ns: k * 1_000_000 }, tick: k, dt_ns: 1_000_000 };
                log.log(&t::SIM_CLOCK, &c).unwrap();
                if (k + 1) % per_chunk == 0 {
                    log.flush().unwrap();
                }
            }
            std::mem::forget(log); // killed: no summary, no footer
        }
        cur.into_inner()
    }

    #[test]
    fn a_killed_log_is_recovered_up_to_its_last_whole_chunk() {
        let mut bytes = killed_log(2500, 1000);
        assert!(mcap::Summary::read(&bytes).map(|s| s.is_none()).unwrap_or(true), "no summary in a killed log");
        // The torn end: half of what the writer had buffered past the last flush.
        bytes.truncate(bytes.len() - 7);
        let mut out = std::io::Cursor::new(Vec::new());
        let r = recover(&bytes, &mut out).unwrap();
        assert_eq!(r.messages, 2000, "the two whole chunks, not the torn third: {r:?}");
        assert_eq!(r.metadata, 1);
        assert_eq!((r.first_log_ns, r.last_log_ns), (Some(0), Some(1999 * 1_000_000)));
        let out = out.into_inner();
        let summary = mcap::Summary::read(&out).unwrap().expect("the recovered file is indexed");
        assert_eq!(summary.stats.unwrap().message_count, 2000);
        assert_eq!(mcap::MessageStream::new(&out).unwrap().count(), 2000);
    }

    #[test]
    fn a_file_that_is_not_mcap_is_refused() {
        assert!(matches!(recover(b"not an mcap", std::io::Cursor::new(Vec::new())), Err(RecoverError::NotMcap)));
    }
}
