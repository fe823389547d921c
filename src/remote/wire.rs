//! msgpack with numpy arrays as openpi encodes them (docs/remote-policy.md, "Encoding").
//!
//! Decoding is our own, over a byte slice, with a budget: a hostile message of a few MiB
//! of one-byte values must not become gigabytes of decoded values, nor recurse deep enough
//! to overflow the stack. Encoding uses `rmpv`'s writer.

use ndarray::{ArrayD, IxDyn};
use rmpv::Value;

/// The deepest nesting a message may have (the protocol's maps are two levels deep).
pub const MAX_DEPTH: usize = 16;

/// Most values (map entries, array items, scalars) one message may hold: the protocol's
/// messages hold tens; arrays travel as single binary values.
pub const MAX_VALUES: usize = 65_536;

/// A message that is not the protocol's msgpack.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("{0}")]
pub struct WireError(pub String);

fn bad(why: impl Into<String>) -> WireError {
    WireError(why.into())
}

/// Packs `value` as msgpack.
pub fn pack(value: &Value) -> Vec<u8> {
    let mut out = Vec::new();
    // Writing to a Vec cannot fail.
    let _ = rmpv::encode::write_value(&mut out, value);
    out
}

/// Unpacks one msgpack value that fills `bytes` exactly.
pub fn unpack(bytes: &[u8]) -> Result<Value, WireError> {
    let mut d = Decoder {
        bytes,
        at: 0,
        values: 0,
    };
    let v = d.value(0)?;
    if d.at != bytes.len() {
        return Err(bad(format!(
            "{} bytes follow the msgpack value that ends at byte {}; one message is one value",
            bytes.len() - d.at,
            d.at
        )));
    }
    Ok(v)
}

struct Decoder<'a> {
    bytes: &'a [u8],
    at: usize,
    values: usize,
}

impl Decoder<'_> {
    fn take(&mut self, n: usize) -> Result<&[u8], WireError> {
        let end = self
            .at
            .checked_add(n)
            .filter(|&e| e <= self.bytes.len())
            .ok_or_else(|| {
                bad(format!(
                    "the message ends at byte {} in the middle of a value that needs {n} more bytes from byte {}",
                    self.bytes.len(),
                    self.at
                ))
            })?;
        let s = &self.bytes[self.at..end];
        self.at = end;
        Ok(s)
    }

    fn be(&mut self, n: usize) -> Result<u64, WireError> {
        Ok(self
            .take(n)?
            .iter()
            .fold(0u64, |acc, &b| (acc << 8) | u64::from(b)))
    }

    fn value(&mut self, depth: usize) -> Result<Value, WireError> {
        self.values += 1;
        if self.values > MAX_VALUES {
            return Err(bad(format!(
                "the message holds more than {MAX_VALUES} values; the protocol's messages hold tens (arrays travel as one binary value each)"
            )));
        }
        if depth > MAX_DEPTH {
            return Err(bad(format!(
                "the message nests deeper than {MAX_DEPTH} levels"
            )));
        }
        let at = self.at;
        let m = self.take(1)?[0];
        Ok(match m {
            0x00..=0x7f => Value::from(m),
            0x80..=0x8f => self.map(usize::from(m & 0x0f), depth)?,
            0x90..=0x9f => self.array(usize::from(m & 0x0f), depth)?,
            0xa0..=0xbf => self.str(usize::from(m & 0x1f))?,
            0xc0 => Value::Nil,
            0xc2 => Value::Boolean(false),
            0xc3 => Value::Boolean(true),
            0xc4..=0xc6 => {
                let n = self.be(1 << (m - 0xc4))? as usize;
                Value::Binary(self.take(n)?.to_vec())
            }
            0xca => Value::F32(f32::from_bits(self.be(4)? as u32)),
            0xcb => Value::F64(f64::from_bits(self.be(8)?)),
            0xcc..=0xcf => Value::from(self.be(1 << (m - 0xcc))?),
            0xd0 => Value::from(self.be(1)? as u8 as i8),
            0xd1 => Value::from(self.be(2)? as u16 as i16),
            0xd2 => Value::from(self.be(4)? as u32 as i32),
            0xd3 => Value::from(self.be(8)? as i64),
            0xd9..=0xdb => {
                let n = self.be(1 << (m - 0xd9))? as usize;
                self.str(n)?
            }
            0xdc | 0xdd => {
                let n = self.be(2 << (m - 0xdc))? as usize;
                self.array(n, depth)?
            }
            0xde | 0xdf => {
                let n = self.be(2 << (m - 0xde))? as usize;
                self.map(n, depth)?
            }
            0xe0..=0xff => Value::from(m as i8),
            0xc1 => return Err(bad(format!("byte 0xc1 at {at} is never used in msgpack"))),
            // 0xc7..=0xc9, 0xd4..=0xd8: extension types, which the protocol does not use.
            _ => {
                return Err(bad(format!(
                    "msgpack extension type (marker 0x{m:02x}) at byte {at}; the protocol uses none"
                )))
            }
        })
    }

    fn str(&mut self, n: usize) -> Result<Value, WireError> {
        let at = self.at;
        let s = std::str::from_utf8(self.take(n)?)
            .map_err(|e| bad(format!("string at byte {at} is not UTF-8: {e}")))?;
        Ok(Value::from(s))
    }

    fn array(&mut self, n: usize, depth: usize) -> Result<Value, WireError> {
        // No capacity from the declared length: it is checked against the bytes one by one.
        let mut items = Vec::new();
        for _ in 0..n {
            items.push(self.value(depth + 1)?);
        }
        Ok(Value::Array(items))
    }

    fn map(&mut self, n: usize, depth: usize) -> Result<Value, WireError> {
        let mut entries = Vec::new();
        for _ in 0..n {
            let k = self.value(depth + 1)?;
            let v = self.value(depth + 1)?;
            entries.push((k, v));
        }
        Ok(Value::Map(entries))
    }
}

/// A map key as text: msgpack str, or bin holding UTF-8 (openpi packs its array markers as
/// Python bytes, which msgpack writes as bin).
pub fn key_text(k: &Value) -> Option<&str> {
    match k {
        Value::String(s) => s.as_str(),
        Value::Binary(b) => std::str::from_utf8(b).ok(),
        _ => None,
    }
}

/// The entry of `map` under `key` (str or bin).
pub fn get<'a>(map: &'a [(Value, Value)], key: &str) -> Option<&'a Value> {
    map.iter()
        .find(|(k, _)| key_text(k) == Some(key))
        .map(|(_, v)| v)
}

/// An element type numpy writes as `dtype.str`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Dtype {
    /// `|u1`.
    U8,
    /// `|b1`.
    Bool,
    /// `<f4`.
    F32,
    /// `<f8`.
    F64,
    /// `<i4`.
    I32,
    /// `<i8`.
    I64,
}

impl Dtype {
    /// numpy's `dtype.str` of this type, little-endian.
    pub fn numpy(self) -> &'static str {
        match self {
            Dtype::U8 => "|u1",
            Dtype::Bool => "|b1",
            Dtype::F32 => "<f4",
            Dtype::F64 => "<f8",
            Dtype::I32 => "<i4",
            Dtype::I64 => "<i8",
        }
    }

    fn size(self) -> usize {
        match self {
            Dtype::U8 | Dtype::Bool => 1,
            Dtype::F32 | Dtype::I32 => 4,
            Dtype::F64 | Dtype::I64 => 8,
        }
    }

    /// Parses numpy's `dtype.str` (byte order `<`, `>`, `|` or `=`); returns the type and
    /// whether its bytes are big-endian.
    fn parse(s: &str) -> Option<(Dtype, bool)> {
        let (order, code) = s.split_at_checked(1)?;
        let t = match code {
            "u1" => Dtype::U8,
            "b1" => Dtype::Bool,
            "f4" => Dtype::F32,
            "f8" => Dtype::F64,
            "i4" => Dtype::I32,
            "i8" => Dtype::I64,
            _ => return None,
        };
        let big = match order {
            "<" | "|" | "=" => false,
            ">" => t.size() > 1,
            _ => return None,
        };
        Some((t, big))
    }
}

/// A numpy array as it travelled: element type, shape and the elements' bytes, checked to
/// agree with each other.
#[derive(Debug, Clone, PartialEq)]
pub struct NdArray {
    /// Element type.
    pub dtype: Dtype,
    /// Shape, C order.
    pub shape: Vec<usize>,
    /// Elements, little-endian, C order (big-endian input is swapped on decoding).
    pub data: Vec<u8>,
}

impl NdArray {
    /// `value` as an array, when it is the openpi array map; `what` names it in errors.
    pub fn from_value(value: &Value, what: &str) -> Result<NdArray, WireError> {
        let map = value.as_map().ok_or_else(|| {
            bad(format!(
                "{what} is a msgpack {}, expected a numpy array (a map with __ndarray__, data, dtype, shape)",
                kind(value)
            ))
        })?;
        if get(map, "__ndarray__").and_then(Value::as_bool) != Some(true) {
            return Err(bad(format!(
                "{what} is a map without __ndarray__ = true, expected a numpy array"
            )));
        }
        if get(map, "zlib").and_then(Value::as_bool) == Some(true) {
            return Err(bad(format!(
                "{what} is zlib-compressed; compressed arrays are not supported, send it uncompressed"
            )));
        }
        let dtype_text = get(map, "dtype").and_then(Value::as_str).ok_or_else(|| {
            bad(format!(
                "{what} has no dtype string (numpy's dtype.str, e.g. \"<f4\")"
            ))
        })?;
        let (dtype, big) = Dtype::parse(dtype_text).ok_or_else(|| {
            bad(format!(
                "{what} has dtype {dtype_text:?}; the protocol's arrays are |u1, |b1, <f4, <f8, <i4 or <i8"
            ))
        })?;
        let shape = get(map, "shape")
            .and_then(Value::as_array)
            .ok_or_else(|| bad(format!("{what} has no shape array")))?
            .iter()
            .map(|d| d.as_u64().and_then(|d| usize::try_from(d).ok()))
            .collect::<Option<Vec<usize>>>()
            .ok_or_else(|| bad(format!("{what}'s shape holds something that is not a size")))?;
        let data = match get(map, "data") {
            Some(Value::Binary(b)) => b,
            _ => return Err(bad(format!("{what} has no binary data"))),
        };
        let count = shape
            .iter()
            .try_fold(1usize, |n, &d| n.checked_mul(d))
            .filter(|&n| n.checked_mul(dtype.size()).is_some())
            .ok_or_else(|| bad(format!("{what}'s shape {shape:?} is too large")))?;
        if count * dtype.size() != data.len() {
            return Err(bad(format!(
                "{what} is {dtype_text} {shape:?}, which is {} bytes, but its data has {}",
                count * dtype.size(),
                data.len()
            )));
        }
        let mut data = data.clone();
        if big {
            for e in data.chunks_exact_mut(dtype.size()) {
                e.reverse();
            }
        }
        Ok(NdArray { dtype, shape, data })
    }

    /// The openpi map of this array.
    pub fn to_value(&self) -> Value {
        // Marker keys as bin: what openpi's Python packer writes, and what its decoder looks up.
        let key = |k: &str| Value::Binary(k.as_bytes().to_vec());
        Value::Map(vec![
            (key("__ndarray__"), Value::Boolean(true)),
            (key("data"), Value::Binary(self.data.clone())),
            (key("dtype"), Value::from(self.dtype.numpy())),
            (
                key("shape"),
                Value::Array(self.shape.iter().map(|&d| Value::from(d)).collect()),
            ),
        ])
    }

    /// A float32 array of `a`.
    pub fn from_f32<D: ndarray::Dimension>(a: ndarray::ArrayView<'_, f32, D>) -> NdArray {
        NdArray {
            dtype: Dtype::F32,
            shape: a.shape().to_vec(),
            data: a.iter().flat_map(|v| v.to_le_bytes()).collect(),
        }
    }

    /// A uint8 array of `a`.
    pub fn from_u8<D: ndarray::Dimension>(a: ndarray::ArrayView<'_, u8, D>) -> NdArray {
        NdArray {
            dtype: Dtype::U8,
            shape: a.shape().to_vec(),
            data: a.iter().copied().collect(),
        }
    }

    /// The elements as float32: float32 as is, float64 rounded (a Python client's default
    /// float type); other types are refused, naming `what`.
    pub fn to_f32(&self, what: &str) -> Result<ArrayD<f32>, WireError> {
        let values: Vec<f32> = match self.dtype {
            Dtype::F32 => self
                .data
                .chunks_exact(4)
                .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
                .collect(),
            Dtype::F64 => self
                .data
                .chunks_exact(8)
                .map(|b| {
                    let mut e = [0u8; 8];
                    e.copy_from_slice(b);
                    f64::from_le_bytes(e) as f32
                })
                .collect(),
            other => {
                return Err(bad(format!(
                    "{what} is {}, expected float32 (<f4) or float64 (<f8)",
                    other.numpy()
                )))
            }
        };
        ArrayD::from_shape_vec(IxDyn(&self.shape), values).map_err(|e| bad(format!("{what}: {e}")))
    }

    /// The elements as uint8; other types are refused, naming `what`.
    pub fn to_u8(&self, what: &str) -> Result<ArrayD<u8>, WireError> {
        if self.dtype != Dtype::U8 {
            return Err(bad(format!(
                "{what} is {}, expected uint8 (|u1) RGB",
                self.dtype.numpy()
            )));
        }
        ArrayD::from_shape_vec(IxDyn(&self.shape), self.data.clone())
            .map_err(|e| bad(format!("{what}: {e}")))
    }
}

/// A number from a msgpack int, float or numpy scalar (`__npgeneric__`).
pub fn number(value: &Value) -> Option<f64> {
    match value {
        Value::Integer(i) => i.as_f64(),
        Value::F32(f) => Some(f64::from(*f)),
        Value::F64(f) => Some(*f),
        Value::Map(m) if get(m, "__npgeneric__").and_then(Value::as_bool) == Some(true) => {
            get(m, "data").and_then(number)
        }
        _ => None,
    }
}

/// A non-negative integer from a msgpack int or an integer numpy scalar.
pub fn unsigned(value: &Value) -> Option<u64> {
    match value {
        Value::Integer(i) => i.as_u64(),
        Value::Map(m) if get(m, "__npgeneric__").and_then(Value::as_bool) == Some(true) => {
            get(m, "data").and_then(unsigned)
        }
        _ => None,
    }
}

/// What kind of msgpack value `v` is, for messages.
pub fn kind(v: &Value) -> &'static str {
    match v {
        Value::Nil => "nil",
        Value::Boolean(_) => "bool",
        Value::Integer(_) => "int",
        Value::F32(_) | Value::F64(_) => "float",
        Value::String(_) => "str",
        Value::Binary(_) => "bin",
        Value::Array(_) => "array",
        Value::Map(_) => "map",
        Value::Ext(..) => "ext",
    }
}

/// A msgpack map with str keys.
pub fn map(entries: Vec<(&str, Value)>) -> Value {
    Value::Map(
        entries
            .into_iter()
            .map(|(k, v)| (Value::from(k), v))
            .collect(),
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn arrays_round_trip_with_bin_marker_keys() {
        let a = ndarray::arr2(&[[1.0f32, -2.5], [3.0, 0.0]]);
        let v = NdArray::from_f32(a.view()).to_value();
        let bytes = pack(&v);
        // fixmap of 4, then bin8 of 11 bytes: "__ndarray__".
        assert_eq!(&bytes[..3], &[0x84, 0xc4, 11]);
        let back = NdArray::from_value(&unpack(&bytes).unwrap(), "x").unwrap();
        assert_eq!(back.to_f32("x").unwrap(), a.into_dyn());
    }

    #[test]
    fn str_marker_keys_and_big_endian_are_accepted() {
        let v = map(vec![
            ("__ndarray__", Value::Boolean(true)),
            ("data", Value::Binary(vec![0x3f, 0x80, 0, 0])),
            ("dtype", Value::from(">f4")),
            ("shape", Value::Array(vec![Value::from(1u8)])),
        ]);
        let a = NdArray::from_value(&v, "x").unwrap();
        assert_eq!(a.to_f32("x").unwrap().as_slice().unwrap(), &[1.0]);
    }

    #[test]
    fn lies_about_sizes_are_errors_not_allocations() {
        // array32 claiming 4 billion items, then nothing.
        let e = unpack(&[0xdd, 0xff, 0xff, 0xff, 0xff]).unwrap_err();
        assert!(e.0.contains("ends at byte 5"), "{e}");
        // bin32 claiming 4 GiB.
        assert!(unpack(&[0xc6, 0xff, 0xff, 0xff, 0xff, 0]).is_err());
        // Many one-byte values.
        let mut many = vec![0xdd, 0x00, 0x10, 0x00, 0x00];
        many.extend(std::iter::repeat_n(0xc0, 0x10_0000));
        assert!(unpack(&many).unwrap_err().0.contains("more than"));
        // Deep nesting.
        let deep = vec![0x91; 1000];
        assert!(unpack(&deep).unwrap_err().0.contains("deeper"));
        // Trailing bytes, extension types, reserved byte.
        assert!(unpack(&[0xc0, 0xc0]).is_err());
        assert!(unpack(&[0xd4, 1, 2]).is_err());
        assert!(unpack(&[0xc1]).is_err());
    }

    #[test]
    fn shape_and_data_must_agree() {
        let mut a = NdArray::from_f32(ndarray::arr1(&[1.0f32, 2.0]).view());
        a.shape = vec![3];
        let e = NdArray::from_value(&a.to_value(), "state").unwrap_err();
        assert!(e.0.contains("state is <f4 [3], which is 12 bytes"), "{e}");
        a.shape = vec![usize::MAX, 2];
        assert!(NdArray::from_value(&a.to_value(), "s").is_err());
        let u = NdArray::from_u8(ndarray::arr1(&[1u8]).view());
        assert!(u
            .to_f32("state")
            .unwrap_err()
            .0
            .contains("expected float32"));
    }

    /// The worked example of docs/remote-policy.md, byte for byte, both ways.
    #[test]
    fn the_documented_example_is_what_we_write_and_read() {
        let doc = include_str!("../../docs/remote-policy.md");
        let block = doc
            .split("```hex")
            .nth(1)
            .and_then(|b| b.split("```").next())
            .expect("a ```hex block in docs/remote-policy.md");
        let bytes: Vec<u8> = block
            .split_whitespace()
            .map(|h| u8::from_str_radix(h, 16).expect("hex byte"))
            .collect();
        let ours = pack(&map(vec![
            (
                "observation/state",
                NdArray::from_f32(ndarray::arr1(&[0.5f32, -1.0]).view()).to_value(),
            ),
            ("prompt", Value::from("reach")),
        ]));
        assert_eq!(ours, bytes);
        let v = unpack(&bytes).unwrap();
        let m = v.as_map().unwrap();
        let state = NdArray::from_value(get(m, "observation/state").unwrap(), "state").unwrap();
        assert_eq!(
            state.to_f32("state").unwrap().as_slice().unwrap(),
            &[0.5, -1.0]
        );
        assert_eq!(get(m, "prompt").and_then(Value::as_str), Some("reach"));
    }

    #[test]
    fn every_scalar_kind_decodes() {
        for (bytes, want) in [
            (vec![0x05], 5.0),
            (vec![0xff], -1.0),
            (vec![0xd0, 0x80], -128.0),
            (vec![0xcd, 0x01, 0x00], 256.0),
            (vec![0xcb, 0x3f, 0xf8, 0, 0, 0, 0, 0, 0], 1.5),
            (vec![0xca, 0x3f, 0xc0, 0, 0], 1.5),
        ] {
            assert_eq!(number(&unpack(&bytes).unwrap()), Some(want), "{bytes:?}");
        }
    }
}
