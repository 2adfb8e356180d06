//! Byte-level encoding of saved maps: little-endian writers and bounds-checked readers of integers, floats (f32 and
//! f16 bit patterns), 4-byte section tags and length-prefixed slices, the CRC-32 of the file frame, and float reads
//! that refuse values the format does not allow.
//!
//! This is a leaf module: it knows bytes, not maps (it depends only on [`crate::error`]).
//!
//! # Who encodes what
//!
//! - **A section belongs to the type whose data it holds.** That type has `encode(&self, &mut Encoder)`, which
//!   writes the section tag and the fields, and `decode(&mut Decoder, context...) -> Result<Self>`, which reads them
//!   back and checks **everything** it read: lengths, ids, and every float against the rule of its field (finite,
//!   and in range where the format implies it). A value that breaks a rule is an [`O2vError::Format`] naming the
//!   section, the field and the offending value; a decoded map never holds a NaN or an infinity.
//!   The sections: `CONF` [`crate::MapConfig`] and `OCTR` [`crate::Octree`] (their codecs sit in
//!   [`crate::persist`], next to the framing), `QUEU` [`crate::features::FeatureQueues`] (in `features.rs`), `INST`
//!   [`crate::RetrievalMap`] (in `retrieval.rs`).
//! - **[`crate::persist`] only frames**: magic, version, payload length, the sections in order, the CRC-32 of the
//!   payload, and the atomic file write.
//! - **Primitives live here** and nowhere else: a section never calls `to_le_bytes` itself.
//!
//! # Primitives
//!
//! All integers and floats are little-endian; floats keep their bit patterns (a save -> load round trip is bit for
//! bit). A slice is a `u64` element count followed by the elements; a reader refuses a count that the remaining
//! bytes cannot hold before allocating anything. Half-precision values are stored as their `u16` bit patterns.
//!
//! ```
//! use o2v_core::codec::{Decoder, Encoder};
//! let mut e = Encoder::default();
//! e.tag(b"DEMO");
//! e.u32(7);
//! e.f32s(&[0.5, -1.0]);
//! let mut d = Decoder::new(&e.buf);
//! d.tag(b"DEMO").unwrap();
//! assert_eq!(d.u32("count").unwrap(), 7);
//! assert_eq!(d.finite_f32s("values").unwrap(), vec![0.5, -1.0]);
//! assert!(d.is_done());
//! ```

use crate::error::{O2vError, Result};
use half::f16;

/// CRC-32 (IEEE 802.3, reflected, polynomial 0xEDB88320) of `data` (slicing-by-8).
///
/// ```
/// assert_eq!(o2v_core::codec::crc32(b"123456789"), 0xCBF4_3926);
/// assert_eq!(o2v_core::codec::crc32(b""), 0);
/// ```
pub fn crc32(data: &[u8]) -> u32 {
    static TABLE: std::sync::OnceLock<[[u32; 256]; 8]> = std::sync::OnceLock::new();
    let t = TABLE.get_or_init(|| {
        let mut t = [[0u32; 256]; 8];
        for i in 0..256u32 {
            let mut c = i;
            for _ in 0..8 {
                c = if c & 1 != 0 { 0xEDB8_8320 ^ (c >> 1) } else { c >> 1 };
            }
            t[0][i as usize] = c;
        }
        for i in 0..256 {
            for k in 1..8 {
                let prev = t[k - 1][i];
                t[k][i] = (prev >> 8) ^ t[0][(prev & 0xff) as usize];
            }
        }
        t
    });
    let mut crc = !0u32;
    let mut chunks = data.chunks_exact(8);
    for c in &mut chunks {
        let low = u32::from_le_bytes([c[0], c[1], c[2], c[3]]) ^ crc;
        let high = u32::from_le_bytes([c[4], c[5], c[6], c[7]]);
        crc = t[7][(low & 0xff) as usize]
            ^ t[6][((low >> 8) & 0xff) as usize]
            ^ t[5][((low >> 16) & 0xff) as usize]
            ^ t[4][(low >> 24) as usize]
            ^ t[3][(high & 0xff) as usize]
            ^ t[2][((high >> 8) & 0xff) as usize]
            ^ t[1][((high >> 16) & 0xff) as usize]
            ^ t[0][(high >> 24) as usize];
    }
    for &b in chunks.remainder() {
        crc = (crc >> 8) ^ t[0][((crc ^ b as u32) & 0xff) as usize];
    }
    !crc
}

/// The kind of one value an [`Encoder`] wrote (see [`Encoder::recording`]).
///
/// ```
/// use o2v_core::codec::FieldKind;
/// assert_eq!(FieldKind::F32s.element_size(), Some(4));
/// assert_eq!(FieldKind::U64.element_size(), None);
/// ```
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum FieldKind {
    /// A 4-byte section tag.
    Tag,
    /// One `u8`.
    U8,
    /// One `u32`.
    U32,
    /// One `u64`.
    U64,
    /// One `i32`.
    I32,
    /// One `f32`.
    F32,
    /// A length-prefixed slice of `u32`.
    U32s,
    /// A length-prefixed slice of `f32`.
    F32s,
    /// A length-prefixed slice of f16 bit patterns.
    F16s,
}

impl FieldKind {
    /// Bytes per element for a slice kind (the 8-byte count prefix not included), `None` for a single value.
    ///
    /// ```
    /// assert_eq!(o2v_core::codec::FieldKind::F16s.element_size(), Some(2));
    /// ```
    pub fn element_size(self) -> Option<usize> {
        match self {
            FieldKind::U32s | FieldKind::F32s => Some(4),
            FieldKind::F16s => Some(2),
            _ => None,
        }
    }
}

/// Where one value lies in an [`Encoder`]'s buffer: bytes `start..end` (a slice's span includes its count prefix).
///
/// ```
/// let mut e = o2v_core::codec::Encoder::recording();
/// e.u8(1);
/// e.u32s(&[1, 2]);
/// let spans = e.layout().unwrap();
/// assert_eq!((spans[1].start, spans[1].end), (1, 1 + 8 + 8));
/// ```
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct FieldSpan {
    /// What was written.
    pub kind: FieldKind,
    /// First byte.
    pub start: usize,
    /// One past the last byte.
    pub end: usize,
}

/// Little-endian binary writer of the saved-map format.
///
/// ```
/// let mut e = o2v_core::codec::Encoder::default();
/// e.u32(1);
/// e.f32(2.0);
/// assert_eq!(e.buf, [1, 0, 0, 0, 0, 0, 0, 64]);
/// ```
#[derive(Default, Debug)]
pub struct Encoder {
    /// Bytes written so far.
    pub buf: Vec<u8>,
    layout: Option<Vec<FieldSpan>>,
}

impl Encoder {
    /// An encoder that also records the [`FieldSpan`] of every value it writes (for structure-aware fuzzing: a
    /// mutator can change one field and rewrite the counts and checksum so the change reaches the decoders).
    ///
    /// ```
    /// let mut e = o2v_core::codec::Encoder::recording();
    /// e.tag(b"ABCD");
    /// assert_eq!(e.layout().unwrap()[0].kind, o2v_core::codec::FieldKind::Tag);
    /// ```
    pub fn recording() -> Self {
        Encoder {
            buf: Vec::new(),
            layout: Some(Vec::new()),
        }
    }

    /// The spans recorded so far, `None` unless made by [`Encoder::recording`].
    ///
    /// ```
    /// assert!(o2v_core::codec::Encoder::default().layout().is_none());
    /// ```
    pub fn layout(&self) -> Option<&[FieldSpan]> {
        self.layout.as_deref()
    }

    #[inline]
    fn record(&mut self, kind: FieldKind, start: usize) {
        if let Some(spans) = &mut self.layout {
            spans.push(FieldSpan {
                kind,
                start,
                end: self.buf.len(),
            });
        }
    }

    /// Append a section tag (4 ASCII bytes).
    ///
    /// ```
    /// let mut e = o2v_core::codec::Encoder::default();
    /// e.tag(b"INST");
    /// assert_eq!(e.buf, b"INST");
    /// ```
    pub fn tag(&mut self, t: &[u8; 4]) {
        let start = self.buf.len();
        self.buf.extend_from_slice(t);
        self.record(FieldKind::Tag, start);
    }

    /// Append a `u8`.
    ///
    /// ```
    /// let mut e = o2v_core::codec::Encoder::default();
    /// e.u8(9);
    /// assert_eq!(e.buf, [9]);
    /// ```
    pub fn u8(&mut self, v: u8) {
        let start = self.buf.len();
        self.buf.push(v);
        self.record(FieldKind::U8, start);
    }

    /// Append a `u32`.
    ///
    /// ```
    /// let mut e = o2v_core::codec::Encoder::default();
    /// e.u32(0x0102_0304);
    /// assert_eq!(e.buf, [4, 3, 2, 1]);
    /// ```
    pub fn u32(&mut self, v: u32) {
        let start = self.buf.len();
        self.buf.extend_from_slice(&v.to_le_bytes());
        self.record(FieldKind::U32, start);
    }

    /// Append a `u64`.
    ///
    /// ```
    /// let mut e = o2v_core::codec::Encoder::default();
    /// e.u64(1 << 32);
    /// assert_eq!(e.buf, [0, 0, 0, 0, 1, 0, 0, 0]);
    /// ```
    pub fn u64(&mut self, v: u64) {
        let start = self.buf.len();
        self.buf.extend_from_slice(&v.to_le_bytes());
        self.record(FieldKind::U64, start);
    }

    /// Append an `i32`.
    ///
    /// ```
    /// let mut e = o2v_core::codec::Encoder::default();
    /// e.i32(-1);
    /// assert_eq!(e.buf, [255; 4]);
    /// ```
    pub fn i32(&mut self, v: i32) {
        let start = self.buf.len();
        self.buf.extend_from_slice(&v.to_le_bytes());
        self.record(FieldKind::I32, start);
    }

    /// Append an `f32` (bit pattern preserved).
    ///
    /// ```
    /// let mut e = o2v_core::codec::Encoder::default();
    /// e.f32(1.0);
    /// assert_eq!(e.buf, 1.0f32.to_le_bytes());
    /// ```
    pub fn f32(&mut self, v: f32) {
        let start = self.buf.len();
        self.buf.extend_from_slice(&v.to_le_bytes());
        self.record(FieldKind::F32, start);
    }

    /// Append a length-prefixed slice of `u32`.
    ///
    /// ```
    /// let mut e = o2v_core::codec::Encoder::default();
    /// e.u32s(&[5]);
    /// assert_eq!(e.buf, [1, 0, 0, 0, 0, 0, 0, 0, 5, 0, 0, 0]);
    /// ```
    pub fn u32s(&mut self, v: &[u32]) {
        let start = self.buf.len();
        self.count(v.len());
        self.buf.reserve(v.len() * 4);
        for &x in v {
            self.buf.extend_from_slice(&x.to_le_bytes());
        }
        self.record(FieldKind::U32s, start);
    }

    /// Append a length-prefixed slice of `f32` (bit patterns preserved).
    ///
    /// ```
    /// let mut e = o2v_core::codec::Encoder::default();
    /// e.f32s(&[f32::NAN]);
    /// assert_eq!(e.buf.len(), 12);
    /// ```
    pub fn f32s(&mut self, v: &[f32]) {
        let start = self.buf.len();
        self.count(v.len());
        self.buf.reserve(v.len() * 4);
        for &x in v {
            self.buf.extend_from_slice(&x.to_le_bytes());
        }
        self.record(FieldKind::F32s, start);
    }

    /// Append a length-prefixed slice of half-precision values as their `u16` bit patterns.
    ///
    /// ```
    /// let mut e = o2v_core::codec::Encoder::default();
    /// e.f16s(&[half::f16::ONE]);
    /// assert_eq!(e.buf[8..], 0x3c00u16.to_le_bytes());
    /// ```
    pub fn f16s(&mut self, v: &[f16]) {
        let start = self.buf.len();
        self.count(v.len());
        self.buf.reserve(v.len() * 2);
        for &x in v {
            self.buf.extend_from_slice(&x.to_bits().to_le_bytes());
        }
        self.record(FieldKind::F16s, start);
    }

    fn count(&mut self, n: usize) {
        self.buf.extend_from_slice(&(n as u64).to_le_bytes());
    }
}

/// Little-endian binary reader of the saved-map format. Every read is bounds-checked; every error is an
/// [`O2vError::Format`] that names the section being read (the last [`Decoder::tag`]) and the field.
///
/// ```
/// let mut d = o2v_core::codec::Decoder::new(&[1, 0]);
/// assert_eq!(d.u8("first").unwrap(), 1);
/// assert!(!d.is_done());
/// let err = d.u32("second").unwrap_err().to_string();
/// assert!(err.contains("second") && err.contains("unexpected end"), "{err}");
/// ```
#[derive(Debug)]
pub struct Decoder<'a> {
    data: &'a [u8],
    pos: usize,
    section: Option<[u8; 4]>,
}

impl<'a> Decoder<'a> {
    /// Decode from `data`.
    ///
    /// ```
    /// assert!(o2v_core::codec::Decoder::new(&[]).is_done());
    /// ```
    pub fn new(data: &'a [u8]) -> Self {
        Decoder {
            data,
            pos: 0,
            section: None,
        }
    }

    /// A format error about `field` of the current section: `section XXXX, field: message`.
    ///
    /// ```
    /// let mut d = o2v_core::codec::Decoder::new(b"CONF");
    /// d.tag(b"CONF").unwrap();
    /// let e = d.error("voxel_size", "is NaN");
    /// assert_eq!(e.to_string(), "map file format error: section CONF, voxel_size: is NaN");
    /// ```
    pub fn error(&self, field: &str, message: impl std::fmt::Display) -> O2vError {
        match self.section {
            Some(s) => O2vError::Format(format!("section {}, {field}: {message}", String::from_utf8_lossy(&s))),
            None => O2vError::Format(format!("{field}: {message}")),
        }
    }

    fn take(&mut self, n: usize, what: &str) -> Result<&'a [u8]> {
        if self.data.len() - self.pos < n {
            return Err(self.error(
                what,
                format!(
                    "unexpected end of data (at byte {} of {}, {n} more needed)",
                    self.pos,
                    self.data.len()
                ),
            ));
        }
        let s = &self.data[self.pos..self.pos + n];
        self.pos += n;
        Ok(s)
    }

    fn array<const N: usize>(&mut self, what: &str) -> Result<[u8; N]> {
        Ok(self.take(N, what)?.try_into().expect("N bytes"))
    }

    /// Whether every byte was consumed.
    ///
    /// ```
    /// let mut d = o2v_core::codec::Decoder::new(&[0]);
    /// d.u8("x").unwrap();
    /// assert!(d.is_done());
    /// ```
    pub fn is_done(&self) -> bool {
        self.pos == self.data.len()
    }

    /// Bytes read so far.
    ///
    /// ```
    /// let mut d = o2v_core::codec::Decoder::new(&[0; 8]);
    /// d.u32("x").unwrap();
    /// assert_eq!(d.position(), 4);
    /// ```
    pub fn position(&self) -> usize {
        self.pos
    }

    /// Expect the section tag `t`; the following errors name this section.
    ///
    /// ```
    /// let mut d = o2v_core::codec::Decoder::new(b"QUEU");
    /// assert!(d.tag(b"INST").unwrap_err().to_string().contains("expected section \"INST\""));
    /// ```
    pub fn tag(&mut self, t: &[u8; 4]) -> Result<()> {
        let got = self.take(4, &format!("the tag of section {}", String::from_utf8_lossy(t)))?;
        if got != t {
            return Err(O2vError::Format(format!(
                "expected section {:?}, found {:?}",
                String::from_utf8_lossy(t),
                String::from_utf8_lossy(got)
            )));
        }
        self.section = Some(*t);
        Ok(())
    }

    /// Read a `u8`.
    ///
    /// ```
    /// assert_eq!(o2v_core::codec::Decoder::new(&[7]).u8("x").unwrap(), 7);
    /// ```
    pub fn u8(&mut self, what: &str) -> Result<u8> {
        Ok(self.take(1, what)?[0])
    }

    /// Read a `u32`.
    ///
    /// ```
    /// assert_eq!(o2v_core::codec::Decoder::new(&[1, 1, 0, 0]).u32("x").unwrap(), 257);
    /// ```
    pub fn u32(&mut self, what: &str) -> Result<u32> {
        Ok(u32::from_le_bytes(self.array(what)?))
    }

    /// Read a `u64`.
    ///
    /// ```
    /// assert_eq!(o2v_core::codec::Decoder::new(&[0, 0, 0, 0, 1, 0, 0, 0]).u64("x").unwrap(), 1 << 32);
    /// ```
    pub fn u64(&mut self, what: &str) -> Result<u64> {
        Ok(u64::from_le_bytes(self.array(what)?))
    }

    /// Read a `u64` that must fit in `usize` (a count or a dimension).
    ///
    /// ```
    /// assert_eq!(o2v_core::codec::Decoder::new(&3u64.to_le_bytes()).usize("feature_dim").unwrap(), 3);
    /// ```
    pub fn usize(&mut self, what: &str) -> Result<usize> {
        let v = self.u64(what)?;
        usize::try_from(v).map_err(|_| self.error(what, format!("{v} does not fit in this platform's usize")))
    }

    /// Read an `i32`.
    ///
    /// ```
    /// assert_eq!(o2v_core::codec::Decoder::new(&[255; 4]).i32("x").unwrap(), -1);
    /// ```
    pub fn i32(&mut self, what: &str) -> Result<i32> {
        Ok(i32::from_le_bytes(self.array(what)?))
    }

    /// Read an `f32`, whatever its value (see [`Decoder::finite_f32`] for the checked read).
    ///
    /// ```
    /// let nan = f32::NAN.to_le_bytes();
    /// assert!(o2v_core::codec::Decoder::new(&nan).f32("x").unwrap().is_nan());
    /// ```
    pub fn f32(&mut self, what: &str) -> Result<f32> {
        Ok(f32::from_le_bytes(self.array(what)?))
    }

    /// Read an `f32` that must be finite.
    ///
    /// ```
    /// let inf = f32::INFINITY.to_le_bytes();
    /// let err = o2v_core::codec::Decoder::new(&inf).finite_f32("depth_max").unwrap_err().to_string();
    /// assert!(err.contains("depth_max") && err.contains("inf"), "{err}");
    /// ```
    pub fn finite_f32(&mut self, what: &str) -> Result<f32> {
        let v = self.f32(what)?;
        if !v.is_finite() {
            return Err(self.error(what, format!("{v} is not finite")));
        }
        Ok(v)
    }

    /// Read a slice count for elements of `elem` bytes; refuses a count the remaining bytes cannot hold.
    fn count(&mut self, elem: usize, what: &str) -> Result<usize> {
        let n = self.u64(what)?;
        let left = (self.data.len() - self.pos) as u64;
        if n.checked_mul(elem as u64).is_none_or(|b| b > left) {
            return Err(self.error(what, format!("length {n} exceeds the remaining {left} bytes")));
        }
        Ok(n as usize)
    }

    /// Read a length-prefixed slice of `u32`.
    ///
    /// ```
    /// let mut e = o2v_core::codec::Encoder::default();
    /// e.u32s(&[3, 4]);
    /// assert_eq!(o2v_core::codec::Decoder::new(&e.buf).u32s("ids").unwrap(), vec![3, 4]);
    /// ```
    pub fn u32s(&mut self, what: &str) -> Result<Vec<u32>> {
        let n = self.count(4, what)?;
        let b = self.take(n * 4, what)?;
        Ok(b.chunks_exact(4)
            .map(|c| u32::from_le_bytes(c.try_into().expect("4 bytes")))
            .collect())
    }

    /// Read a length-prefixed slice of `f32`, whatever the values (see [`Decoder::finite_f32s`]).
    ///
    /// ```
    /// let mut e = o2v_core::codec::Encoder::default();
    /// e.f32s(&[1.5]);
    /// assert_eq!(o2v_core::codec::Decoder::new(&e.buf).f32s("x").unwrap(), vec![1.5]);
    /// ```
    pub fn f32s(&mut self, what: &str) -> Result<Vec<f32>> {
        let n = self.count(4, what)?;
        let b = self.take(n * 4, what)?;
        Ok(b.chunks_exact(4)
            .map(|c| f32::from_le_bytes(c.try_into().expect("4 bytes")))
            .collect())
    }

    /// Read a length-prefixed slice of `f32` that must all be finite; the error names the first bad index.
    ///
    /// ```
    /// let mut e = o2v_core::codec::Encoder::default();
    /// e.f32s(&[1.0, f32::NAN]);
    /// let err = o2v_core::codec::Decoder::new(&e.buf).finite_f32s("weights").unwrap_err().to_string();
    /// assert!(err.contains("weights[1] = NaN"), "{err}");
    /// ```
    pub fn finite_f32s(&mut self, what: &str) -> Result<Vec<f32>> {
        self.f32s_where(what, "finite", f32::is_finite)
    }

    /// Read a length-prefixed slice of `f32` where every value must satisfy `rule` (described by `expected`, e.g.
    /// "finite and >= 0"); the error names the first value that does not.
    ///
    /// ```
    /// let mut e = o2v_core::codec::Encoder::default();
    /// e.f32s(&[1.0, -2.0]);
    /// let mut d = o2v_core::codec::Decoder::new(&e.buf);
    /// let err = d.f32s_where("weights", "finite and >= 0", |w| w.is_finite() && w >= 0.0).unwrap_err();
    /// assert!(err.to_string().contains("weights[1] = -2 (expected finite and >= 0)"), "{err}");
    /// ```
    pub fn f32s_where(&mut self, what: &str, expected: &str, rule: impl Fn(f32) -> bool) -> Result<Vec<f32>> {
        let v = self.f32s(what)?;
        match v.iter().position(|&x| !rule(x)) {
            Some(i) => Err(self.error(what, format!("{what}[{i}] = {} (expected {expected})", v[i]))),
            None => Ok(v),
        }
    }

    /// Read a length-prefixed slice of half-precision values (stored as `u16` bit patterns) that must all be finite.
    ///
    /// ```
    /// let mut e = o2v_core::codec::Encoder::default();
    /// e.f16s(&[half::f16::ONE, half::f16::INFINITY]);
    /// let err = o2v_core::codec::Decoder::new(&e.buf).finite_f16s("rows").unwrap_err().to_string();
    /// assert!(err.contains("rows[1] = inf"), "{err}");
    /// ```
    pub fn finite_f16s(&mut self, what: &str) -> Result<Vec<f16>> {
        let n = self.count(2, what)?;
        let b = self.take(n * 2, what)?;
        let v: Vec<f16> = b
            .chunks_exact(2)
            .map(|c| f16::from_bits(u16::from_le_bytes(c.try_into().expect("2 bytes"))))
            .collect();
        match v.iter().position(|x| !x.is_finite()) {
            Some(i) => Err(self.error(what, format!("{what}[{i}] = {} (expected finite)", v[i]))),
            None => Ok(v),
        }
    }
}
