//! A buffered byte source that knows its offset, its line and how much is left.

use std::io::{BufRead, BufReader, Read};

use super::error::{Located, Position, ReadProblem, ReadResult, header, io, truncated};

/// Longest header line accepted; a longer one is garbage, not a header.
const MAX_HEADER_LINE: usize = 64 * 1024;

/// A reader over a file body that tracks where it is.
pub(crate) struct Source<R> {
    inner: BufReader<R>,
    offset: u64,
    line: u64,
    len: u64,
}

impl<R: Read> Source<R> {
    /// Wraps `inner`, which holds `len` bytes in all.
    pub(crate) fn new(inner: R, len: u64) -> Self {
        Self {
            inner: BufReader::with_capacity(1 << 20, inner),
            offset: 0,
            line: 0,
            len,
        }
    }

    /// Bytes not yet consumed.
    pub(crate) fn remaining(&self) -> u64 {
        self.len.saturating_sub(self.offset)
    }

    /// The byte position of the next read.
    pub(crate) fn byte(&self) -> Position {
        Position::Byte(self.offset)
    }

    /// The 1-based number of the line last read.
    pub(crate) fn line(&self) -> Position {
        Position::Line(self.line)
    }

    /// Reads one line (without its `\n` or `\r\n`) into `buf`. Returns
    /// `false` at the end of the file. Lines must be UTF-8 (ASCII in practice).
    pub(crate) fn read_line(&mut self, buf: &mut String) -> ReadResult<bool> {
        buf.clear();
        let mut bytes = Vec::new();
        let mut limited = (&mut self.inner).take(MAX_HEADER_LINE as u64 + 1);
        let n = limited
            .read_until(b'\n', &mut bytes)
            .map_err(|e| io(Position::Line(self.line + 1), e))?;
        if n == 0 {
            return Ok(false);
        }
        self.offset += n as u64;
        self.line += 1;
        if n > MAX_HEADER_LINE {
            return Err(header(
                self.line(),
                format!("line longer than {MAX_HEADER_LINE} bytes"),
            ));
        }
        if bytes.last() == Some(&b'\n') {
            bytes.pop();
        }
        if bytes.last() == Some(&b'\r') {
            bytes.pop();
        }
        match String::from_utf8(bytes) {
            Ok(text) => {
                *buf = text;
                Ok(true)
            }
            Err(_) => Err(Located::at(
                self.line(),
                ReadProblem::Value("line is not text (invalid UTF-8)".into()),
            )),
        }
    }

    /// Fills `buf` completely, or reports how much was missing.
    pub(crate) fn read_exact(&mut self, buf: &mut [u8], what: &str) -> ReadResult<()> {
        let at = self.byte();
        if (buf.len() as u64) > self.remaining() {
            return Err(truncated(
                at,
                format!(
                    "{what} needs {} bytes but only {} remain",
                    buf.len(),
                    self.remaining()
                ),
            ));
        }
        self.inner.read_exact(buf).map_err(|e| io(at, e))?;
        self.offset += buf.len() as u64;
        Ok(())
    }

    /// Skips `n` bytes.
    pub(crate) fn skip(&mut self, n: u64, what: &str) -> ReadResult<()> {
        let at = self.byte();
        if n > self.remaining() {
            return Err(truncated(
                at,
                format!(
                    "{what} needs {n} bytes but only {} remain",
                    self.remaining()
                ),
            ));
        }
        let copied = std::io::copy(&mut (&mut self.inner).take(n), &mut std::io::sink())
            .map_err(|e| io(at, e))?;
        self.offset += copied;
        if copied < n {
            return Err(truncated(at, format!("{what}: file ends early")));
        }
        Ok(())
    }
}

/// Scalar types shared by PLY properties and PCD fields.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum Scalar {
    I8,
    U8,
    I16,
    U16,
    I32,
    U32,
    I64,
    U64,
    F32,
    F64,
}

impl Scalar {
    /// Size in bytes.
    pub(crate) fn size(self) -> usize {
        match self {
            Self::I8 | Self::U8 => 1,
            Self::I16 | Self::U16 => 2,
            Self::I32 | Self::U32 | Self::F32 => 4,
            Self::I64 | Self::U64 | Self::F64 => 8,
        }
    }

    /// Whether the values are integers (used for list counts).
    pub(crate) fn is_integer(self) -> bool {
        !matches!(self, Self::F32 | Self::F64)
    }

    /// Decodes one value from the start of `bytes` (which holds at least
    /// [`Scalar::size`] bytes).
    #[inline]
    pub(crate) fn decode(self, bytes: &[u8], big_endian: bool) -> f64 {
        macro_rules! get {
            ($t:ty, $n:expr) => {{
                let mut raw = [0u8; $n];
                raw.copy_from_slice(&bytes[..$n]);
                if big_endian {
                    <$t>::from_be_bytes(raw)
                } else {
                    <$t>::from_le_bytes(raw)
                }
            }};
        }
        match self {
            Self::I8 => f64::from(get!(i8, 1)),
            Self::U8 => f64::from(get!(u8, 1)),
            Self::I16 => f64::from(get!(i16, 2)),
            Self::U16 => f64::from(get!(u16, 2)),
            Self::I32 => f64::from(get!(i32, 4)),
            Self::U32 => f64::from(get!(u32, 4)),
            #[allow(clippy::cast_precision_loss)]
            Self::I64 => get!(i64, 8) as f64,
            #[allow(clippy::cast_precision_loss)]
            Self::U64 => get!(u64, 8) as f64,
            Self::F32 => f64::from(get!(f32, 4)),
            Self::F64 => get!(f64, 8),
        }
    }

    /// Decodes one value as an `f32` without passing through `f64` rounding
    /// twice (an `f32` field is returned bit for bit).
    #[inline]
    pub(crate) fn decode_f32(self, bytes: &[u8], big_endian: bool) -> f32 {
        if self == Self::F32 {
            let mut raw = [0u8; 4];
            raw.copy_from_slice(&bytes[..4]);
            return if big_endian {
                f32::from_be_bytes(raw)
            } else {
                f32::from_le_bytes(raw)
            };
        }
        #[allow(clippy::cast_possible_truncation)]
        let v = self.decode(bytes, big_endian) as f32;
        v
    }

    /// Parses a text token of this type as `f64`, rejecting fractions for
    /// integer types.
    pub(crate) fn parse_text(self, token: &str) -> Option<f64> {
        if self.is_integer() {
            token.parse::<i64>().ok().map(|v| v as f64).or_else(|| {
                // Some writers print unsigned 64-bit values beyond i64.
                token.parse::<u64>().ok().map(|v| v as f64)
            })
        } else {
            parse_float(token)
        }
    }
}

/// Parses a float token, accepting the spellings C writers use for
/// non-finite values (`nan`, `-nan`, `inf`, `-inf`, any case).
pub(crate) fn parse_float(token: &str) -> Option<f64> {
    token.parse::<f64>().ok().or_else(|| {
        let t = token.trim_start_matches(['-', '+']).to_ascii_lowercase();
        match t.as_str() {
            "nan" | "nan(ind)" | "-nan(ind)" | "1.#qnan" | "1.#ind" => Some(f64::NAN),
            "inf" | "infinity" | "1.#inf" => Some(if token.starts_with('-') {
                f64::NEG_INFINITY
            } else {
                f64::INFINITY
            }),
            _ => None,
        }
    })
}

/// Parses a float token straight to `f32` (correctly rounded, as `strtof`).
pub(crate) fn parse_f32(token: &str) -> Option<f32> {
    token.parse::<f32>().ok().or_else(|| {
        #[allow(clippy::cast_possible_truncation)]
        parse_float(token).map(|v| v as f32)
    })
}
