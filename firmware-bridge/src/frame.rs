//! Frames: `COBS(payload ‖ CRC-32C(payload) as u32 LE) ‖ 0x00`, and the streaming
//! decoder that turns serial-port chunks back into messages.

use core::marker::PhantomData;

use crate::cobs::{self, BufferTooSmall, StreamDecoder};
use crate::crc::{crc32c, Crc32c};
use crate::error::DecodeError;
use crate::{CRC_LEN, HEADER_LEN, MAX_FRAME, MAX_PAYLOAD, PROTOCOL_VERSION};

/// The largest decoded frame: a payload and its CRC.
const MAX_RAW: usize = MAX_PAYLOAD + CRC_LEN;

mod sealed {
    pub trait Sealed {}
    impl Sealed for crate::host_to_controller::HostMessage {}
    impl Sealed for crate::controller_to_host::ControllerMessage {}
}

/// A message of one direction of the protocol: [`crate::HostMessage`] (host →
/// controller) or [`crate::ControllerMessage`] (controller → host).
///
/// Sealed: the set of messages is the protocol, and changes only with its version.
pub trait Message: Sized + sealed::Sealed {
    /// The message type byte (payload byte 1).
    fn msg_type(&self) -> u8;

    /// Write the payload (version byte, type byte, body) into `out`; returns its length.
    fn write_payload(&self, out: &mut [u8; MAX_PAYLOAD]) -> usize;

    /// Parse a payload (version byte, type byte, body), whose CRC was already checked.
    fn read_payload(payload: &[u8]) -> Result<Self, DecodeError>;
}

/// Split a payload into its type byte and body, checking length and version.
pub(crate) fn split_header(payload: &[u8]) -> Result<(u8, &[u8]), DecodeError> {
    match payload {
        [version, msg_type, body @ ..] => {
            if *version != PROTOCOL_VERSION {
                Err(DecodeError::VersionMismatch {
                    got: *version,
                    msg_type: *msg_type,
                })
            } else {
                Ok((*msg_type, body))
            }
        }
        _ => Err(DecodeError::TooShort),
    }
}

/// The payload bytes of a message (no CRC, no COBS).
pub fn encode_payload<M: Message>(msg: &M) -> heapless::Vec<u8, MAX_PAYLOAD> {
    let mut buf = [0u8; MAX_PAYLOAD];
    let len = msg.write_payload(&mut buf);
    let mut out = heapless::Vec::new();
    // Cannot fail: `len <= MAX_PAYLOAD` is the capacity.
    let _ = out.extend_from_slice(&buf[..len]);
    out
}

/// Frame a raw payload: append its CRC, COBS-encode, append the 0x00 delimiter.
/// Returns the frame length written to `out`.
///
/// `out.len() >= MAX_FRAME` suffices for any payload of at most `MAX_PAYLOAD` bytes.
pub fn frame_payload(payload: &[u8], out: &mut [u8]) -> Result<usize, BufferTooSmall> {
    let mut raw = [0u8; MAX_RAW];
    let with_crc = raw
        .get_mut(..payload.len() + CRC_LEN)
        .ok_or(BufferTooSmall)?;
    let (body, crc) = with_crc.split_at_mut(payload.len());
    body.copy_from_slice(payload);
    crc.copy_from_slice(&crc32c(payload).to_le_bytes());
    let n = cobs::encode(with_crc, out)?;
    *out.get_mut(n).ok_or(BufferTooSmall)? = 0x00;
    Ok(n + 1)
}

/// Encode a message as a complete frame (delimiter included) into `out`.
pub fn encode_frame_into<M: Message>(msg: &M, out: &mut [u8]) -> Result<usize, BufferTooSmall> {
    let mut buf = [0u8; MAX_PAYLOAD];
    let len = msg.write_payload(&mut buf);
    frame_payload(&buf[..len], out)
}

/// Encode a message as a complete frame (delimiter included).
pub fn encode_frame<M: Message>(msg: &M) -> heapless::Vec<u8, MAX_FRAME> {
    let mut buf = [0u8; MAX_FRAME];
    // Cannot fail: every payload fits MAX_PAYLOAD and every frame fits MAX_FRAME.
    let len = encode_frame_into(msg, &mut buf).unwrap_or(0);
    let mut out = heapless::Vec::new();
    let _ = out.extend_from_slice(&buf[..len]);
    out
}

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum RxState {
    /// Collecting a frame.
    Receiving,
    /// The frame outgrew the buffer; skip to the next delimiter.
    Overflow,
    /// A frame was just handed out; clear the buffer before the next byte.
    Delivered,
}

/// Streaming frame decoder: bytes in, CRC-checked payloads out.
///
/// Holds one decoded frame (`MAX_PAYLOAD + 4` bytes); COBS is undone byte by byte as
/// data arrives. After any error it resynchronises at the next `0x00`. Empty frames
/// (two delimiters in a row) are skipped silently, so a sender may put an extra `0x00`
/// before a frame to flush a receiver's partial garbage.
#[derive(Clone, Debug)]
pub struct FrameDecoder {
    buf: heapless::Vec<u8, MAX_RAW>,
    cobs: StreamDecoder,
    state: RxState,
    /// Encoded bytes seen since the last delimiter.
    seen: usize,
}

impl Default for FrameDecoder {
    fn default() -> Self {
        Self::new()
    }
}

impl FrameDecoder {
    /// An empty decoder, waiting for the start of a frame.
    pub const fn new() -> Self {
        Self {
            buf: heapless::Vec::new(),
            cobs: StreamDecoder::new(),
            state: RxState::Receiving,
            seen: 0,
        }
    }

    /// Drop any partial frame and start over.
    pub fn reset(&mut self) {
        *self = Self::new();
    }

    /// Feed one byte. At a delimiter, returns the frame's payload (CRC checked and
    /// stripped; valid until the next call) or why the frame was bad.
    pub fn push(&mut self, byte: u8) -> Option<Result<&[u8], DecodeError>> {
        if self.state == RxState::Delivered {
            self.buf.clear();
            self.state = RxState::Receiving;
        }
        if byte != 0x00 {
            self.seen += 1;
            if self.state == RxState::Receiving {
                if let Some(out) = self.cobs.push(byte) {
                    if self.buf.push(out).is_err() {
                        self.state = RxState::Overflow;
                    }
                }
            }
            return None;
        }
        // Delimiter: close the frame.
        let seen = core::mem::replace(&mut self.seen, 0);
        let cobs_ok = self.cobs.finish().is_ok();
        let overflowed = self.state == RxState::Overflow;
        self.state = RxState::Delivered;
        if seen == 0 {
            return None; // empty frame: ignore
        }
        if overflowed {
            return Some(Err(DecodeError::TooLong));
        }
        if !cobs_ok {
            return Some(Err(DecodeError::Cobs));
        }
        Some(check_crc(&self.buf))
    }
}

/// Split a decoded frame into payload and CRC, and check the CRC.
fn check_crc(raw: &[u8]) -> Result<&[u8], DecodeError> {
    if raw.len() < HEADER_LEN + CRC_LEN {
        return Err(DecodeError::TooShort);
    }
    let (payload, crc) = raw.split_at(raw.len() - CRC_LEN);
    let mut expected = Crc32c::new();
    expected.update(payload);
    let got = u32::from_le_bytes([crc[0], crc[1], crc[2], crc[3]]);
    if got == expected.finish() {
        Ok(payload)
    } else {
        Err(DecodeError::Crc)
    }
}

/// Decode one complete frame held in memory (with or without its trailing `0x00`).
pub fn decode_frame<M: Message>(frame: &[u8]) -> Result<M, DecodeError> {
    let block = frame.strip_suffix(&[0x00]).unwrap_or(frame);
    let mut raw = [0u8; MAX_RAW];
    let len = cobs::decode(block, &mut raw).map_err(|e| match e {
        cobs::CobsError::BufferTooSmall => DecodeError::TooLong,
        _ => DecodeError::Cobs,
    })?;
    M::read_payload(check_crc(&raw[..len])?)
}

/// Streaming message decoder for one direction: serial-port chunks in, messages out.
///
/// `M` is the message type this side *receives*: a controller runs
/// `Decoder<HostMessage>`, a host runs `Decoder<ControllerMessage>`.
///
/// ```
/// use firmware_bridge::{encode_frame, Decoder, HostMessage, host_to_controller::Heartbeat};
///
/// let frame = encode_frame(&HostMessage::Heartbeat(Heartbeat { counter: 7 }));
/// let mut rx = Decoder::<HostMessage>::new();
/// // Garbage, a delimiter, then the frame, split at an arbitrary point.
/// let (a, b) = frame.split_at(3);
/// let mut got = Vec::new();
/// for chunk in [&[0x13, 0x37, 0x00][..], a, b] {
///     got.extend(rx.feed(chunk));
/// }
/// assert!(got[0].is_err()); // the garbage, reported
/// assert_eq!(got[1], Ok(HostMessage::Heartbeat(Heartbeat { counter: 7 })));
/// ```
#[derive(Clone, Debug)]
pub struct Decoder<M> {
    frames: FrameDecoder,
    _message: PhantomData<fn() -> M>,
}

impl<M: Message> Default for Decoder<M> {
    fn default() -> Self {
        Self::new()
    }
}

impl<M: Message> Decoder<M> {
    /// An empty decoder.
    pub const fn new() -> Self {
        Self {
            frames: FrameDecoder::new(),
            _message: PhantomData,
        }
    }

    /// Drop any partial frame and start over.
    pub fn reset(&mut self) {
        self.frames.reset();
    }

    /// Feed one byte; at the end of a frame, the message or why there is none.
    pub fn push(&mut self, byte: u8) -> Option<Result<M, DecodeError>> {
        self.frames
            .push(byte)
            .map(|frame| frame.and_then(M::read_payload))
    }

    /// Feed a chunk; the returned iterator yields each message (or error) completed by
    /// the chunk. Bytes the iterator has not reached when it is dropped are *not* fed:
    /// drain it, or use [`Feed::remaining`].
    pub fn feed<'d, 'c>(&'d mut self, chunk: &'c [u8]) -> Feed<'d, 'c, M> {
        Feed {
            decoder: self,
            rest: chunk,
        }
    }
}

/// Iterator over the messages completed by one chunk, from [`Decoder::feed`].
#[derive(Debug)]
pub struct Feed<'d, 'c, M> {
    decoder: &'d mut Decoder<M>,
    rest: &'c [u8],
}

impl<'c, M> Feed<'_, 'c, M> {
    /// The bytes of the chunk not yet fed to the decoder.
    pub fn remaining(&self) -> &'c [u8] {
        self.rest
    }
}

impl<M: Message> Iterator for Feed<'_, '_, M> {
    type Item = Result<M, DecodeError>;

    fn next(&mut self) -> Option<Self::Item> {
        while let Some((&byte, rest)) = self.rest.split_first() {
            self.rest = rest;
            if let Some(result) = self.decoder.push(byte) {
                return Some(result);
            }
        }
        None
    }
}
