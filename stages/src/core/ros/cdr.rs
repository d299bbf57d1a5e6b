//! OMG CDR (XCDR1), the wire format of ROS 2 messages, as far as ROS 2 plain messages need:
//! a 4-byte encapsulation header (`00 00` big-endian or `00 01` little-endian, then two
//! option bytes), primitives aligned to their size relative to the end of that header,
//! strings as a `u32` length that counts a trailing NUL, sequences as a `u32` count.
//!
//! The reader never panics on malformed input: every read is bounds-checked and returns a
//! [`CdrError`] naming the byte offset.

/// Why a CDR payload could not be decoded.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum CdrError {
    /// The payload ended early.
    #[error("CDR payload truncated: needed {needed} bytes at offset {offset}, {len} in total")]
    Truncated {
        /// Bytes needed.
        needed: usize,
        /// Offset of the read (after the encapsulation header).
        offset: usize,
        /// Payload length.
        len: usize,
    },
    /// The encapsulation header is not plain CDR.
    #[error("unsupported CDR encapsulation {0:02x?} (expected plain CDR, 00 00 or 00 01)")]
    Encapsulation([u8; 2]),
    /// A string is not valid UTF-8 or lacks its NUL.
    #[error("invalid CDR string at offset {0}")]
    BadString(usize),
    /// A length field is larger than the payload could hold.
    #[error("CDR sequence length {count} at offset {offset} exceeds the payload")]
    BadLength {
        /// The claimed count.
        count: u64,
        /// Where.
        offset: usize,
    },
}

/// A bounds-checked CDR reader.
pub struct CdrReader<'a> {
    data: &'a [u8],
    pos: usize,
    little: bool,
}

impl<'a> CdrReader<'a> {
    /// Start reading a payload that begins with its encapsulation header.
    ///
    /// # Errors
    /// If the header is missing or not plain CDR.
    pub fn new(payload: &'a [u8]) -> Result<Self, CdrError> {
        let head = payload.get(..4).ok_or(CdrError::Truncated {
            needed: 4,
            offset: 0,
            len: payload.len(),
        })?;
        let little = match [head[0], head[1]] {
            [0, 0] => false,
            [0, 1] => true,
            other => return Err(CdrError::Encapsulation(other)),
        };
        Ok(Self {
            data: &payload[4..],
            pos: 0,
            little,
        })
    }
    /// Current offset after the header.
    pub fn position(&self) -> usize {
        self.pos
    }
    /// Bytes left.
    pub fn remaining(&self) -> usize {
        self.data.len().saturating_sub(self.pos)
    }
    fn align(&mut self, n: usize) {
        let pad = (n - self.pos % n) % n;
        self.pos = (self.pos + pad).min(self.data.len().max(self.pos));
    }
    fn take(&mut self, n: usize) -> Result<&'a [u8], CdrError> {
        let end = self
            .pos
            .checked_add(n)
            .filter(|e| *e <= self.data.len())
            .ok_or(CdrError::Truncated {
                needed: n,
                offset: self.pos,
                len: self.data.len(),
            })?;
        let s = &self.data[self.pos..end];
        self.pos = end;
        Ok(s)
    }
    fn fixed<const N: usize>(&mut self) -> Result<[u8; N], CdrError> {
        self.align(N);
        let s = self.take(N)?;
        let mut b = [0u8; N];
        b.copy_from_slice(s);
        if !self.little {
            b.reverse();
        }
        Ok(b)
    }
    /// A `uint8`.
    ///
    /// # Errors
    /// If truncated.
    pub fn u8(&mut self) -> Result<u8, CdrError> {
        Ok(self.take(1)?[0])
    }
    /// A `bool`.
    ///
    /// # Errors
    /// If truncated.
    pub fn bool(&mut self) -> Result<bool, CdrError> {
        Ok(self.u8()? != 0)
    }
    /// A `uint32`.
    ///
    /// # Errors
    /// If truncated.
    pub fn u32(&mut self) -> Result<u32, CdrError> {
        Ok(u32::from_le_bytes(self.fixed::<4>()?))
    }
    /// An `int32`.
    ///
    /// # Errors
    /// If truncated.
    pub fn i32(&mut self) -> Result<i32, CdrError> {
        Ok(i32::from_le_bytes(self.fixed::<4>()?))
    }
    /// A `float64`.
    ///
    /// # Errors
    /// If truncated.
    pub fn f64(&mut self) -> Result<f64, CdrError> {
        Ok(f64::from_le_bytes(self.fixed::<8>()?))
    }
    /// A sequence length, checked against the bytes left given each element's minimum size.
    ///
    /// # Errors
    /// If truncated or impossible.
    pub fn seq_len(&mut self, min_elem_bytes: usize) -> Result<usize, CdrError> {
        let offset = self.pos;
        let n = self.u32()? as usize;
        if n.saturating_mul(min_elem_bytes.max(1)) > self.remaining() && min_elem_bytes > 0 {
            return Err(CdrError::BadLength {
                count: n as u64,
                offset,
            });
        }
        Ok(n)
    }
    /// A `string`.
    ///
    /// # Errors
    /// If truncated or not UTF-8.
    pub fn string(&mut self) -> Result<String, CdrError> {
        let offset = self.pos;
        let n = self.seq_len(1)?;
        let bytes = self.take(n)?;
        let body = match bytes.split_last() {
            Some((0, body)) => body,
            None => &[][..],
            Some(_) => return Err(CdrError::BadString(offset)),
        };
        String::from_utf8(body.to_vec()).map_err(|_| CdrError::BadString(offset))
    }
    /// A `uint8[]` as a borrowed slice.
    ///
    /// # Errors
    /// If truncated.
    pub fn bytes(&mut self) -> Result<&'a [u8], CdrError> {
        let n = self.seq_len(1)?;
        self.take(n)
    }
}

/// A CDR writer (little-endian).
pub struct CdrWriter {
    buf: Vec<u8>,
}

impl Default for CdrWriter {
    fn default() -> Self {
        Self::new()
    }
}

impl CdrWriter {
    /// A writer with the little-endian encapsulation header written.
    pub fn new() -> Self {
        Self {
            buf: vec![0, 1, 0, 0],
        }
    }
    fn align(&mut self, n: usize) {
        let pos = self.buf.len() - 4;
        let pad = (n - pos % n) % n;
        self.buf.extend(std::iter::repeat_n(0u8, pad));
    }
    /// Write a `uint8`.
    pub fn u8(&mut self, v: u8) {
        self.buf.push(v);
    }
    /// Write a `bool`.
    pub fn bool(&mut self, v: bool) {
        self.buf.push(u8::from(v));
    }
    /// Write a `uint32`.
    pub fn u32(&mut self, v: u32) {
        self.align(4);
        self.buf.extend_from_slice(&v.to_le_bytes());
    }
    /// Write an `int32`.
    pub fn i32(&mut self, v: i32) {
        self.align(4);
        self.buf.extend_from_slice(&v.to_le_bytes());
    }
    /// Write a `float64`.
    pub fn f64(&mut self, v: f64) {
        self.align(8);
        self.buf.extend_from_slice(&v.to_le_bytes());
    }
    /// Write a `string`.
    pub fn string(&mut self, s: &str) {
        self.u32(u32::try_from(s.len() + 1).unwrap_or(u32::MAX));
        self.buf.extend_from_slice(s.as_bytes());
        self.buf.push(0);
    }
    /// Write a `uint8[]`.
    pub fn bytes(&mut self, b: &[u8]) {
        self.u32(u32::try_from(b.len()).unwrap_or(u32::MAX));
        self.buf.extend_from_slice(b);
    }
    /// The payload.
    pub fn finish(self) -> Vec<u8> {
        self.buf
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn round_trip_with_alignment() {
        let mut w = CdrWriter::new();
        w.u8(7);
        w.f64(1.5);
        w.string("map");
        w.u32(42);
        w.bytes(&[1, 2, 3]);
        w.bool(true);
        let b = w.finish();
        // u8 at 0, pad to 8, f64 at 8..16, string len at 16, "map\0" 20..24, u32 at 24.
        assert_eq!(b.len(), 4 + 28 + 4 + 3 + 1);
        let mut r = CdrReader::new(&b).unwrap();
        assert_eq!(r.u8().unwrap(), 7);
        assert_eq!(r.f64().unwrap(), 1.5);
        assert_eq!(r.string().unwrap(), "map");
        assert_eq!(r.u32().unwrap(), 42);
        assert_eq!(r.bytes().unwrap(), &[1, 2, 3]);
        assert!(r.bool().unwrap());
        assert!(matches!(r.u8(), Err(CdrError::Truncated { .. })));
    }

    #[test]
    fn big_endian_and_bad_input() {
        let b = [0u8, 0, 0, 0, 0, 0, 0, 5];
        assert_eq!(CdrReader::new(&b).unwrap().u32().unwrap(), 5);
        assert!(matches!(
            CdrReader::new(&[0, 7, 0, 0]),
            Err(CdrError::Encapsulation(_))
        ));
        assert!(CdrReader::new(&[0]).is_err());
        // A sequence claiming more elements than bytes.
        let mut w = CdrWriter::new();
        w.u32(1_000_000);
        let b = w.finish();
        assert!(matches!(
            CdrReader::new(&b).unwrap().bytes(),
            Err(CdrError::BadLength { .. })
        ));
    }
}
