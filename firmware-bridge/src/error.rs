//! Decoding errors.

use core::fmt;

/// Why a frame received from the wire was not delivered as a message.
///
/// The first four variants mean the bytes were damaged or were not a frame (line noise,
/// a partial frame after connecting mid-stream); the decoder has already resynchronised
/// at the next `0x00`. The others come from a frame whose CRC checked, i.e. from a real
/// peer speaking something this side does not understand; a controller answers those
/// with a nak.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
#[non_exhaustive]
pub enum DecodeError {
    /// The bytes between two delimiters are not valid COBS.
    Cobs,
    /// The CRC-32C over the payload does not match the one in the frame.
    Crc,
    /// The frame decodes to fewer bytes than a header and a CRC.
    TooShort,
    /// The frame is longer than [`crate::MAX_FRAME`]; it was skipped up to its delimiter.
    TooLong,
    /// The frame is from a peer speaking another protocol version.
    VersionMismatch {
        /// The version byte the peer sent.
        got: u8,
        /// The message type byte of the frame.
        msg_type: u8,
    },
    /// The message type is not one this direction of the protocol defines.
    UnknownType {
        /// The message type byte of the frame.
        msg_type: u8,
    },
    /// The body length does not match what the message type (and its counts) require.
    BadLength {
        /// The message type byte of the frame.
        msg_type: u8,
    },
    /// A field holds a value its type does not allow (a count above
    /// [`crate::MAX_JOINTS`], an undefined enum value, reserved flag bits set).
    InvalidField {
        /// The message type byte of the frame.
        msg_type: u8,
    },
}

impl DecodeError {
    /// Whether the frame's CRC checked, so the error comes from a real peer (and deserves
    /// a nak) rather than from noise.
    pub const fn is_from_peer(&self) -> bool {
        !matches!(
            self,
            Self::Cobs | Self::Crc | Self::TooShort | Self::TooLong
        )
    }

    /// The message type byte of the offending frame, where the frame was intact enough to
    /// have one.
    pub const fn msg_type(&self) -> Option<u8> {
        match *self {
            Self::VersionMismatch { msg_type, .. }
            | Self::UnknownType { msg_type }
            | Self::BadLength { msg_type }
            | Self::InvalidField { msg_type } => Some(msg_type),
            Self::Cobs | Self::Crc | Self::TooShort | Self::TooLong => None,
        }
    }
}

impl fmt::Display for DecodeError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match *self {
            Self::Cobs => f.write_str("frame is not valid COBS (corrupted bytes)"),
            Self::Crc => f.write_str("frame CRC-32C mismatch (corrupted bytes)"),
            Self::TooShort => f.write_str("frame shorter than header and CRC"),
            Self::TooLong => write!(f, "frame longer than {} bytes", crate::MAX_FRAME),
            Self::VersionMismatch { got, .. } => write!(
                f,
                "peer speaks protocol version {got}, this side speaks {}",
                crate::PROTOCOL_VERSION
            ),
            Self::UnknownType { msg_type } => write!(f, "unknown message type 0x{msg_type:02x}"),
            Self::BadLength { msg_type } => {
                write!(f, "wrong body length for message type 0x{msg_type:02x}")
            }
            Self::InvalidField { msg_type } => {
                write!(f, "invalid field value in message type 0x{msg_type:02x}")
            }
        }
    }
}

#[cfg(feature = "std")]
impl std::error::Error for DecodeError {}
