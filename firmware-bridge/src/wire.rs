//! Little-endian field cursors shared by the message modules (crate-private).

use crate::error::DecodeError;
use crate::limits::{AxisLimit, Limits, Watchdog, Workspace};

/// Appends little-endian fields to a fixed buffer.
///
/// Every message's largest encoding is counted into [`crate::MAX_PAYLOAD`], so writes
/// never run out of room; should one ever do (a bug), it is recorded in `overflowed`
/// instead of panicking, and the frame encoder refuses the result.
pub(crate) struct Writer<'a> {
    buf: &'a mut [u8],
    len: usize,
    overflowed: bool,
}

impl<'a> Writer<'a> {
    pub(crate) fn new(buf: &'a mut [u8]) -> Self {
        Self {
            buf,
            len: 0,
            overflowed: false,
        }
    }

    pub(crate) fn bytes(&mut self, bytes: &[u8]) {
        match self.buf.get_mut(self.len..self.len + bytes.len()) {
            Some(slot) => {
                slot.copy_from_slice(bytes);
                self.len += bytes.len();
            }
            None => self.overflowed = true,
        }
    }

    pub(crate) fn u8(&mut self, v: u8) {
        self.bytes(&[v]);
    }

    pub(crate) fn u16(&mut self, v: u16) {
        self.bytes(&v.to_le_bytes());
    }

    pub(crate) fn u32(&mut self, v: u32) {
        self.bytes(&v.to_le_bytes());
    }

    pub(crate) fn u64(&mut self, v: u64) {
        self.bytes(&v.to_le_bytes());
    }

    pub(crate) fn f32(&mut self, v: f32) {
        self.bytes(&v.to_le_bytes());
    }

    pub(crate) fn f32s(&mut self, vs: &[f32]) {
        for &v in vs {
            self.f32(v);
        }
    }

    /// A limits block: `n: u8`, `n` joint axes and the gripper axis as `(min, max,
    /// max_velocity)`, the workspace box, the two speeds and the watchdog times (the body
    /// of ConfigureLimits, and of a Limits report after its kind byte).
    pub(crate) fn limits(&mut self, l: &Limits) {
        self.u8(l.joints.len() as u8);
        for axis in l.joints.iter().chain(core::iter::once(&l.gripper)) {
            self.f32s(&[axis.min, axis.max, axis.max_velocity]);
        }
        self.f32s(&l.workspace.min);
        self.f32s(&l.workspace.max);
        self.f32(l.max_linear_speed);
        self.f32(l.max_angular_speed);
        self.u32(l.watchdog.hold_after_us);
        self.u32(l.watchdog.fault_after_us);
    }

    /// The number of bytes written, or `None` if a write did not fit.
    pub(crate) fn finish(self) -> Option<usize> {
        (!self.overflowed).then_some(self.len)
    }
}

/// Reads little-endian fields from a message body; running short is a
/// [`DecodeError::BadLength`] for the message type being read.
pub(crate) struct Reader<'a> {
    buf: &'a [u8],
    ty: u8,
}

impl<'a> Reader<'a> {
    pub(crate) fn new(ty: u8, body: &'a [u8]) -> Self {
        Self { buf: body, ty }
    }

    fn bad_length(&self) -> DecodeError {
        DecodeError::BadLength { msg_type: self.ty }
    }

    /// The message type this reader reads, for error reports.
    pub(crate) fn msg_type(&self) -> u8 {
        self.ty
    }

    pub(crate) fn array<const N: usize>(&mut self) -> Result<[u8; N], DecodeError> {
        match self.buf.split_first_chunk::<N>() {
            Some((head, rest)) => {
                self.buf = rest;
                Ok(*head)
            }
            None => Err(self.bad_length()),
        }
    }

    pub(crate) fn u8(&mut self) -> Result<u8, DecodeError> {
        Ok(self.array::<1>()?[0])
    }

    pub(crate) fn u16(&mut self) -> Result<u16, DecodeError> {
        self.array().map(u16::from_le_bytes)
    }

    pub(crate) fn u32(&mut self) -> Result<u32, DecodeError> {
        self.array().map(u32::from_le_bytes)
    }

    pub(crate) fn u64(&mut self) -> Result<u64, DecodeError> {
        self.array().map(u64::from_le_bytes)
    }

    pub(crate) fn f32(&mut self) -> Result<f32, DecodeError> {
        self.array().map(f32::from_le_bytes)
    }

    pub(crate) fn f32x3(&mut self) -> Result<[f32; 3], DecodeError> {
        Ok([self.f32()?, self.f32()?, self.f32()?])
    }

    pub(crate) fn f32x4(&mut self) -> Result<[f32; 4], DecodeError> {
        Ok([self.f32()?, self.f32()?, self.f32()?, self.f32()?])
    }

    /// A joint count byte, checked against [`crate::MAX_JOINTS`].
    pub(crate) fn joint_count(&mut self) -> Result<usize, DecodeError> {
        let n = usize::from(self.u8()?);
        if n > crate::MAX_JOINTS {
            return Err(DecodeError::InvalidField { msg_type: self.ty });
        }
        Ok(n)
    }

    fn axis(&mut self) -> Result<AxisLimit, DecodeError> {
        Ok(AxisLimit {
            min: self.f32()?,
            max: self.f32()?,
            max_velocity: self.f32()?,
        })
    }

    /// A limits block (see [`Writer::limits`]); values are not validated here.
    pub(crate) fn limits(&mut self) -> Result<Limits, DecodeError> {
        let n = self.joint_count()?;
        let mut joints = heapless::Vec::new();
        for _ in 0..n {
            let _ = joints.push(self.axis()?); // n <= MAX_JOINTS, checked above
        }
        Ok(Limits {
            joints,
            gripper: self.axis()?,
            workspace: Workspace {
                min: self.f32x3()?,
                max: self.f32x3()?,
            },
            max_linear_speed: self.f32()?,
            max_angular_speed: self.f32()?,
            watchdog: Watchdog {
                hold_after_us: self.u32()?,
                fault_after_us: self.u32()?,
            },
        })
    }

    /// Succeeds only if the whole body was consumed.
    pub(crate) fn finish(self) -> Result<(), DecodeError> {
        if self.buf.is_empty() {
            Ok(())
        } else {
            Err(self.bad_length())
        }
    }
}

/// Body length of a limits block with `n` joints.
pub(crate) const fn limits_len(n: usize) -> usize {
    1 + 12 * n + 12 + 24 + 8 + 8
}
