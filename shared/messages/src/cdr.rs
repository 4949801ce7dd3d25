//! A minimal OMG CDR (XCDR1, little endian) writer and reader: the encoding ROS 2 uses on the
//! wire and in MCAP files (`message_encoding = "cdr"`).
//!
//! Only what our fixed-size messages need: primitives, fixed arrays and nested structs. CDR
//! aligns every primitive to its own size (at most 8) relative to the first byte after the
//! 4-byte encapsulation header; fixed arrays carry no length prefix.

/// The 4-byte encapsulation header for CDR little endian (`CDR_LE`), options 0.
pub const CDR_LE_HEADER: [u8; 4] = [0x00, 0x01, 0x00, 0x00];

/// Appends CDR bytes to a caller-owned buffer (reused across messages: no allocation once the
/// buffer has grown to the largest message).
pub struct CdrWriter<'a> {
    buf: &'a mut Vec<u8>,
    start: usize,
}

impl<'a> CdrWriter<'a> {
    /// Clears `buf` and writes the encapsulation header.
    pub fn new(buf: &'a mut Vec<u8>) -> Self {
        buf.clear();
        buf.extend_from_slice(&CDR_LE_HEADER);
        let start = buf.len();
        Self { buf, start }
    }

    fn align(&mut self, n: usize) {
        let off = self.buf.len() - self.start;
        let pad = (n - off % n) % n;
        for _ in 0..pad {
            self.buf.push(0);
        }
    }

    pub fn f64(&mut self, v: f64) {
        self.align(8);
        self.buf.extend_from_slice(&v.to_le_bytes());
    }
    pub fn u64(&mut self, v: u64) {
        self.align(8);
        self.buf.extend_from_slice(&v.to_le_bytes());
    }
    pub fn i64(&mut self, v: i64) {
        self.align(8);
        self.buf.extend_from_slice(&v.to_le_bytes());
    }
    pub fn u32(&mut self, v: u32) {
        self.align(4);
        self.buf.extend_from_slice(&v.to_le_bytes());
    }
    pub fn u8(&mut self, v: u8) {
        self.buf.push(v);
    }
    pub fn i32(&mut self, v: i32) {
        self.align(4);
        self.buf.extend_from_slice(&v.to_le_bytes());
    }
    pub fn f32(&mut self, v: f32) {
        self.align(4);
        self.buf.extend_from_slice(&v.to_le_bytes());
    }
    /// A CDR string: its length with the terminating NUL (u32), its bytes, the NUL. (The
    /// standard ROS 2 types of the log's scene channels have them; ours do not.)
    pub fn string(&mut self, s: &str) {
        self.u32(s.len() as u32 + 1);
        self.buf.extend_from_slice(s.as_bytes());
        self.buf.push(0);
    }
    /// A sequence's element count; its elements follow.
    pub fn sequence_len(&mut self, n: usize) {
        self.u32(n as u32);
    }
}

/// Why a CDR buffer could not be decoded.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum CdrError {
    /// The buffer ended before the message did.
    Truncated,
    /// The encapsulation header is not CDR little endian.
    BadHeader([u8; 4]),
    /// Bytes were left over after the message.
    TrailingBytes(usize),
}

impl core::fmt::Display for CdrError {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        match self {
            CdrError::Truncated => write!(f, "CDR buffer truncated"),
            CdrError::BadHeader(h) => write!(f, "CDR encapsulation header {h:02x?} is not CDR_LE"),
            CdrError::TrailingBytes(n) => write!(f, "{n} bytes left after the CDR message"),
        }
    }
}

impl std::error::Error for CdrError {}

/// Reads CDR bytes written by [`CdrWriter`] (or any XCDR1 little-endian writer).
pub struct CdrReader<'a> {
    data: &'a [u8],
    pos: usize,
}

impl<'a> CdrReader<'a> {
    /// Checks the encapsulation header and positions after it.
    pub fn new(buf: &'a [u8]) -> Result<Self, CdrError> {
        if buf.len() < 4 {
            return Err(CdrError::Truncated);
        }
        let h = [buf[0], buf[1], buf[2], buf[3]];
        if h[0] != 0 || h[1] != 1 {
            return Err(CdrError::BadHeader(h));
        }
        Ok(Self { data: &buf[4..], pos: 0 })
    }

    fn take(&mut self, n: usize) -> Result<&'a [u8], CdrError> {
        let pad = (n - self.pos % n) % n;
        let s = self.pos + pad;
        let e = s + n;
        if e > self.data.len() {
            return Err(CdrError::Truncated);
        }
        self.pos = e;
        Ok(&self.data[s..e])
    }

    pub fn f64(&mut self) -> Result<f64, CdrError> {
        Ok(f64::from_le_bytes(self.take(8)?.try_into().unwrap()))
    }
    pub fn u64(&mut self) -> Result<u64, CdrError> {
        Ok(u64::from_le_bytes(self.take(8)?.try_into().unwrap()))
    }
    pub fn i64(&mut self) -> Result<i64, CdrError> {
        Ok(i64::from_le_bytes(self.take(8)?.try_into().unwrap()))
    }
    pub fn u32(&mut self) -> Result<u32, CdrError> {
        Ok(u32::from_le_bytes(self.take(4)?.try_into().unwrap()))
    }
    pub fn u8(&mut self) -> Result<u8, CdrError> {
        Ok(self.take(1)?[0])
    }

    /// Fails unless every byte was consumed (CDR may pad the end to 4 bytes: allowed).
    pub fn finish(self) -> Result<(), CdrError> {
        let left = self.data.len() - self.pos;
        if left >= 4 || (left > 0 && self.data[self.pos..].iter().any(|b| *b != 0)) {
            return Err(CdrError::TrailingBytes(left));
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn alignment_is_relative_to_the_payload_start() {
        let mut buf = Vec::new();
        let mut w = CdrWriter::new(&mut buf);
        w.u8(7);
        w.f64(1.5);
        w.u32(9);
        // header 4 + u8 1 + pad 7 + f64 8 + u32 4
        assert_eq!(buf.len(), 24);
        assert_eq!(&buf[0..4], &CDR_LE_HEADER);
        assert_eq!(buf[4], 7);
        assert!(buf[5..12].iter().all(|b| *b == 0));
        let mut r = CdrReader::new(&buf).unwrap();
        assert_eq!(r.u8().unwrap(), 7);
        assert_eq!(r.f64().unwrap(), 1.5);
        assert_eq!(r.u32().unwrap(), 9);
        r.finish().unwrap();
    }

    #[test]
    fn truncated_and_bad_header_are_errors() {
        assert_eq!(CdrReader::new(&[0, 1]).err(), Some(CdrError::Truncated));
        assert!(matches!(CdrReader::new(&[1, 0, 0, 0]).err(), Some(CdrError::BadHeader(_))));
        let mut r = CdrReader::new(&[0, 1, 0, 0, 1, 2]).unwrap();
        assert_eq!(r.u32().err(), Some(CdrError::Truncated));
    }
}
