//! Writes recordings of camera frames for the replay tests:
//! `#[path = "support/frames_mcap.rs"] mod frames_mcap;`.
#![allow(dead_code)]

use std::path::{Path, PathBuf};

use mowam::record::{Images, Record, RecordOptions, Recorder};

/// A recording at `dir/name` of `n` observations of `views` (`side × side` RGB), observation i
/// exposed at `first_ns + i * period_ns`, byte p of its images `pixel(i, p)`.
pub fn frames_mcap(
    dir: &Path,
    name: &str,
    views: &[&str],
    side: u32,
    (first_ns, period_ns, n): (u64, u64, u64),
    pixel: impl Fn(u64, usize) -> u8,
) -> PathBuf {
    let path = dir.join(name);
    let recorder = Recorder::create(&path, RecordOptions::default()).unwrap();
    let sender = recorder.sender();
    let bytes = views.len() * (side * side * 3) as usize;
    for i in 0..n {
        let t = first_ns + i * period_ns;
        sender
            .try_record(Record::Observation {
                step: i,
                time_ns: t,
                state: vec![0.0; 8],
                frames: vec![(t, i); views.len()],
                images: Some(Images {
                    views: views.iter().map(|v| v.to_string()).collect(),
                    height: side,
                    width: side,
                    data: (0..bytes).map(|p| pixel(i, p)).collect(),
                }),
                keypoints: vec![],
            })
            .unwrap();
    }
    recorder.finish().unwrap();
    path
}
