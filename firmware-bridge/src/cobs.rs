//! Consistent Overhead Byte Stuffing (COBS), the framing layer.
//!
//! COBS rewrites a block of bytes so that it contains no `0x00`; `0x00` then marks the
//! end of a frame on the wire. The encoded block is a sequence of *groups*: a code byte
//! `c` (1..=255) followed by `c - 1` data bytes. Every group with `c < 255` stands for its
//! data bytes followed by one `0x00`, except the last group of the block, whose implied
//! zero is dropped. A group with `c == 255` stands for 254 data bytes and no zero.
//!
//! The overhead is one byte per started 254 bytes of input (and one byte for an empty
//! input), see [`max_encoded_len`].

/// The most bytes [`encode`] can produce for `len` input bytes (not counting the 0x00
/// frame delimiter).
pub const fn max_encoded_len(len: usize) -> usize {
    len + len / 254 + 1
}

/// The output buffer is too small for the result.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct BufferTooSmall;

impl core::fmt::Display for BufferTooSmall {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        f.write_str("output buffer too small")
    }
}

/// COBS-encode `src` into `dst` and return the encoded length. No delimiter is written.
///
/// `dst.len() >= max_encoded_len(src.len())` always suffices.
pub fn encode(src: &[u8], dst: &mut [u8]) -> Result<usize, BufferTooSmall> {
    let mut code_at = 0; // where the open group's code byte goes
    let mut out = 1; // next free output position
    let mut code: u8 = 1; // the open group's code so far
    let mut open = true; // whether a group is open (one is, until a full group closes)
    for &byte in src {
        if !open {
            code_at = out;
            out += 1;
            code = 1;
            open = true;
        }
        if byte == 0 {
            *dst.get_mut(code_at).ok_or(BufferTooSmall)? = code;
            code_at = out;
            out += 1;
            code = 1;
        } else {
            *dst.get_mut(out).ok_or(BufferTooSmall)? = byte;
            out += 1;
            code += 1;
            if code == 0xFF {
                // A full group implies no zero; the next group opens only if more
                // input follows, so 254 bytes encode as `FF` + 254 bytes, no trailer.
                *dst.get_mut(code_at).ok_or(BufferTooSmall)? = code;
                open = false;
            }
        }
    }
    if open {
        *dst.get_mut(code_at).ok_or(BufferTooSmall)? = code;
    }
    Ok(out)
}

/// A malformed COBS block.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
#[non_exhaustive]
pub enum CobsError {
    /// A `0x00` byte inside the block (only legal as the frame delimiter).
    ZeroInBlock,
    /// The block ended inside a group (a code byte promised more data bytes).
    Truncated,
    /// The decoded bytes do not fit the output buffer.
    BufferTooSmall,
}

impl core::fmt::Display for CobsError {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        f.write_str(match self {
            Self::ZeroInBlock => "0x00 inside a COBS block",
            Self::Truncated => "COBS block ends inside a group",
            Self::BufferTooSmall => "decoded COBS block does not fit the buffer",
        })
    }
}

/// Decode one COBS block (without its 0x00 delimiter) from `src` into `dst`, returning
/// the decoded length.
pub fn decode(src: &[u8], dst: &mut [u8]) -> Result<usize, CobsError> {
    let mut stream = StreamDecoder::new();
    let mut len = 0;
    for &byte in src {
        if byte == 0 {
            return Err(CobsError::ZeroInBlock);
        }
        if let Some(out) = stream.push(byte) {
            *dst.get_mut(len).ok_or(CobsError::BufferTooSmall)? = out;
            len += 1;
        }
    }
    stream.finish()?;
    Ok(len)
}

/// Byte-at-a-time COBS decoding, so a serial receiver needs only a buffer for the
/// decoded frame, never one for the encoded form.
#[derive(Clone, Copy, Debug)]
pub(crate) struct StreamDecoder {
    /// Data bytes still to come in the current group.
    remaining: u8,
    /// Whether the group just finished implies a 0x00 (emitted only if another group
    /// follows).
    zero_pending: bool,
}

impl StreamDecoder {
    /// Ready for the first code byte of a block.
    pub(crate) const fn new() -> Self {
        Self {
            remaining: 0,
            zero_pending: false,
        }
    }

    /// Feed one non-zero encoded byte; returns the decoded byte it yields, if any.
    ///
    /// The caller handles `0x00` (the delimiter) itself and calls [`Self::finish`].
    pub(crate) fn push(&mut self, byte: u8) -> Option<u8> {
        if self.remaining == 0 {
            // A code byte: opens a new group, and releases the previous group's zero.
            let out = if self.zero_pending { Some(0) } else { None };
            self.remaining = byte.wrapping_sub(1);
            self.zero_pending = byte != 0xFF;
            out
        } else {
            self.remaining -= 1;
            Some(byte)
        }
    }

    /// The block ended (a delimiter arrived): check it ended on a group boundary, and
    /// get ready for the next block.
    pub(crate) fn finish(&mut self) -> Result<(), CobsError> {
        let complete = self.remaining == 0;
        *self = Self::new();
        if complete {
            Ok(())
        } else {
            Err(CobsError::Truncated)
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn roundtrip(raw: &[u8], encoded: &[u8]) {
        let mut buf = [0u8; 600];
        let n = encode(raw, &mut buf).unwrap();
        assert_eq!(&buf[..n], encoded, "encode {raw:02x?}");
        assert!(n <= max_encoded_len(raw.len()));
        let mut back = [0u8; 600];
        let m = decode(encoded, &mut back).unwrap();
        assert_eq!(&back[..m], raw, "decode {encoded:02x?}");
    }

    #[test]
    fn small_vectors() {
        roundtrip(&[], &[0x01]);
        roundtrip(&[0x00], &[0x01, 0x01]);
        roundtrip(&[0x00, 0x00], &[0x01, 0x01, 0x01]);
        roundtrip(&[0x11, 0x22, 0x00, 0x33], &[0x03, 0x11, 0x22, 0x02, 0x33]);
        roundtrip(&[0x11, 0x22, 0x33, 0x44], &[0x05, 0x11, 0x22, 0x33, 0x44]);
        roundtrip(&[0x11, 0x00, 0x00, 0x00], &[0x02, 0x11, 0x01, 0x01, 0x01]);
    }

    #[test]
    fn long_groups() {
        // 254 non-zero bytes: one full group and nothing after it.
        let raw: [u8; 254] = core::array::from_fn(|i| (i + 1) as u8);
        let mut enc = [0u8; 255];
        enc[0] = 0xFF;
        enc[1..255].copy_from_slice(&raw);
        roundtrip(&raw, &enc);

        // A zero first, then 254 non-zero bytes.
        let mut raw = [0u8; 255];
        raw[1..].copy_from_slice(&enc[1..255]);
        let mut enc2 = [0u8; 256];
        enc2[0] = 0x01;
        enc2[1..].copy_from_slice(&enc);
        roundtrip(&raw, &enc2);

        // 254 non-zero bytes, then a zero: a full group, then two one-byte groups.
        let mut raw = [0u8; 255];
        raw[..254].copy_from_slice(&enc[1..255]);
        let mut enc3 = [0u8; 257];
        enc3[..255].copy_from_slice(&enc);
        enc3[255] = 0x01;
        enc3[256] = 0x01;
        roundtrip(&raw, &enc3);

        // The decoder also accepts the non-canonical empty trailing group.
        let mut back = [0u8; 300];
        let mut padded = [0u8; 256];
        padded[..255].copy_from_slice(&enc);
        padded[255] = 0x01;
        assert_eq!(decode(&padded, &mut back), Ok(254));

        // 255 non-zero bytes: a full group and a group of one byte.
        let raw: [u8; 255] = core::array::from_fn(|i| (i % 255 + 1) as u8);
        let mut enc = [0u8; 257];
        enc[0] = 0xFF;
        enc[1..255].copy_from_slice(&raw[..254]);
        enc[255] = 0x02;
        enc[256] = raw[254];
        roundtrip(&raw, &enc);
    }

    #[test]
    fn rejects_malformed() {
        let mut out = [0u8; 16];
        assert_eq!(decode(&[0x03, 0x11], &mut out), Err(CobsError::Truncated));
        assert_eq!(decode(&[0x02, 0x00], &mut out), Err(CobsError::ZeroInBlock));
        assert_eq!(
            decode(&[0x05, 1, 2, 3, 4], &mut out[..2]),
            Err(CobsError::BufferTooSmall)
        );
    }

    #[test]
    fn encode_reports_small_buffer() {
        let mut out = [0u8; 3];
        assert_eq!(encode(&[1, 2, 3], &mut out), Err(BufferTooSmall));
        assert_eq!(encode(&[1, 2], &mut out), Ok(3));
        assert_eq!(encode(&[], &mut []), Err(BufferTooSmall));
    }
}
