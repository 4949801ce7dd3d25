//! MAVLink 2 on a byte stream (a serial line): frames are found in what the line delivers,
//! however the reads cut it. A frame split over two reads waits for its second half; two
//! frames in one read are both taken; bytes between frames (line noise, a wrong baud rate,
//! MAVLink 1) are skipped and counted.
//!
//! Resynchronisation, as the standard's parsers do it: a start byte whose frame fails its
//! checksum gives up that one byte only and the search goes on from the next, so a false
//! start byte inside noise never swallows the real frame that follows it. A frame whose
//! checksum cannot be checked (a message id the dialect does not define: its CRC_EXTRA is
//! unknown) is skipped whole, as mavlink-router and MAVProxy skip it. Every frame found goes
//! through [`LinkStats::receive`], so a stream's counters are a datagram link's plus
//! [`StreamDeframer::skipped_bytes`].

use super::{FrameError, LinkStats, MavHeader, MavMessage, Signing, IFLAG_SIGNED, SIGNATURE_LEN, STX_V2};

/// The deframer's buffer: room for one longest frame that has begun and a read's worth of
/// bytes behind it (a 921600-baud line delivers ≈ 92 bytes per millisecond).
pub const STREAM_BUFFER: usize = 4096;
/// Header (10) and checksum (2): the shortest frame.
const MIN_FRAME: usize = 12;

/// Finds MAVLink 2 frames in a byte stream. Read from the line straight into
/// [`Self::space`], say how many bytes came with [`Self::filled`], then take frames with
/// [`Self::next`] until it returns None. Allocated once; nothing in it allocates.
pub struct StreamDeframer {
    buf: Box<[u8; STREAM_BUFFER]>,
    /// The unread bytes are `buf[start..end]`.
    start: usize,
    end: usize,
    /// Bytes given up while looking for a frame: noise between frames, start bytes whose
    /// frame did not check, a torn frame's remains. Whole frames skipped (unknown message,
    /// unsigned, ...) are counted in the link's [`LinkStats`], not here.
    pub skipped_bytes: u64,
    /// Reads that left a frame begun but not finished (a frame split over two reads).
    pub split_frames: u64,
}

impl Default for StreamDeframer {
    fn default() -> Self {
        Self::new()
    }
}

impl StreamDeframer {
    pub fn new() -> Self {
        Self { buf: Box::new([0; STREAM_BUFFER]), start: 0, end: 0, skipped_bytes: 0, split_frames: 0 }
    }

    /// Where the next read goes: the free space after the unread bytes (moved to the front
    /// first, so there is always room for at least one longest frame's worth).
    pub fn space(&mut self) -> &mut [u8] {
        if self.start > 0 {
            self.buf.copy_within(self.start..self.end, 0);
            self.end -= self.start;
            self.start = 0;
        }
        // `next` never leaves more than one frame's worth unread; a caller that read again
        // without taking frames could fill it: the oldest bytes are given up (counted), so
        // the space is never empty (an empty read would look like the line's end).
        if self.end == STREAM_BUFFER {
            self.skipped_bytes += self.end as u64;
            self.end = 0;
        }
        &mut self.buf[self.end..]
    }

    /// `n` bytes were read into [`Self::space`].
    pub fn filled(&mut self, n: usize) {
        self.end = (self.end + n).min(STREAM_BUFFER);
    }

    /// Gives up what waits unread (a line that hung up: its torn frame never completes),
    /// counted; the counters stay.
    pub fn clear(&mut self) {
        self.skipped_bytes += self.pending() as u64;
        self.start = 0;
        self.end = 0;
    }

    /// Bytes waiting for the rest of their frame.
    pub fn pending(&self) -> usize {
        self.end - self.start
    }

    /// Copies `bytes` in (for a caller whose bytes are elsewhere, a test's or a fuzzer's);
    /// returns how many fit. Frames must be taken with [`Self::next`] between pushes.
    pub fn push(&mut self, bytes: &[u8]) -> usize {
        let space = self.space();
        let n = bytes.len().min(space.len());
        space[..n].copy_from_slice(&bytes[..n]);
        self.filled(n);
        n
    }

    /// The next valid frame in what has been read, counted in `stats`; None when what is
    /// left is not yet a whole frame (it stays for the next read).
    pub fn next(&mut self, stats: &mut LinkStats, signing: Option<&Signing>) -> Option<(MavHeader, MavMessage)> {
        loop {
            let unread = &self.buf[self.start..self.end];
            let Some(at) = unread.iter().position(|&b| b == STX_V2) else {
                self.skipped_bytes += unread.len() as u64;
                self.start = 0;
                self.end = 0;
                return None;
            };
            self.skipped_bytes += at as u64;
            self.start += at;
            let unread = &self.buf[self.start..self.end];
            if unread.len() < 3 {
                return self.wait();
            }
            let flags = unread[2];
            if flags & !IFLAG_SIGNED != 0 {
                // Not a frame start this link can have: noise that looked like one.
                self.give_up_one();
                continue;
            }
            let len = MIN_FRAME + unread[1] as usize + if flags & IFLAG_SIGNED != 0 { SIGNATURE_LEN } else { 0 };
            if unread.len() < len {
                return self.wait();
            }
            match stats.receive(&unread[..len], signing) {
                Ok(frame) => {
                    self.start += len;
                    return Some(frame);
                }
                // The checksum cannot be checked, or it did and the frame was whole but not
                // for this link: the frame is skipped whole.
                Err(FrameError::UnknownMessage(_) | FrameError::Unsigned { .. } | FrameError::BadSignature { .. } | FrameError::Payload { .. }) => self.start += len,
                // A checksum that fails, a signed frame on a link without a key: this start
                // byte was not a frame's; look again from the next byte.
                Err(_) => self.give_up_one(),
            }
        }
    }

    fn give_up_one(&mut self) {
        self.start += 1;
        self.skipped_bytes += 1;
    }

    /// A frame has begun and the rest is still on the line.
    fn wait(&mut self) -> Option<(MavHeader, MavMessage)> {
        self.split_frames += 1;
        None
    }
}

#[cfg(test)]
mod tests {
    use super::super::MAX_FRAME;
    use super::super::{companion_heartbeat, heartbeat, Sender};
    use super::*;

    fn frames(n: usize) -> Vec<u8> {
        let mut s = Sender::new(1, 1);
        let mut out = Vec::new();
        let mut buf = [0u8; MAX_FRAME];
        for i in 0..n {
            let m = if i % 2 == 0 { heartbeat(0, false) } else { companion_heartbeat() };
            let k = s.frame(&m, &mut buf, None);
            out.extend_from_slice(&buf[..k]);
        }
        out
    }

    fn take_all(d: &mut StreamDeframer, stats: &mut LinkStats) -> usize {
        let mut n = 0;
        while d.next(stats, None).is_some() {
            n += 1;
        }
        n
    }

    #[test]
    fn frames_cut_anywhere_by_the_reads_are_all_found() {
        let bytes = frames(20);
        for cut in [1usize, 2, 3, 7, 11, 12, 13, 25, 64, 500] {
            let (mut d, mut st) = (StreamDeframer::new(), LinkStats::default());
            let mut got = 0;
            for chunk in bytes.chunks(cut) {
                assert_eq!(d.push(chunk), chunk.len());
                got += take_all(&mut d, &mut st);
            }
            assert_eq!(got, 20, "reads of {cut} bytes");
            assert_eq!((d.skipped_bytes, st.errors(), st.sequence_gaps, d.pending()), (0, 0, 0, 0), "reads of {cut} bytes");
        }
        let (mut d, mut st) = (StreamDeframer::new(), LinkStats::default());
        d.push(&bytes[..30]);
        take_all(&mut d, &mut st);
        assert!(d.split_frames > 0, "a frame cut by a read is counted as split");
    }

    #[test]
    fn noise_between_frames_is_skipped_and_counted_and_the_frames_survive() {
        let one = frames(1);
        // Noise with false start bytes in it: one followed by a plausible header, one by
        // flags no frame of this link has, and one at the very end of a read.
        let noise: Vec<u8> = vec![0x00, 0xFD, 9, 0, 0, 0, 0, 0, 0, 0, 0, 0x55, 0xFD, 0x80, 0x11, 0xFE, 0x09, 0xFD];
        let mut bytes = Vec::new();
        for _ in 0..5 {
            bytes.extend_from_slice(&noise);
            bytes.extend_from_slice(&one);
        }
        let (mut d, mut st) = (StreamDeframer::new(), LinkStats::default());
        let mut got = 0;
        for chunk in bytes.chunks(7) {
            d.push(chunk);
            got += take_all(&mut d, &mut st);
        }
        assert_eq!(got, 5, "every frame behind the noise is found");
        assert_eq!(d.skipped_bytes, 5 * noise.len() as u64, "every noise byte is counted");
        assert!(st.crc_errors > 0, "a false start with a plausible header fails its checksum and is counted");
    }

    #[test]
    fn a_torn_frame_is_given_up_and_the_next_one_taken() {
        let bytes = frames(3);
        let k = bytes.len() / 3;
        // The middle frame loses its last 5 bytes (a line that dropped them).
        let mut torn = bytes[..2 * k - 5].to_vec();
        torn.extend_from_slice(&bytes[2 * k..]);
        let (mut d, mut st) = (StreamDeframer::new(), LinkStats::default());
        d.push(&torn);
        assert_eq!(take_all(&mut d, &mut st), 2);
        assert_eq!(d.pending(), 0);
        assert_eq!(st.frames_lost, 1, "the torn frame shows as a sequence gap");
    }

    #[test]
    fn random_bytes_never_panic_and_never_fill_the_buffer() {
        let mut x = 0x1234_5678_u32;
        let (mut d, mut st) = (StreamDeframer::new(), LinkStats::default());
        let mut chunk = [0u8; 97];
        for _ in 0..2000 {
            for b in chunk.iter_mut() {
                x ^= x << 13;
                x ^= x >> 17;
                x ^= x << 5;
                *b = if x.is_multiple_of(7) { STX_V2 } else { x as u8 };
            }
            assert_eq!(d.push(&chunk), chunk.len(), "there is always room for a read");
            take_all(&mut d, &mut st);
            assert!(d.pending() <= MAX_FRAME);
        }
        assert_eq!(st.frames, 0);
        // And a real frame after all that noise is still found.
        let one = frames(1);
        d.push(&one);
        d.push(&one);
        assert!(take_all(&mut d, &mut st) >= 1);
    }
}
