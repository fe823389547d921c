//! Which Jetson Linux (L4T) release this is, from `/etc/nv_tegra_release`, and whether ONNX
//! Runtime's CUDA and TensorRT providers can run on it.
//!
//! ONNX Runtime ≥ 1.19 is built against CUDA 12 and cuDNN 9 (and its TensorRT provider
//! against TensorRT 10). JetPack 6.0 (L4T 36.2–36.3) ships CUDA 12.2, cuDNN 8.9 and TensorRT
//! 8.6, so those providers cannot load there; JetPack 6.1 (L4T 36.4: CUDA 12.6, cuDNN 9.3,
//! TensorRT 10.3; JetPack 6.2 is L4T 36.4.3 with the same three) is the first JetPack 6 they
//! run on. JetPack 5 (L4T 35) has CUDA 11.4; JetPack 7 (L4T 38 and later) CUDA 13.

use std::fmt;

/// Where Jetson Linux records its release.
pub const NV_TEGRA_RELEASE: &str = "/etc/nv_tegra_release";

/// The oldest L4T release ONNX Runtime's recent CUDA/TensorRT providers run on (JetPack 6.1).
pub const MIN_L4T: L4tRelease = L4tRelease {
    major: 36,
    minor: 4,
    patch: 0,
};

/// An L4T release such as R36.4.3.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord)]
pub struct L4tRelease {
    /// `R36` → 36.
    pub major: u32,
    /// `REVISION: 4.3` → 4.
    pub minor: u32,
    /// `REVISION: 4.3` → 3 (0 when the revision has one number).
    pub patch: u32,
}

impl fmt::Display for L4tRelease {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "R{}.{}.{}", self.major, self.minor, self.patch)
    }
}

impl L4tRelease {
    /// Reads the first line of `/etc/nv_tegra_release`, e.g.
    /// `# R36 (release), REVISION: 4.3, GCID: 38968081, BOARD: generic, EABI: aarch64, DATE: …`.
    /// `None` when the text does not have that form.
    pub fn parse(text: &str) -> Option<Self> {
        let line = text.lines().find(|l| !l.trim().is_empty())?;
        let rest = line.trim().strip_prefix('#')?.trim_start();
        let rest = rest.strip_prefix('R')?;
        let digits = rest
            .find(|c: char| !c.is_ascii_digit())
            .unwrap_or(rest.len());
        let major = rest[..digits].parse().ok()?;
        let revision = rest
            .split(',')
            .map(str::trim)
            .find_map(|field| field.strip_prefix("REVISION:"))?
            .trim();
        let mut parts = revision.split('.');
        let minor = parts.next()?.parse().ok()?;
        let patch = match parts.next() {
            Some(p) => p.parse().ok()?,
            None => 0,
        };
        if parts.next().is_some() {
            return None;
        }
        Some(Self {
            major,
            minor,
            patch,
        })
    }

    /// The JetPack this L4T belongs to, as far as mowam needs to know.
    pub fn jetpack(&self) -> &'static str {
        match (self.major, self.minor, self.patch) {
            (..=32, _, _) => "JetPack 4",
            (33..=35, _, _) => "JetPack 5",
            (36, ..=3, _) => "JetPack 6.0",
            (36, 4, ..=2) => "JetPack 6.1",
            (36, 4, 3) => "JetPack 6.2",
            (36, 4, 4) => "JetPack 6.2.1",
            (36, _, _) => "JetPack 6.2 or later",
            _ => "JetPack 7 or later",
        }
    }

    /// Whether ONNX Runtime's recent CUDA/TensorRT providers can run here (L4T ≥ 36.4).
    pub fn supports_recent_ort_gpu(&self) -> bool {
        *self >= MIN_L4T
    }
}

/// What `doctor` says about `/etc/nv_tegra_release`, given its contents (`None`: no such file,
/// not a Jetson: nothing to say). The first element is the line for the report; the second,
/// when present, is a warning that the CUDA/TensorRT providers will not run here.
pub fn report(contents: Option<&str>) -> Option<(String, Option<String>)> {
    let text = contents?;
    let Some(release) = L4tRelease::parse(text) else {
        let first = text.lines().next().unwrap_or_default().trim();
        let first: String = first.chars().take(80).collect();
        return Some((
            format!("{NV_TEGRA_RELEASE} not understood: {first:?}"),
            None,
        ));
    };
    let line = format!("L4T {release} ({})", release.jetpack());
    let warning = (!release.supports_recent_ort_gpu()).then(|| {
        format!(
            "this Jetson runs L4T {release} ({}); ONNX Runtime's CUDA and TensorRT providers of recent versions (1.19 and later: CUDA 12, cuDNN 9, TensorRT 10) need JetPack >= 6.1 (L4T >= {}.{}): upgrade JetPack (docs/jetson.md)",
            release.jetpack(),
            MIN_L4T.major,
            MIN_L4T.minor
        )
    });
    Some((line, warning))
}

/// [`report`] for this machine's `/etc/nv_tegra_release`; `None` when there is none.
pub fn report_here() -> Option<(String, Option<String>)> {
    match std::fs::read_to_string(NV_TEGRA_RELEASE) {
        Ok(text) => report(Some(&text)),
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => None,
        Err(e) => Some((format!("{NV_TEGRA_RELEASE} unreadable: {e}"), None)),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn line(r: &str, rev: &str) -> String {
        format!(
            "# {r} (release), REVISION: {rev}, GCID: 38968081, BOARD: generic, EABI: aarch64, DATE: Wed Jan  8 01:49:37 UTC 2025\n# KERNEL_VARIANT: oot\nTARGET_USERSPACE_LIB_DIR=nvidia\n"
        )
    }

    fn rel(major: u32, minor: u32, patch: u32) -> L4tRelease {
        L4tRelease {
            major,
            minor,
            patch,
        }
    }

    #[test]
    fn jetpack_5_is_too_old() {
        let r = L4tRelease::parse(&line("R35", "4.1")).unwrap();
        assert_eq!(r, rel(35, 4, 1));
        assert_eq!(r.jetpack(), "JetPack 5");
        let (l, w) = report(Some(&line("R35", "4.1"))).unwrap();
        assert_eq!(l, "L4T R35.4.1 (JetPack 5)");
        let w = w.expect("a warning");
        assert!(w.contains("L4T R35.4.1 (JetPack 5)"), "{w}");
        assert!(w.contains("need JetPack >= 6.1 (L4T >= 36.4)"), "{w}");
    }

    #[test]
    fn jetpack_6_0_is_too_old() {
        let r = L4tRelease::parse(&line("R36", "3.0")).unwrap();
        assert_eq!(r, rel(36, 3, 0));
        assert_eq!(r.jetpack(), "JetPack 6.0");
        assert!(!r.supports_recent_ort_gpu());
        let (l, w) = report(Some(&line("R36", "3.0"))).unwrap();
        assert_eq!(l, "L4T R36.3.0 (JetPack 6.0)");
        assert!(w.unwrap().contains("CUDA and TensorRT providers"));
        // The 6.0 developer preview too.
        assert!(report(Some(&line("R36", "2.0"))).unwrap().1.is_some());
    }

    #[test]
    fn jetpack_6_1_and_6_2_are_fine() {
        let r = L4tRelease::parse(&line("R36", "4.0")).unwrap();
        assert_eq!(r, rel(36, 4, 0));
        assert_eq!(r.jetpack(), "JetPack 6.1");
        assert_eq!(
            report(Some(&line("R36", "4.0"))),
            Some(("L4T R36.4.0 (JetPack 6.1)".into(), None))
        );
        let r = L4tRelease::parse(&line("R36", "4.3")).unwrap();
        assert_eq!(r, rel(36, 4, 3));
        assert_eq!(r.jetpack(), "JetPack 6.2");
        assert_eq!(
            report(Some(&line("R36", "4.3"))),
            Some(("L4T R36.4.3 (JetPack 6.2)".into(), None))
        );
        // A one-number revision, and JetPack 7.
        assert_eq!(
            L4tRelease::parse("# R36 (release), REVISION: 4"),
            Some(rel(36, 4, 0))
        );
        let (l, w) = report(Some(&line("R38", "2.0"))).unwrap();
        assert_eq!((l.as_str(), w), ("L4T R38.2.0 (JetPack 7 or later)", None));
    }

    #[test]
    fn garbage_is_not_a_release_and_not_a_warning() {
        for bad in [
            "",
            "\n\n",
            "hello",
            "R36 (release), REVISION: 4.3",
            "# R (release), REVISION: 4.3",
            "# R36 (release), GCID: 1",
            "# R36 (release), REVISION: x.3",
            "# R36 (release), REVISION: 4.3.1",
            "# Rabc, REVISION: 4.3",
            "\u{0}\u{ff}garbage",
        ] {
            assert_eq!(L4tRelease::parse(bad), None, "{bad:?}");
        }
        let (l, w) = report(Some("hello world")).unwrap();
        assert!(
            l.contains("not understood") && l.contains("hello world"),
            "{l}"
        );
        assert_eq!(w, None);
        // No file: not a Jetson, nothing to say.
        assert_eq!(report(None), None);
    }
}
