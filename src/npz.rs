//! `.npz` / `.npy` files: the one-shot `infer` command's observation, language, noise and
//! result, and the bundle's instruction embeddings.
//!
//! Every array is read by [`read_npy`] here, which believes nothing a header says before
//! checking it: the claimed shape must account for exactly the bytes the file (or the zip
//! member's directory entry) holds, must be what the caller expects where the bundle says so,
//! and must fit in memory, all before anything is allocated. Members may be stored
//! (`np.savez`) or deflated (`np.savez_compressed`); anything else is named and refused.

use std::{
    fs::File,
    io::{Read, Seek},
    path::Path,
};

use ndarray::{arr0, Array3, Array4, ArrayD, IxDyn, ShapeBuilder};
use ndarray_npy::NpzWriter;

use crate::{
    bundle::{Dims, Language, MOTION_COMPONENTS},
    policy::{Chunk, Noise, Observation, MAX_CANDIDATES},
};

/// A problem with an input or output file, naming the file and the array.
#[derive(Debug, thiserror::Error)]
#[error("{path}: {problem}")]
pub struct NpzError {
    /// The file.
    pub path: String,
    /// What is wrong.
    pub problem: String,
}

fn err(path: &Path, problem: impl Into<String>) -> NpzError {
    NpzError {
        path: path.display().to_string(),
        problem: problem.into(),
    }
}

/// Longest `.npy` header read (numpy writes well under 1 KiB; version 1 allows 64 KiB).
const MAX_HEADER: u64 = 1 << 20;

/// Most a deflate stream can expand (1032:1 is deflate's ceiling), plus slack for tiny members.
const MAX_DEFLATE_RATIO: u64 = 1032;

/// An element type an array can be read as.
pub trait Element: Sized + Clone + Copy + 'static {
    /// For messages: `float32`.
    const NAME: &'static str;
    /// Bytes per element.
    const SIZE: usize;
    /// Whether the `descr` (without byte order) is this type: `f4`, `u1`, `b1`.
    const KIND: &'static str;
    /// Decodes one element.
    fn decode(bytes: &[u8], big_endian: bool) -> Result<Self, String>;
}

impl Element for f32 {
    const NAME: &'static str = "float32";
    const SIZE: usize = 4;
    const KIND: &'static str = "f4";
    fn decode(b: &[u8], big: bool) -> Result<Self, String> {
        let a = [b[0], b[1], b[2], b[3]];
        Ok(if big {
            f32::from_be_bytes(a)
        } else {
            f32::from_le_bytes(a)
        })
    }
}

impl Element for u8 {
    const NAME: &'static str = "uint8";
    const SIZE: usize = 1;
    const KIND: &'static str = "u1";
    fn decode(b: &[u8], _: bool) -> Result<Self, String> {
        Ok(b[0])
    }
}

impl Element for bool {
    const NAME: &'static str = "bool";
    const SIZE: usize = 1;
    const KIND: &'static str = "b1";
    fn decode(b: &[u8], _: bool) -> Result<Self, String> {
        match b[0] {
            0 => Ok(false),
            1 => Ok(true),
            v => Err(format!("holds the byte {v}, which is not a bool (0 or 1)")),
        }
    }
}

/// What an `.npy` header says.
#[derive(Debug, Clone, PartialEq)]
struct Header {
    descr: String,
    fortran: bool,
    shape: Vec<usize>,
    /// Bytes from the start of the array to its data.
    data_offset: u64,
}

/// Reads and parses an `.npy` header from `r`.
fn read_header(r: &mut impl Read) -> Result<Header, String> {
    let mut pre = [0u8; 10];
    r.read_exact(&mut pre)
        .map_err(|e| format!("is not an .npy array (too short for its header: {e})"))?;
    if &pre[..6] != b"\x93NUMPY" {
        return Err("is not an .npy array (it does not start with \\x93NUMPY)".into());
    }
    let (len, prefix) = match pre[6] {
        1 => (u64::from(u16::from_le_bytes([pre[8], pre[9]])), 10u64),
        2 | 3 => {
            let mut more = [0u8; 2];
            r.read_exact(&mut more)
                .map_err(|e| format!("has a truncated .npy header: {e}"))?;
            (
                u64::from(u32::from_le_bytes([pre[8], pre[9], more[0], more[1]])),
                12u64,
            )
        }
        v => {
            return Err(format!(
                ".npy format version {v} is not supported (1 to 3 are)"
            ))
        }
    };
    if len > MAX_HEADER {
        return Err(format!(
            "claims an .npy header of {len} bytes; headers are at most {MAX_HEADER} bytes, the file is corrupt"
        ));
    }
    let mut text = Vec::new();
    r.take(len)
        .read_to_end(&mut text)
        .map_err(|e| format!("cannot read its .npy header: {e}"))?;
    if (text.len() as u64) < len {
        return Err(format!(
            "has a truncated .npy header ({} of {len} bytes)",
            text.len()
        ));
    }
    let text = String::from_utf8_lossy(&text);
    let (descr, fortran, shape) =
        parse_dict(&text).map_err(|e| format!("has an unreadable .npy header ({e}): {text:?}"))?;
    Ok(Header {
        descr,
        fortran,
        shape,
        data_offset: prefix + len,
    })
}

/// Parses numpy's header dict: `{'descr': '<f4', 'fortran_order': False, 'shape': (2, 3), }`.
fn parse_dict(text: &str) -> Result<(String, bool, Vec<usize>), String> {
    let mut p = Parser {
        s: text.trim().as_bytes(),
        i: 0,
    };
    p.expect(b'{')?;
    let (mut descr, mut fortran, mut shape) = (None, None, None);
    loop {
        p.ws();
        if p.eat(b'}') {
            break;
        }
        let key = p.string()?;
        p.ws();
        p.expect(b':')?;
        p.ws();
        match key.as_str() {
            "descr" => {
                if p.peek() == Some(b'[') {
                    return Err("structured dtypes are not supported".into());
                }
                descr = Some(p.string()?);
            }
            "fortran_order" => fortran = Some(p.boolean()?),
            "shape" => shape = Some(p.tuple()?),
            other => return Err(format!("unknown key {other:?}")),
        }
        p.ws();
        if !p.eat(b',') {
            p.ws();
            p.expect(b'}')?;
            break;
        }
    }
    Ok((
        descr.ok_or("no 'descr'")?,
        fortran.ok_or("no 'fortran_order'")?,
        shape.ok_or("no 'shape'")?,
    ))
}

struct Parser<'a> {
    s: &'a [u8],
    i: usize,
}

impl Parser<'_> {
    fn peek(&self) -> Option<u8> {
        self.s.get(self.i).copied()
    }
    fn ws(&mut self) {
        while self.peek().is_some_and(|c| c.is_ascii_whitespace()) {
            self.i += 1;
        }
    }
    fn eat(&mut self, c: u8) -> bool {
        if self.peek() == Some(c) {
            self.i += 1;
            true
        } else {
            false
        }
    }
    fn expect(&mut self, c: u8) -> Result<(), String> {
        if self.eat(c) {
            Ok(())
        } else {
            Err(format!("expected {:?} at byte {}", c as char, self.i))
        }
    }
    fn string(&mut self) -> Result<String, String> {
        let q = self.peek().filter(|&c| c == b'\'' || c == b'"');
        let q = q.ok_or_else(|| format!("expected a string at byte {}", self.i))?;
        self.i += 1;
        let start = self.i;
        while self.peek().is_some_and(|c| c != q) {
            self.i += 1;
        }
        let out = String::from_utf8_lossy(&self.s[start..self.i]).into_owned();
        self.expect(q)?;
        Ok(out)
    }
    fn boolean(&mut self) -> Result<bool, String> {
        for (word, v) in [(&b"True"[..], true), (&b"False"[..], false)] {
            if self.s[self.i..].starts_with(word) {
                self.i += word.len();
                return Ok(v);
            }
        }
        Err(format!("expected True or False at byte {}", self.i))
    }
    fn tuple(&mut self) -> Result<Vec<usize>, String> {
        self.expect(b'(')?;
        let mut out = Vec::new();
        loop {
            self.ws();
            if self.eat(b')') {
                return Ok(out);
            }
            let start = self.i;
            while self.peek().is_some_and(|c| c.is_ascii_digit()) {
                self.i += 1;
            }
            let digits = std::str::from_utf8(&self.s[start..self.i]).unwrap_or("");
            // `L` suffixes come from Python 2's numpy.
            self.eat(b'L');
            let n = digits
                .parse::<usize>()
                .map_err(|_| format!("expected a dimension at byte {start}"))?;
            out.push(n);
            if out.len() > 32 {
                return Err("more than 32 dimensions".into());
            }
            self.ws();
            if !self.eat(b',') {
                self.ws();
                self.expect(b')')?;
                return Ok(out);
            }
        }
    }
}

/// A human size: `4.00 TiB`.
fn human(bytes: u128) -> String {
    let units = ["bytes", "KiB", "MiB", "GiB", "TiB", "PiB", "EiB"];
    let mut v = bytes as f64;
    let mut u = 0;
    while v >= 1024.0 && u + 1 < units.len() {
        v /= 1024.0;
        u += 1;
    }
    if u == 0 {
        format!("{bytes} bytes")
    } else {
        format!("{v:.2} {}", units[u])
    }
}

/// Checks a claimed shape (e.g. against the bundle's dims) before anything is allocated.
pub type ShapeCheck<'a> = &'a dyn Fn(&[usize]) -> Result<(), String>;

/// Reads one `.npy` array of `len` bytes in all (header included) from `r`. The header's
/// claims are checked against `len`, `check` and the memory available before the data is
/// allocated; the message says what is wrong, without the file's name (callers add it).
pub fn read_npy<T: Element>(
    r: &mut impl Read,
    len: u64,
    check: Option<ShapeCheck<'_>>,
) -> Result<ArrayD<T>, String> {
    let h = read_header(r)?;
    let (order, kind) = h.descr.split_at(h.descr.len().min(1));
    let (big, kind) = match order {
        "<" | "|" | "=" => (false, kind),
        ">" => (true, kind),
        _ => (false, h.descr.as_str()),
    };
    if kind != T::KIND {
        return Err(format!(
            "is not {}: its dtype is {:?}; convert it (e.g. a.astype(np.{}))",
            T::NAME,
            h.descr,
            T::NAME
        ));
    }
    let claimed = h
        .shape
        .iter()
        .try_fold(T::SIZE as u128, |acc, &d| acc.checked_mul(d as u128));
    let data = u128::from(len.saturating_sub(h.data_offset));
    match claimed {
        Some(c) if c == data => {}
        Some(c) if c < data => {
            return Err(format!(
                "claims shape {:?} ({}), but {} of data follow its header; the file is corrupt",
                h.shape,
                human(c),
                human(data)
            ))
        }
        c => {
            return Err(format!(
                "claims shape {:?} ({}), but only {} of data follow its header; the file is truncated or its header is corrupt",
                h.shape,
                c.map_or("more than 2^128 bytes".into(), human),
                human(data)
            ))
        }
    }
    if let Some(check) = check {
        check(&h.shape)?;
    }
    let bytes = data as u64;
    if let Some(free) = crate::profiling::memory::available_bytes() {
        if bytes > free {
            return Err(format!(
                "shape {:?} needs {} of memory, but only {} is available",
                h.shape,
                human(data),
                human(u128::from(free))
            ));
        }
    }
    let mut buf = Vec::new();
    buf.try_reserve_exact(bytes as usize).map_err(|_| {
        format!(
            "shape {:?} needs {}, which cannot be allocated",
            h.shape,
            human(data)
        )
    })?;
    r.take(bytes)
        .read_to_end(&mut buf)
        .map_err(|e| format!("cannot read its data: {e}"))?;
    if (buf.len() as u64) < bytes {
        return Err(format!(
            "is truncated: shape {:?} needs {} of data, the file holds {}",
            h.shape,
            human(data),
            human(buf.len() as u128)
        ));
    }
    let values = buf
        .chunks_exact(T::SIZE)
        .map(|b| T::decode(b, big))
        .collect::<Result<Vec<T>, String>>()?;
    let shape = IxDyn(&h.shape);
    let made = if h.fortran {
        ArrayD::from_shape_vec(shape.f(), values)
    } else {
        ArrayD::from_shape_vec(shape, values)
    };
    made.map_err(|e| format!("shape {:?}: {e}", h.shape))
}

/// One readable `.npz` archive.
pub(crate) struct Npz<'p> {
    path: &'p Path,
    zip: zip::ZipArchive<File>,
    file_len: u64,
}

impl<'p> Npz<'p> {
    pub(crate) fn open(path: &'p Path) -> Result<Self, NpzError> {
        let file = File::open(path).map_err(|e| err(path, format!("cannot open: {e}")))?;
        let file_len = file
            .metadata()
            .map_err(|e| err(path, format!("cannot open: {e}")))?
            .len();
        let zip = zip::ZipArchive::new(file)
            .map_err(|e| err(path, format!("is not a readable .npz (zip) archive: {e}")))?;
        Ok(Self {
            path,
            zip,
            file_len,
        })
    }

    fn names(&self) -> Vec<String> {
        self.zip
            .file_names()
            .map(|n| n.strip_suffix(".npy").unwrap_or(n).to_string())
            .collect()
    }

    /// Reads the array `name` (member `name` or `name.npy`) as `T`, `what` describing it.
    pub(crate) fn array<T: Element>(
        &mut self,
        name: &str,
        what: &str,
        check: Option<ShapeCheck<'_>>,
    ) -> Result<ArrayD<T>, NpzError> {
        let path = self.path;
        let member = [name.to_string(), format!("{name}.npy")]
            .into_iter()
            .find(|m| self.zip.index_for_name(m).is_some());
        let Some(member) = member else {
            let names = self.names();
            return Err(err(
                path,
                format!(
                    "has no array `{name}` (it has: {}); expected {what}",
                    if names.is_empty() {
                        "nothing".to_string()
                    } else {
                        names.join(", ")
                    }
                ),
            ));
        };
        let at = |p: String| err(path, format!("array `{name}` (member {member}) {p}"));
        let index = self.zip.index_for_name(&member).unwrap_or_default();
        let (method, size, packed, encrypted) = {
            let raw = self
                .zip
                .by_index_raw(index)
                .map_err(|e| at(format!("cannot be read: {e}")))?;
            (
                raw.compression(),
                raw.size(),
                raw.compressed_size(),
                raw.encrypted(),
            )
        };
        if encrypted {
            return Err(at("is encrypted; save the arrays without a password".into()));
        }
        if packed > self.file_len {
            return Err(at(format!(
                "claims {packed} compressed bytes, but the whole file is {} bytes; the archive is corrupt or truncated",
                self.file_len
            )));
        }
        match method {
            zip::CompressionMethod::Stored if size != packed => {
                return Err(at(format!(
                    "is stored uncompressed with {packed} bytes but claims {size}; the archive is corrupt"
                )))
            }
            zip::CompressionMethod::Stored => {}
            zip::CompressionMethod::Deflated
                if size > packed.saturating_mul(MAX_DEFLATE_RATIO) + 1024 =>
            {
                return Err(at(format!(
                    "claims to inflate {packed} compressed bytes to {size}, more than deflate can produce; the archive is corrupt"
                )))
            }
            zip::CompressionMethod::Deflated => {}
            other => {
                return Err(at(format!(
                    "uses compression {}; only stored (np.savez) and deflate (np.savez_compressed) members are read",
                    compression_name(other)
                )))
            }
        }
        let mut reader = self
            .zip
            .by_index(index)
            .map_err(|e| at(format!("cannot be read: {e}")))?;
        read_npy::<T>(&mut reader, size, check)
            .map_err(|p| err(path, format!("array `{name}` {p}; expected {what}")))
    }
}

/// "method 12 (bzip2)": the zip method number and, where known, its name.
fn compression_name(m: zip::CompressionMethod) -> String {
    #[allow(deprecated)]
    let code = m.to_u16();
    let name = match code {
        9 => "deflate64",
        12 => "bzip2",
        14 => "LZMA",
        93 => "zstd",
        95 => "xz",
        98 => "PPMd",
        99 => "AES encryption",
        _ => "unknown",
    };
    format!("method {code} ({name})")
}

/// Reads a plain `.npy` file as `T`.
fn read_npy_file<T: Element>(
    path: &Path,
    what: &str,
    check: Option<ShapeCheck<'_>>,
) -> Result<ArrayD<T>, NpzError> {
    let mut file = File::open(path).map_err(|e| err(path, format!("cannot open: {e}")))?;
    let len = file
        .metadata()
        .map_err(|e| err(path, format!("cannot open: {e}")))?
        .len();
    let _ = file.rewind();
    read_npy::<T>(&mut std::io::BufReader::new(file), len, check)
        .map_err(|p| err(path, format!("{p}; expected {what}")))
}

/// A shape check: `want` with `None` for a free axis.
fn shape_is(
    want: Vec<Option<usize>>,
    name: &'static str,
) -> impl Fn(&[usize]) -> Result<(), String> {
    move |shape: &[usize]| {
        let ok = shape.len() == want.len()
            && shape
                .iter()
                .zip(&want)
                .all(|(s, w)| w.is_none_or(|w| w == *s));
        if ok {
            Ok(())
        } else {
            let want: Vec<String> = want
                .iter()
                .map(|w| w.map_or("K".to_string(), |n| n.to_string()))
                .collect();
            Err(format!(
                "has shape {shape:?}, but the bundle needs `{name}` [{}]",
                want.join(", ")
            ))
        }
    }
}

fn rank<T: Element>(
    a: ArrayD<T>,
    path: &Path,
    name: &str,
    what: &str,
    n: usize,
) -> Result<ArrayD<T>, NpzError> {
    if a.ndim() != n {
        return Err(err(
            path,
            format!("`{name}` has shape {:?}; expected {what}", a.shape()),
        ));
    }
    Ok(a)
}

/// Reads `images` uint8 `[V, H, W, 3]` and `state` float32 `[state_dim]`.
pub fn read_observation(path: &Path) -> Result<Observation, NpzError> {
    read_observation_with(path, None)
}

/// [`read_observation`], with the shapes checked against the bundle's dims before the data is
/// read.
pub fn read_observation_for(path: &Path, dims: &Dims) -> Result<Observation, NpzError> {
    read_observation_with(path, Some(dims))
}

fn read_observation_with(path: &Path, dims: Option<&Dims>) -> Result<Observation, NpzError> {
    let mut npz = Npz::open(path)?;
    // The same words as Observation::check, which sees arrays that did not come from a file.
    let images_want = dims.map(|d| {
        move |shape: &[usize]| {
            if shape == [d.views, d.height, d.width, 3] {
                Ok(())
            } else {
                Err(format!(
                    "is wrong for the bundle: observation images: shape is {shape:?}, the bundle needs [views={}, height={}, width={}, 3] (uint8 RGB)",
                    d.views, d.height, d.width
                ))
            }
        }
    });
    let state_want = dims.map(|d| {
        move |shape: &[usize]| match shape {
            [n] if *n == d.state_dim => Ok(()),
            [n] => Err(format!(
                "is wrong for the bundle: observation state: has {n} numbers, the bundle's state_dim is {}",
                d.state_dim
            )),
            _ => Err(format!("has shape {shape:?}; the state must be 1-D")),
        }
    });
    let what = "uint8 [V, height, width, 3]";
    let images = npz.array::<u8>(
        "images",
        what,
        images_want.as_ref().map(|f| f as ShapeCheck<'_>),
    )?;
    let images = rank(images, path, "images", what, 4)?;
    let what = "float32 [state_dim]";
    let state = npz.array::<f32>(
        "state",
        what,
        state_want.as_ref().map(|f| f as ShapeCheck<'_>),
    )?;
    let state = rank(state, path, "state", what, 1)?;
    Ok(Observation {
        images: images
            .into_dimensionality()
            .map_err(|e| err(path, e.to_string()))?,
        state: state
            .into_dimensionality()
            .map_err(|e| err(path, e.to_string()))?,
    })
}

/// Reads `--lang`: float32 `[L, D]` `.npy` (all tokens valid) or `.npz` with `lang` and `mask`.
pub fn read_language(path: &Path, tokens: usize, dim: usize) -> Result<Language, NpzError> {
    Language::read(path, tokens, dim).map_err(|p| err(path, p))
}

/// The arrays of a language file, `lang` `[L, D]` and `mask` `[L]`, with L and D checked
/// before they are read. The error names the problem, without the file (callers add it).
pub(crate) fn read_language_arrays(
    path: &Path,
    tokens: usize,
    dim: usize,
) -> Result<(ArrayD<f32>, Option<ArrayD<bool>>), String> {
    let lang_want = move |shape: &[usize]| {
        match shape {
            [l, d] if (*l, *d) == (tokens, dim) => Ok(()),
            [l, d] => Err(format!(
                "embedding is [{l}, {d}], but the manifest's [language] says tokens = {tokens}, dim = {dim}"
            )),
            _ => Err(format!(
                "embedding must be 2-D [L, D], got shape {shape:?}"
            )),
        }
    };
    let mask_want = move |shape: &[usize]| {
        if shape == [tokens] {
            Ok(())
        } else {
            Err(format!(
                "`mask` has shape {shape:?}; it must be 1-D [L] with L = language.tokens = {tokens}"
            ))
        }
    };
    let ext = path.extension().and_then(|e| e.to_str()).unwrap_or("");
    let strip = |e: NpzError| e.problem;
    match ext {
        "npy" => {
            let lang =
                read_npy_file::<f32>(path, "float32 [L, D]", Some(&lang_want)).map_err(strip)?;
            Ok((lang, None))
        }
        "npz" => {
            let mut npz = Npz::open(path).map_err(strip)?;
            let lang = npz
                .array::<f32>("lang", "float32 [L, D]", Some(&lang_want))
                .map_err(strip)?;
            let mask = npz
                .array::<bool>("mask", "bool [L]", Some(&mask_want))
                .map_err(strip)?;
            Ok((lang, Some(mask)))
        }
        _ => Err("must be a .npy or .npz file".into()),
    }
}

/// Reads `--noise`: `action` float32 `[K, H, A]`, `motion` float32 `[K, H, Vm, 10]`.
pub fn read_noise(path: &Path) -> Result<Noise, NpzError> {
    read_noise_with(path, None)
}

/// [`read_noise`], with H, A and Vm checked against the bundle and K against the runtime's
/// limit before the data is read.
pub fn read_noise_for(path: &Path, dims: &Dims) -> Result<Noise, NpzError> {
    read_noise_with(path, Some(dims))
}

fn read_noise_with(path: &Path, dims: Option<&Dims>) -> Result<Noise, NpzError> {
    let k_ok = |shape: &[usize]| match shape.first() {
        Some(&k) if (1..=MAX_CANDIDATES).contains(&k) => Ok(()),
        Some(&k) => Err(format!(
            "holds {k} candidates; K must be between 1 and {MAX_CANDIDATES}"
        )),
        None => Ok(()),
    };
    let action_want =
        dims.map(|d| shape_is(vec![None, Some(d.horizon), Some(d.action_dim)], "action"));
    let motion_want = dims.map(|d| {
        shape_is(
            vec![
                None,
                Some(d.horizon),
                Some(d.motion_views),
                Some(MOTION_COMPONENTS),
            ],
            "motion",
        )
    });
    let action_check = |s: &[usize]| {
        k_ok(s)?;
        action_want.as_ref().map_or(Ok(()), |f| f(s))
    };
    let motion_check = |s: &[usize]| {
        k_ok(s)?;
        motion_want.as_ref().map_or(Ok(()), |f| f(s))
    };
    let mut npz = Npz::open(path)?;
    let what = "float32 [K, H, A]";
    let action = rank(
        npz.array::<f32>("action", what, Some(&action_check))?,
        path,
        "action",
        what,
        3,
    )?;
    let what = "float32 [K, H, Vm, 10]";
    let motion = rank(
        npz.array::<f32>("motion", what, Some(&motion_check))?,
        path,
        "motion",
        what,
        4,
    )?;
    let action: Array3<f32> = action
        .into_dimensionality()
        .map_err(|e| err(path, e.to_string()))?;
    let motion: Array4<f32> = motion
        .into_dimensionality()
        .map_err(|e| err(path, e.to_string()))?;
    if action.shape()[0] != motion.shape()[0] {
        return Err(err(
            path,
            format!(
                "`action` has {} candidates but `motion` has {}",
                action.shape()[0],
                motion.shape()[0]
            ),
        ));
    }
    Ok(Noise::Given { action, motion })
}

/// Reads a plain `.npy` float32 array (e.g. a language embedding for tests).
pub fn read_npy_f32(path: &Path) -> Result<ArrayD<f32>, NpzError> {
    read_npy_file::<f32>(path, "float32", None)
}

/// Writes the result of `infer` in the contract's layout, atomically: the file appears
/// whole or not at all.
pub fn write_chunk(path: &Path, chunk: &Chunk) -> Result<(), crate::output::OutputError> {
    let mut out = crate::output::AtomicFile::create("--out", path)?;
    let result = (|| -> Result<(), String> {
        let latched = crate::output::Latched::new(std::io::BufWriter::new(out.file()));
        let mut npz = NpzWriter::new(latched);
        let add = |e: ndarray_npy::WriteNpzError| e.to_string();
        npz.add_array("action", &chunk.action).map_err(add)?;
        npz.add_array("motion", &chunk.motion).map_err(add)?;
        if let Some(scores) = &chunk.scores {
            npz.add_array("scores", scores).map_err(add)?;
        }
        npz.add_array("chosen", &arr0(chunk.chosen as i64))
            .map_err(add)?;
        npz.add_array("candidates_action", &chunk.candidates_action)
            .map_err(add)?;
        // Finishing cannot fail on the latched writer; the file's first error comes next.
        let latched = npz.finish().map_err(add)?;
        latched.into_result().map(drop).map_err(|e| e.to_string())
    })();
    if let Err(e) = result {
        return Err(out.write_error(&e));
    }
    out.commit()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn npy(descr: &str, shape: &str, data: &[u8]) -> Vec<u8> {
        let mut h = format!("{{'descr': '{descr}', 'fortran_order': False, 'shape': {shape}, }}");
        while (h.len() + 11) % 64 != 0 {
            h.push(' ');
        }
        h.push('\n');
        let mut out = b"\x93NUMPY\x01\x00".to_vec();
        out.extend((h.len() as u16).to_le_bytes());
        out.extend(h.as_bytes());
        out.extend(data);
        out
    }

    #[test]
    fn a_huge_claimed_shape_is_refused_before_allocating() {
        let bytes = npy("<f4", "(1000000, 1000000, 1000)", &[0; 16]);
        let e = read_npy::<f32>(&mut &bytes[..], bytes.len() as u64, None).unwrap_err();
        assert!(
            e.contains("claims shape [1000000, 1000000, 1000]") && e.contains("PiB"),
            "{e}"
        );
        // Overflowing products too.
        let bytes = npy(
            "<f4",
            "(18446744073709551615, 18446744073709551615, 4)",
            &[],
        );
        let e = read_npy::<f32>(&mut &bytes[..], bytes.len() as u64, None).unwrap_err();
        assert!(e.contains("more than 2^128"), "{e}");
    }

    #[test]
    fn headers_are_parsed_and_checked() {
        let data: Vec<u8> = [1.0f32, 2.0, 3.0, 4.0, 5.0, 6.0]
            .iter()
            .flat_map(|v| v.to_le_bytes())
            .collect();
        let bytes = npy("<f4", "(2, 3)", &data);
        let a = read_npy::<f32>(&mut &bytes[..], bytes.len() as u64, None).unwrap();
        assert_eq!(a.shape(), &[2, 3]);
        assert_eq!(a[[1, 0]], 4.0);
        let e = read_npy::<u8>(&mut &bytes[..], bytes.len() as u64, None).unwrap_err();
        assert!(e.contains("is not uint8") && e.contains("\"<f4\""), "{e}");
        let want = |s: &[usize]| {
            if s == [3, 2] {
                Ok(())
            } else {
                Err(format!("wrong {s:?}"))
            }
        };
        let e = read_npy::<f32>(&mut &bytes[..], bytes.len() as u64, Some(&want)).unwrap_err();
        assert!(e.contains("wrong [2, 3]"), "{e}");
        let scalar = npy("|b1", "()", &[1]);
        let b = read_npy::<bool>(&mut &scalar[..], scalar.len() as u64, None).unwrap();
        assert!(b[[]]);
        let bad = npy("|b1", "(1,)", &[7]);
        assert!(read_npy::<bool>(&mut &bad[..], bad.len() as u64, None).is_err());
        assert!(
            parse_dict("{'descr': [('a', '<f4')], 'fortran_order': False, 'shape': ()}")
                .unwrap_err()
                .contains("structured")
        );
    }
}
