//! CRC-32C (Castagnoli), the integrity check appended to every frame.
//!
//! Parameters, in the usual catalogue notation:
//!
//! | width | poly (normal) | poly (reflected) | init | refin | refout | xorout | check ("123456789") |
//! |---|---|---|---|---|---|---|---|
//! | 32 | `0x1EDC6F41` | `0x82F63B78` | `0xFFFFFFFF` | true | true | `0xFFFFFFFF` | `0xE3069283` |
//!
//! The table is computed at compile time (1 KiB of flash); the per-byte loop is one
//! table lookup, so a C firmware can copy the same approach or use its MCU's CRC unit
//! where that unit supports the Castagnoli polynomial.

/// The reflected CRC-32C polynomial.
pub const POLY_REFLECTED: u32 = 0x82F6_3B78;

/// CRC-32C of the ASCII bytes `"123456789"`, the catalogue check value.
pub const CHECK: u32 = 0xE306_9283;

/// Lookup table: the CRC register after shifting one byte `i` through it.
const TABLE: [u32; 256] = build_table();

const fn build_table() -> [u32; 256] {
    let mut table = [0u32; 256];
    let mut i = 0;
    while i < 256 {
        let mut crc = i as u32;
        let mut bit = 0;
        while bit < 8 {
            crc = if crc & 1 != 0 {
                (crc >> 1) ^ POLY_REFLECTED
            } else {
                crc >> 1
            };
            bit += 1;
        }
        table[i] = crc;
        i += 1;
    }
    table
}

/// An incremental CRC-32C computation, for data that arrives in pieces.
#[derive(Clone, Copy, Debug)]
pub struct Crc32c {
    register: u32,
}

impl Crc32c {
    /// A fresh computation (register preset to `0xFFFFFFFF`).
    pub const fn new() -> Self {
        Self {
            register: 0xFFFF_FFFF,
        }
    }

    /// Feed `bytes` into the computation.
    pub fn update(&mut self, bytes: &[u8]) {
        let mut crc = self.register;
        for &byte in bytes {
            crc = TABLE[((crc ^ u32::from(byte)) & 0xFF) as usize] ^ (crc >> 8);
        }
        self.register = crc;
    }

    /// The CRC of everything fed so far (final XOR applied).
    pub const fn finish(&self) -> u32 {
        self.register ^ 0xFFFF_FFFF
    }
}

impl Default for Crc32c {
    fn default() -> Self {
        Self::new()
    }
}

/// CRC-32C of `bytes` in one call.
pub fn crc32c(bytes: &[u8]) -> u32 {
    let mut crc = Crc32c::new();
    crc.update(bytes);
    crc.finish()
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Bit-at-a-time reference, written straight from the parameters above.
    fn bitwise(bytes: &[u8]) -> u32 {
        let mut crc = 0xFFFF_FFFFu32;
        for &b in bytes {
            crc ^= u32::from(b);
            for _ in 0..8 {
                let mask = (crc & 1).wrapping_neg();
                crc = (crc >> 1) ^ (POLY_REFLECTED & mask);
            }
        }
        !crc
    }

    #[test]
    fn catalogue_check_value() {
        assert_eq!(crc32c(b"123456789"), CHECK);
        assert_eq!(bitwise(b"123456789"), CHECK);
    }

    #[test]
    fn empty_input() {
        assert_eq!(crc32c(&[]), 0);
    }

    #[test]
    fn known_vectors() {
        // 32 bytes of zeros and of 0xFF: values from the iSCSI specification's examples.
        assert_eq!(crc32c(&[0u8; 32]), 0x8A91_36AA);
        assert_eq!(crc32c(&[0xFFu8; 32]), 0x62A8_AB43);
        let ascending: [u8; 32] = core::array::from_fn(|i| i as u8);
        assert_eq!(crc32c(&ascending), 0x46DD_794E);
    }

    #[test]
    fn incremental_equals_one_shot() {
        let data: [u8; 100] = core::array::from_fn(|i| (i * 37 + 11) as u8);
        for split in 0..data.len() {
            let mut crc = Crc32c::new();
            crc.update(&data[..split]);
            crc.update(&data[split..]);
            assert_eq!(crc.finish(), crc32c(&data));
            assert_eq!(crc.finish(), bitwise(&data));
        }
    }
}
