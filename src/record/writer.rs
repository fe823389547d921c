//! The recorder: a writer thread that owns the MCAP file.

use std::{
    collections::{BTreeMap, HashMap},
    fs::File,
    io::BufWriter,
    path::{Path, PathBuf},
    thread::JoinHandle,
    time::{Duration, Instant, SystemTime, UNIX_EPOCH},
};

use crossbeam_channel::{Receiver, RecvTimeoutError, Sender, TryRecvError};

use super::{
    encode::{self, Encoder, OutTopic, Outgoing, SchemaKind},
    live::LiveSink,
    LogLevel, Record, RecordError, RecordSender,
};

/// How often the writer thread looks at the channel when it is idle. It polls rather than
/// blocking on the channel so that senders never have to wake it (see [`RecordSender`]).
const POLL: Duration = Duration::from_millis(5);

/// Records written between looks at the stop signal.
const BATCH: usize = 1024;

/// Target uncompressed size of an MCAP chunk; a chunk also ends at every flush.
const CHUNK_SIZE: u64 = 1024 * 1024;

/// How a [`Recorder`] records.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct RecordOptions {
    /// Record images every Nth observation (the first included); 0 records none. Applies to
    /// [`RecordSender::record_observation`]; a [`Record::Observation`] sent as is keeps its images.
    pub image_every: u32,
    /// How often the file is made durable (chunk ended, buffers flushed, fsync). A crash or
    /// kill loses at most about this much of the end of the run.
    pub flush_interval: Duration,
    /// Records the channel holds before [`RecordSender::try_record`] starts dropping (at least 1).
    pub channel_capacity: usize,
    /// Serve the channels live over the Foxglove WebSocket protocol on this address
    /// (`HOST:PORT`; port 0 picks a free one), as well as (or instead of) the file.
    pub live: Option<String>,
    /// Extra MCAP metadata records, `(name, key → value)`, written after `mowam.run` (the
    /// run's policy settings, which `replay` reads).
    pub metadata: Vec<(String, BTreeMap<String, String>)>,
    /// Camera views whose channels the live view advertises from the start (with the fixed
    /// channels); channels of other views appear with their first image.
    pub views: Vec<String>,
    /// Views whose camera source is JPEG: their `/mowam/camera/<view>` images are written as
    /// JPEG (`foxglove.CompressedImage`). Chunk inputs stay raw (replay is bit for bit).
    pub jpeg_views: Vec<String>,
}

impl Default for RecordOptions {
    fn default() -> Self {
        Self {
            image_every: 10,
            flush_interval: Duration::from_secs(1),
            // Several seconds of every record kind at a 1 kHz control rate.
            channel_capacity: 4096,
            live: None,
            metadata: Vec::new(),
            views: Vec::new(),
            jpeg_views: Vec::new(),
        }
    }
}

/// What a finished recording holds.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct RecordStats {
    /// Messages written per topic.
    pub messages_per_topic: BTreeMap<String, u64>,
    /// Records dropped because the channel was full (or the writer had stopped).
    pub dropped: u64,
    /// Records skipped because their sizes did not add up (each is noted on `/mowam/log`).
    pub malformed: u64,
    /// Size of the finished file, bytes (0 without a file).
    pub bytes: u64,
    /// Messages not sent to the live view because it was behind (none are lost from the file).
    pub live_dropped: u64,
    /// Live viewers that connected.
    pub live_clients: u64,
    /// CPU time the writer thread used, ns (encoding, compression, writing).
    pub writer_cpu_ns: u64,
}

/// Records a run to an MCAP file from a writer thread.
///
/// Hand [`sender`](Self::sender)s to the threads that produce records, then call
/// [`finish`](Self::finish). Dropping a recorder without calling it still finishes the file
/// (errors are then only logged), so an early return in the caller keeps the file's index.
#[derive(Debug)]
pub struct Recorder {
    path: PathBuf,
    sender: RecordSender,
    stop: Option<Sender<()>>,
    thread: Option<JoinHandle<Result<RecordStats, RecordError>>>,
    live_addr: Option<std::net::SocketAddr>,
}

impl Recorder {
    /// Creates (or truncates) `path`, writes the MCAP header and channels, makes them durable,
    /// and starts the writer thread (and the live server when `options.live` asks for one).
    pub fn create(path: &Path, options: RecordOptions) -> Result<Self, RecordError> {
        Self::open(Some(path), options)
    }

    /// Starts a recorder that writes to `path` when given and serves `options.live` when set
    /// (at least one of them should be, or everything sent is only counted).
    pub fn open(path: Option<&Path>, options: RecordOptions) -> Result<Self, RecordError> {
        let label = path.map_or_else(
            || {
                PathBuf::from(format!(
                    "live view {}",
                    options.live.as_deref().unwrap_or("")
                ))
            },
            Path::to_owned,
        );
        // The live server first: a port in use must fail before the file is truncated.
        let declared = encode::fixed_channels()
            .iter()
            .map(|(t, _)| OutTopic::Fixed(t))
            .chain(options.views.iter().flat_map(|v| {
                [
                    if options.jpeg_views.contains(v) {
                        OutTopic::CompressedCamera(v.clone())
                    } else {
                        OutTopic::Camera(v.clone())
                    },
                    OutTopic::Annotations(v.clone()),
                    OutTopic::ChunkInput(v.clone()),
                ]
            }))
            .collect::<Vec<_>>();
        let live = options
            .live
            .as_deref()
            .map(|addr| LiveSink::start(addr, declared))
            .transpose()?;
        let file = match path {
            Some(path) => {
                let create_err = |source| RecordError::Create {
                    path: path.to_owned(),
                    source,
                };
                let file = File::create(path).map_err(create_err)?;
                // A second handle to the same open file, kept to fsync while the writer owns
                // the first.
                let sync_handle = file.try_clone().map_err(create_err)?;
                let mut writer =
                    FileWriter::new(path.to_owned(), file, sync_handle, &options.metadata)?;
                writer.flush()?;
                Some(writer)
            }
            None => None,
        };
        let live_addr = live.as_ref().map(LiveSink::addr);
        let writer = Writer {
            file,
            live,
            encoder: Encoder::new(options.jpeg_views.clone()),
            counts: BTreeMap::new(),
            malformed: 0,
            last_time_ns: 0,
            scratch: Vec::new(),
            offset: 0,
            wrote_any: false,
        };

        let (tx, rx) = crossbeam_channel::bounded(options.channel_capacity.max(1));
        let sender = RecordSender::new(tx, options.image_every);
        let (stop_tx, stop_rx) = crossbeam_channel::bounded(1);
        let flush_interval = options.flush_interval;
        let thread_sender = sender.clone();
        // A worker like any other: never on the control core, never real-time.
        let thread = crate::rt::threads::spawn(
            "mowam-record",
            crate::rt::ThreadRole::Worker,
            crate::rt::CorePlan::of_process(),
            move || run(writer, rx, stop_rx, flush_interval, thread_sender),
        )
        .map_err(|source| RecordError::Io {
            path: label.clone(),
            source,
        })?;
        Ok(Self {
            path: label,
            sender,
            stop: Some(stop_tx),
            thread: Some(thread),
            live_addr,
        })
    }

    /// The live server's address, when there is one (with the port it chose for port 0).
    pub fn live_addr(&self) -> Option<std::net::SocketAddr> {
        self.live_addr
    }

    /// A handle to send records with; clone it freely.
    pub fn sender(&self) -> RecordSender {
        self.sender.clone()
    }

    /// Whether the writer thread is still running; it stops early only on a write error
    /// (disk full, device gone), which [`finish`](Self::finish) then returns.
    pub fn is_writing(&self) -> bool {
        self.thread.as_ref().is_some_and(|t| !t.is_finished())
    }

    /// The file being written (for a live-only recorder, a description of the live view).
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// Writes what is queued, then the MCAP summary and footer, and closes the file.
    pub fn finish(mut self) -> Result<RecordStats, RecordError> {
        self.finish_inner()
    }

    fn finish_inner(&mut self) -> Result<RecordStats, RecordError> {
        // Dropping the stop sender also wakes the writer: it sees the channel disconnected.
        if let Some(stop) = self.stop.take() {
            let _ = stop.try_send(());
        }
        let Some(thread) = self.thread.take() else {
            return Ok(RecordStats::default());
        };
        thread.join().map_err(|_| RecordError::WriterPanicked {
            path: self.path.clone(),
        })?
    }
}

impl Drop for Recorder {
    fn drop(&mut self) {
        if self.thread.is_some() {
            if let Err(e) = self.finish_inner() {
                tracing::warn!("recording not finished cleanly: {e}");
            }
        }
    }
}

/// The writer thread's loop: write what arrives, flush on schedule, stop when told.
fn run(
    mut writer: Writer,
    rx: Receiver<Record>,
    stop: Receiver<()>,
    flush_interval: Duration,
    sender: RecordSender,
) -> Result<RecordStats, RecordError> {
    let mut schedule = FlushSchedule::new(flush_interval, Instant::now());
    loop {
        // In batches, so that a flood of records cannot keep finish() waiting.
        for record in rx.try_iter().take(BATCH) {
            writer.write(record)?;
            schedule.wrote();
            if schedule.due(Instant::now()) {
                writer.flush()?;
                schedule.flushed(Instant::now());
            }
        }
        if schedule.due(Instant::now()) {
            writer.flush()?;
            schedule.flushed(Instant::now());
        }
        // A stop message, or the stop sender dropped with the Recorder, ends the loop.
        let stopped = if rx.is_empty() {
            !matches!(stop.recv_timeout(POLL), Err(RecvTimeoutError::Timeout))
        } else {
            !matches!(stop.try_recv(), Err(TryRecvError::Empty))
        };
        if stopped {
            break;
        }
    }
    // Drain only what is queued now, so a sender that keeps going cannot hold finish up.
    for record in rx.try_iter().take(rx.len()) {
        writer.write(record)?;
    }
    let dropped = sender.dropped();
    if dropped > 0 {
        let text = format!("recorder dropped {dropped} records: the channel was full");
        writer.write_log(writer.last_time_ns, LogLevel::Warn, &text)?;
    }
    writer.finish(dropped)
}

/// When the next flush is due: `interval` after the last one, and only if something was written.
#[derive(Debug)]
struct FlushSchedule {
    interval: Duration,
    last: Instant,
    dirty: bool,
}

impl FlushSchedule {
    fn new(interval: Duration, now: Instant) -> Self {
        Self {
            interval,
            last: now,
            dirty: false,
        }
    }

    fn wrote(&mut self) {
        self.dirty = true;
    }

    fn due(&self, now: Instant) -> bool {
        self.dirty && now.saturating_duration_since(self.last) >= self.interval
    }

    fn flushed(&mut self, now: Instant) {
        self.last = now;
        self.dirty = false;
    }
}

/// CPU time of the calling thread, ns.
fn thread_cpu_ns() -> u64 {
    let mut ts = libc::timespec {
        tv_sec: 0,
        tv_nsec: 0,
    };
    // SAFETY: clock_gettime writes one timespec to the valid pointer given.
    let rc = unsafe { libc::clock_gettime(libc::CLOCK_THREAD_CPUTIME_ID, &mut ts) };
    if rc != 0 {
        return 0;
    }
    (ts.tv_sec as u64)
        .saturating_mul(1_000_000_000)
        .saturating_add(ts.tv_nsec as u64)
}

/// The writer thread's state: one encoder, its messages fanned out to the file and the live
/// view (the same bytes to both).
struct Writer {
    file: Option<FileWriter>,
    live: Option<LiveSink>,
    encoder: Encoder,
    counts: BTreeMap<String, u64>,
    malformed: u64,
    last_time_ns: u64,
    scratch: Vec<Outgoing>,
    /// Added to every time of the current episode (see [`Record::Episode`]).
    offset: u64,
    wrote_any: bool,
}

impl Writer {
    fn write(&mut self, mut record: Record) -> Result<(), RecordError> {
        if let Record::Episode { .. } = record {
            // Each episode's clock starts at 0: put it 1 ms after what is written so far.
            self.offset = if self.wrote_any {
                self.last_time_ns.saturating_add(1_000_000)
            } else {
                0
            };
        }
        record.shift_time(self.offset);
        if let Record::Summary { time_ns, .. } = &mut record {
            // The end of the run: after everything written (its clock is the last episode's).
            *time_ns = (*time_ns).max(self.last_time_ns);
        }
        let time_ns = match record {
            Record::Episode { .. } => self.offset,
            _ => record.time_ns(),
        };
        self.wrote_any = true;
        let record = &record;
        self.last_time_ns = self.last_time_ns.max(time_ns);
        let mut out = std::mem::take(&mut self.scratch);
        out.clear();
        let result = match self.encoder.encode(record, &mut out) {
            Ok(()) => out
                .drain(..)
                .try_for_each(|msg| self.write_message(&msg.topic, time_ns, &msg.body)),
            Err(reason) => {
                self.malformed += 1;
                let text = format!("recorder skipped a malformed record: {reason}");
                self.write_log(time_ns, LogLevel::Warn, &text)
            }
        };
        self.scratch = out;
        result
    }

    fn write_log(&mut self, time_ns: u64, level: LogLevel, text: &str) -> Result<(), RecordError> {
        let body = encode::log_body(time_ns, level, text);
        self.write_message(&OutTopic::Fixed(encode::topics::LOG), time_ns, &body)
    }

    fn write_message(
        &mut self,
        topic: &OutTopic,
        time_ns: u64,
        body: &[u8],
    ) -> Result<(), RecordError> {
        if let Some(live) = &self.live {
            live.offer(topic, time_ns, body);
        }
        let name = match &mut self.file {
            Some(file) => file.write_message(topic, time_ns, body)?,
            None => topic.name(),
        };
        *self.counts.entry(name).or_insert(0) += 1;
        Ok(())
    }

    fn flush(&mut self) -> Result<(), RecordError> {
        match &mut self.file {
            Some(f) => f.flush(),
            None => Ok(()),
        }
    }

    fn finish(mut self, dropped: u64) -> Result<RecordStats, RecordError> {
        let (live_dropped, live_clients) = match &mut self.live {
            Some(live) => {
                live.stop();
                (live.dropped(), live.clients_seen())
            }
            None => (0, 0),
        };
        let bytes = match self.file.take() {
            Some(f) => f.finish()?,
            None => 0,
        };
        Ok(RecordStats {
            messages_per_topic: self.counts,
            dropped,
            malformed: self.malformed,
            bytes,
            live_dropped,
            live_clients,
            writer_cpu_ns: thread_cpu_ns(),
        })
    }
}

/// The MCAP writer and its bookkeeping.
struct FileWriter {
    path: PathBuf,
    mcap: mcap::Writer<BufWriter<File>>,
    sync_handle: File,
    channels: HashMap<OutTopic, (u16, String)>,
    sequence: HashMap<u16, u32>,
    schemas: HashMap<SchemaKind, u16>,
}

/// Format of the recordings written here (`mowam.run` metadata `recording_format`): 2 is
/// protobuf messages; 1 was JSON.
pub const RECORDING_FORMAT: u32 = 2;

impl FileWriter {
    fn new(
        path: PathBuf,
        file: File,
        sync_handle: File,
        extra: &[(String, BTreeMap<String, String>)],
    ) -> Result<Self, RecordError> {
        let options = mcap::WriteOptions::new()
            .compression(Some(mcap::Compression::Zstd))
            // Compress in this thread: zstd's worker threads would compete with the control loop.
            .compression_threads(0)
            // Build each chunk in memory and write it whole, so a crash leaves only whole chunks
            // before the torn end instead of one with a length field never filled in.
            .disable_seeking(true)
            .chunk_size(Some(CHUNK_SIZE))
            .library(format!(
                "mowam {} ({})",
                env!("CARGO_PKG_VERSION"),
                mcap::LIBRARY_IDENTIFIER
            ));
        let mcap_err = |source| RecordError::Mcap {
            path: path.clone(),
            source,
        };
        let mut mcap = options.create(BufWriter::new(file)).map_err(mcap_err)?;
        let started_unix_ns = SystemTime::now()
            .duration_since(UNIX_EPOCH)
            .map(|d| d.as_nanos().to_string())
            .unwrap_or_default();
        let metadata = mcap::records::Metadata {
            name: "mowam.run".into(),
            metadata: BTreeMap::from([
                ("started_unix_ns".into(), started_unix_ns),
                (
                    "time_base".into(),
                    "log_time is ns since the run started (monotonic)".into(),
                ),
                ("mowam_version".into(), env!("CARGO_PKG_VERSION").into()),
                ("recording_format".into(), RECORDING_FORMAT.to_string()),
            ]),
        };
        mcap.write_metadata(&metadata).map_err(mcap_err)?;
        for (name, metadata) in extra {
            mcap.write_metadata(&mcap::records::Metadata {
                name: name.clone(),
                metadata: metadata.clone(),
            })
            .map_err(mcap_err)?;
        }
        let mut writer = Self {
            path,
            mcap,
            sync_handle,
            channels: HashMap::new(),
            sequence: HashMap::new(),
            schemas: HashMap::new(),
        };
        for kind in SchemaKind::ALL {
            writer.schema(kind)?;
        }
        for (topic, _) in encode::fixed_channels() {
            writer.channel(&OutTopic::Fixed(topic))?;
        }
        Ok(writer)
    }

    fn mcap_err(&self, source: mcap::McapError) -> RecordError {
        RecordError::Mcap {
            path: self.path.clone(),
            source,
        }
    }

    fn io_err(&self, source: std::io::Error) -> RecordError {
        RecordError::Io {
            path: self.path.clone(),
            source,
        }
    }

    fn schema(&mut self, kind: SchemaKind) -> Result<u16, RecordError> {
        if let Some(&id) = self.schemas.get(&kind) {
            return Ok(id);
        }
        let spec = kind.spec();
        let id = self
            .mcap
            .add_schema(&spec.name, "protobuf", &spec.data)
            .map_err(|e| self.mcap_err(e))?;
        self.schemas.insert(kind, id);
        Ok(id)
    }

    fn channel(&mut self, topic: &OutTopic) -> Result<(u16, String), RecordError> {
        if let Some(c) = self.channels.get(topic) {
            return Ok(c.clone());
        }
        let schema = self.schema(topic.schema())?;
        let name = topic.name();
        let id = self
            .mcap
            .add_channel(schema, &name, "protobuf", &BTreeMap::new())
            .map_err(|e| self.mcap_err(e))?;
        self.channels.insert(topic.clone(), (id, name.clone()));
        Ok((id, name))
    }

    /// Writes one message; returns its topic's name.
    fn write_message(
        &mut self,
        topic: &OutTopic,
        time_ns: u64,
        body: &[u8],
    ) -> Result<String, RecordError> {
        let (channel_id, name) = self.channel(topic)?;
        let sequence = self.sequence.entry(channel_id).or_insert(0);
        let header = mcap::records::MessageHeader {
            channel_id,
            sequence: *sequence,
            log_time: time_ns,
            publish_time: time_ns,
        };
        *sequence = sequence.wrapping_add(1);
        self.mcap
            .write_to_known_channel(&header, body)
            .map_err(|e| self.mcap_err(e))?;
        Ok(name)
    }

    /// Ends the current chunk and makes everything so far durable.
    fn flush(&mut self) -> Result<(), RecordError> {
        self.mcap.flush().map_err(|e| self.mcap_err(e))?;
        self.sync_handle.sync_data().map_err(|e| self.io_err(e))
    }

    /// Writes the summary and footer; returns the file's size.
    fn finish(mut self) -> Result<u64, RecordError> {
        self.mcap.finish().map_err(|e| self.mcap_err(e))?;
        let Self { path, mcap, .. } = self;
        let io_err = |source| RecordError::Io {
            path: path.clone(),
            source,
        };
        let file = mcap
            .into_inner()
            .into_inner()
            .map_err(|e| io_err(e.into_error()))?;
        file.sync_all().map_err(io_err)?;
        Ok(file.metadata().map_err(io_err)?.len())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn flush_is_due_an_interval_after_the_last_and_only_when_dirty() {
        let t0 = Instant::now();
        let s = Duration::from_secs(1);
        let mut f = FlushSchedule::new(s, t0);
        assert!(!f.due(t0 + 2 * s), "nothing written");
        f.wrote();
        assert!(!f.due(t0 + s / 2));
        assert!(f.due(t0 + s));
        f.flushed(t0 + s);
        f.wrote();
        assert!(!f.due(t0 + s + s / 2));
        assert!(f.due(t0 + 2 * s));
    }
}
