//! OMG CDR (XCDR1 plain, the encoding ROS 2 and rosbag2 use): a 4-byte encapsulation header
//! (`00 01 00 00` little-endian, `00 00 00 00` big-endian), then the fields in order, each primitive
//! aligned to its own size counted from the end of that header. Strings are a `u32` length that
//! counts a terminating NUL, the bytes, the NUL; sequences a `u32` count, then the elements; fixed
//! arrays the elements alone. Only what the few message types of `ros` need.

/// Why a CDR payload could not be read.
#[derive(Debug, thiserror::Error, PartialEq)]
pub enum CdrError {
    #[error("CDR payload shorter than its 4-byte encapsulation header")]
    NoHeader,
    #[error("CDR encapsulation {0:#04x} is not plain CDR (0x00 big-endian, 0x01 little-endian)")]
    Encapsulation(u8),
    #[error("CDR payload ends inside {field} (needs {need} bytes at offset {at}, has {len})")]
    Truncated {
        field: &'static str,
        at: usize,
        need: usize,
        len: usize,
    },
    #[error("CDR string {field} is not NUL-terminated UTF-8")]
    BadString { field: &'static str },
}

/// Builds a little-endian CDR payload.
pub struct CdrWriter {
    buf: Vec<u8>,
}

impl CdrWriter {
    pub fn with_capacity(bytes: usize) -> Self {
        let mut buf = Vec::with_capacity(bytes + 64);
        buf.extend_from_slice(&[0x00, 0x01, 0x00, 0x00]);
        CdrWriter { buf }
    }

    fn align(&mut self, size: usize) {
        let pad = (size - (self.buf.len() - 4) % size) % size;
        self.buf.resize(self.buf.len() + pad, 0);
    }

    pub fn u8(&mut self, v: u8) {
        self.buf.push(v);
    }

    pub fn bool(&mut self, v: bool) {
        self.buf.push(v as u8);
    }

    pub fn u32(&mut self, v: u32) {
        self.align(4);
        self.buf.extend_from_slice(&v.to_le_bytes());
    }

    pub fn i32(&mut self, v: i32) {
        self.align(4);
        self.buf.extend_from_slice(&v.to_le_bytes());
    }

    pub fn f32(&mut self, v: f32) {
        self.align(4);
        self.buf.extend_from_slice(&v.to_le_bytes());
    }

    pub fn f64(&mut self, v: f64) {
        self.align(8);
        self.buf.extend_from_slice(&v.to_le_bytes());
    }

    pub fn string(&mut self, s: &str) {
        self.u32(s.len() as u32 + 1);
        self.buf.extend_from_slice(s.as_bytes());
        self.buf.push(0);
    }

    /// `uint8[]`: count, then the bytes.
    pub fn bytes(&mut self, b: &[u8]) {
        self.u32(b.len() as u32);
        self.buf.extend_from_slice(b);
    }

    /// `float64[]`: count, then the values.
    pub fn f64_seq(&mut self, v: &[f64]) {
        self.u32(v.len() as u32);
        self.f64_array(v);
    }

    /// `float64[N]`: the values alone.
    pub fn f64_array(&mut self, v: &[f64]) {
        for &x in v {
            self.f64(x);
        }
    }

    pub fn finish(self) -> Vec<u8> {
        self.buf
    }
}

/// Reads a CDR payload of either byte order, borrowing byte sequences from it.
pub struct CdrReader<'a> {
    data: &'a [u8],
    at: usize,
    little: bool,
}

impl<'a> CdrReader<'a> {
    pub fn new(data: &'a [u8]) -> Result<Self, CdrError> {
        if data.len() < 4 {
            return Err(CdrError::NoHeader);
        }
        let little = match data[1] {
            0x00 => false,
            0x01 => true,
            other => return Err(CdrError::Encapsulation(other)),
        };
        Ok(CdrReader {
            data,
            at: 4,
            little,
        })
    }

    fn take(&mut self, field: &'static str, align: usize, n: usize) -> Result<&'a [u8], CdrError> {
        let pad = (align - (self.at - 4) % align) % align;
        let start = self.at + pad;
        let end = start.checked_add(n).filter(|&e| e <= self.data.len());
        let Some(end) = end else {
            return Err(CdrError::Truncated {
                field,
                at: start - 4,
                need: n,
                len: self.data.len() - 4,
            });
        };
        self.at = end;
        Ok(&self.data[start..end])
    }

    fn word<const N: usize>(&mut self, field: &'static str) -> Result<[u8; N], CdrError> {
        let mut w: [u8; N] = self.take(field, N, N)?.try_into().expect("N bytes taken");
        if !self.little {
            w.reverse();
        }
        Ok(w)
    }

    pub fn u8(&mut self, field: &'static str) -> Result<u8, CdrError> {
        Ok(self.take(field, 1, 1)?[0])
    }

    pub fn bool(&mut self, field: &'static str) -> Result<bool, CdrError> {
        Ok(self.u8(field)? != 0)
    }

    pub fn u32(&mut self, field: &'static str) -> Result<u32, CdrError> {
        Ok(u32::from_le_bytes(self.word(field)?))
    }

    pub fn i32(&mut self, field: &'static str) -> Result<i32, CdrError> {
        Ok(i32::from_le_bytes(self.word(field)?))
    }

    pub fn f64(&mut self, field: &'static str) -> Result<f64, CdrError> {
        Ok(f64::from_le_bytes(self.word(field)?))
    }

    pub fn string(&mut self, field: &'static str) -> Result<String, CdrError> {
        let n = self.u32(field)? as usize;
        if n == 0 {
            return Ok(String::new()); // some writers send an empty string as length 0
        }
        let b = self.take(field, 1, n)?;
        match b.split_last() {
            Some((0, text)) => std::str::from_utf8(text)
                .map(str::to_owned)
                .map_err(|_| CdrError::BadString { field }),
            _ => Err(CdrError::BadString { field }),
        }
    }

    /// `uint8[]`, borrowed from the payload.
    pub fn bytes(&mut self, field: &'static str) -> Result<&'a [u8], CdrError> {
        let n = self.u32(field)? as usize;
        self.take(field, 1, n)
    }

    pub fn f64_seq(&mut self, field: &'static str) -> Result<Vec<f64>, CdrError> {
        let n = self.u32(field)? as usize;
        if n > self.data.len() / 8 {
            return Err(CdrError::Truncated {
                field,
                at: self.at - 4,
                need: n * 8,
                len: self.data.len() - 4,
            });
        }
        (0..n).map(|_| self.f64(field)).collect()
    }

    pub fn f64_array<const N: usize>(&mut self, field: &'static str) -> Result<[f64; N], CdrError> {
        let mut out = [0.0; N];
        for v in &mut out {
            *v = self.f64(field)?;
        }
        Ok(out)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn fields_are_aligned_from_the_end_of_the_header() {
        let mut w = CdrWriter::with_capacity(0);
        w.u8(7);
        w.u32(0x0102_0304);
        w.u8(1);
        w.f64(1.5);
        let b = w.finish();
        // header, u8 at 0, pad to 4, u32 at 4..8, u8 at 8, pad to 16, f64 at 16..24
        assert_eq!(b.len(), 4 + 24);
        assert_eq!(&b[..4], &[0, 1, 0, 0]);
        assert_eq!(&b[8..12], &0x0102_0304u32.to_le_bytes());
        assert_eq!(&b[20..28], &1.5f64.to_le_bytes());
        let mut r = CdrReader::new(&b).unwrap();
        assert_eq!(r.u8("a").unwrap(), 7);
        assert_eq!(r.u32("b").unwrap(), 0x0102_0304);
        assert_eq!(r.u8("c").unwrap(), 1);
        assert_eq!(r.f64("d").unwrap(), 1.5);
    }

    #[test]
    fn strings_and_sequences_round_trip() {
        let mut w = CdrWriter::with_capacity(0);
        w.string("left_camera");
        w.bytes(&[1, 2, 3]);
        w.f64_seq(&[0.1, -0.2]);
        w.f64_array(&[1.0, 2.0, 3.0]);
        let b = w.finish();
        let mut r = CdrReader::new(&b).unwrap();
        assert_eq!(r.string("s").unwrap(), "left_camera");
        assert_eq!(r.bytes("b").unwrap(), &[1, 2, 3]);
        assert_eq!(r.f64_seq("d").unwrap(), vec![0.1, -0.2]);
        assert_eq!(r.f64_array::<3>("k").unwrap(), [1.0, 2.0, 3.0]);
    }

    #[test]
    fn big_endian_payloads_are_read() {
        let mut b = vec![0, 0, 0, 0];
        b.extend_from_slice(&42u32.to_be_bytes());
        b.extend_from_slice(&[0; 4]);
        b.extend_from_slice(&2.25f64.to_be_bytes());
        let mut r = CdrReader::new(&b).unwrap();
        assert_eq!(r.u32("n").unwrap(), 42);
        assert_eq!(r.f64("x").unwrap(), 2.25);
    }

    #[test]
    fn a_short_payload_names_the_field() {
        let mut w = CdrWriter::with_capacity(0);
        w.bytes(&[9; 100]);
        let mut b = w.finish();
        b.truncate(50);
        let err = CdrReader::new(&b).unwrap().bytes("data").unwrap_err();
        assert!(
            matches!(
                err,
                CdrError::Truncated {
                    field: "data",
                    need: 100,
                    ..
                }
            ),
            "{err}"
        );
        assert_eq!(
            CdrReader::new(&[0, 3, 0, 0]).err(),
            Some(CdrError::Encapsulation(3))
        );
        let mut no_nul = CdrWriter::with_capacity(0);
        no_nul.u32(2);
        no_nul.u8(b'a');
        no_nul.u8(b'b');
        let b = no_nul.finish();
        assert!(CdrReader::new(&b).unwrap().string("frame_id").is_err());
    }
}
