//! Reading and writing MCAP.
//!
//! Reading streams the file front to back through the `mcap` crate's sans-io linear reader:
//! chunked (zstd, lz4, uncompressed) and unchunked files alike, with chunk and data-section
//! CRCs checked, and without trusting the summary section (channels and schemas are taken
//! from the records as they appear). Memory stays bounded by the largest chunk, not the file.
//!
//! Writing produces ROS 2 style files: profile `ros2`, schemas in `ros2msg`, messages in `cdr`,
//! zstd chunks.

use std::collections::BTreeMap;
use std::fs::File;
use std::io::BufWriter;
use std::path::Path;

use mcap::records::Record;
use mcap::sans_io::linear_reader::{LinearReadEvent, LinearReader, LinearReaderOptions};

/// The largest record or chunk (compressed or not) accepted, bytes (256 MiB). ROS 2 writers
/// chunk at a few MiB; a single message this large would be a 16-million-point cloud.
pub const MAX_RECORD_BYTES: usize = 256 << 20;

/// A channel as declared in the file.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ChannelInfo {
    /// Channel id.
    pub id: u16,
    /// Topic name.
    pub topic: String,
    /// `cdr`, `ros1`, …
    pub message_encoding: String,
    /// Schema name, e.g. `sensor_msgs/msg/PointCloud2` ("" when schemaless).
    pub schema_name: String,
    /// Schema encoding, e.g. `ros2msg`.
    pub schema_encoding: String,
}

/// One message handed to the reader's callback.
#[derive(Debug)]
pub struct RawMsg<'a> {
    /// Its channel.
    pub channel: &'a ChannelInfo,
    /// 0-based index of the message in the file.
    pub index: u64,
    /// Log time, ns.
    pub log_time: u64,
    /// The serialised message.
    pub data: &'a [u8],
}

/// Counters from one pass over a file.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct ReadStats {
    /// Bytes read from disk.
    pub file_bytes: u64,
    /// Messages seen.
    pub messages: u64,
    /// Chunks seen.
    pub chunks: u64,
}

/// Why a file could not be read.
#[derive(Debug, thiserror::Error)]
pub enum ReadError<E: std::error::Error + 'static> {
    /// Opening or reading the file failed.
    #[error("cannot read the file: {0}")]
    Io(#[from] std::io::Error),
    /// The file is not valid MCAP (truncated, bad CRC, bad record…).
    #[error("invalid MCAP after message {after_message}{}: {message}", topic.as_ref().map(|t| format!(" (last topic {t:?})")).unwrap_or_default())]
    Mcap {
        /// What the reader said.
        message: String,
        /// How many messages were read before the problem.
        after_message: u64,
        /// The topic of the last message read.
        topic: Option<String>,
    },
    /// The callback refused a message.
    #[error(transparent)]
    Callback(E),
}

/// Stream every message of `path` to `f`, in file order.
///
/// # Errors
/// I/O failure, invalid MCAP, or the callback's own error.
pub fn for_each_message<E, F>(path: &Path, f: F) -> Result<ReadStats, ReadError<E>>
where
    E: std::error::Error + 'static,
    F: FnMut(RawMsg<'_>) -> Result<(), E>,
{
    for_each_message_in(File::open(path)?, f)
}

/// As [`for_each_message`], from any reader.
///
/// # Errors
/// As [`for_each_message`].
pub fn for_each_message_in<R, E, F>(mut file: R, mut f: F) -> Result<ReadStats, ReadError<E>>
where
    R: std::io::Read,
    E: std::error::Error + 'static,
    F: FnMut(RawMsg<'_>) -> Result<(), E>,
{
    // A corrupt length field must not make us allocate gigabytes: records and chunks (either
    // side of decompression) over MAX_RECORD_BYTES are rejected, chunks are CRC-checked
    // before any message in them is used, and reads are capped at 16 MiB at a time.
    let opts = LinearReaderOptions::default()
        .with_validate_chunk_crcs(true)
        .with_prevalidate_chunk_crcs(true)
        .with_validate_data_section_crc(true)
        .with_record_length_limit(MAX_RECORD_BYTES);
    let mut reader = LinearReader::new_with_options(opts);
    let mut schemas: BTreeMap<u16, (String, String)> = BTreeMap::new();
    let mut channels: BTreeMap<u16, ChannelInfo> = BTreeMap::new();
    let mut stats = ReadStats::default();
    let mut last_topic: Option<String> = None;
    let mcap_err = |m: String, stats: &ReadStats, topic: &Option<String>| ReadError::Mcap {
        message: m,
        after_message: stats.messages,
        topic: topic.clone(),
    };
    while let Some(event) = reader.next_event() {
        let event = event.map_err(|e| mcap_err(e.to_string(), &stats, &last_topic))?;
        match event {
            LinearReadEvent::ReadRequest(n) => {
                let buf = reader.insert(n.clamp(1 << 16, 1 << 24));
                let got = file.read(buf)?;
                stats.file_bytes += got as u64;
                reader.notify_read(got);
            }
            LinearReadEvent::Record { opcode, data } => {
                let rec = mcap::parse_record(opcode, data)
                    .map_err(|e| mcap_err(e.to_string(), &stats, &last_topic))?;
                match rec {
                    Record::Schema { header, .. } => {
                        schemas.insert(header.id, (header.name, header.encoding));
                    }
                    Record::Channel(c) => {
                        let (schema_name, schema_encoding) =
                            schemas.get(&c.schema_id).cloned().unwrap_or_default();
                        if c.schema_id != 0 && !schemas.contains_key(&c.schema_id) {
                            return Err(mcap_err(
                                format!(
                                    "channel {} ({:?}) names schema {} before it is defined",
                                    c.id, c.topic, c.schema_id
                                ),
                                &stats,
                                &last_topic,
                            ));
                        }
                        channels.insert(
                            c.id,
                            ChannelInfo {
                                id: c.id,
                                topic: c.topic,
                                message_encoding: c.message_encoding,
                                schema_name,
                                schema_encoding,
                            },
                        );
                    }
                    Record::Message { header, data } => {
                        let Some(ch) = channels.get(&header.channel_id) else {
                            return Err(mcap_err(
                                format!(
                                    "message {} is on channel {}, which is never declared",
                                    stats.messages, header.channel_id
                                ),
                                &stats,
                                &last_topic,
                            ));
                        };
                        let msg = RawMsg {
                            channel: ch,
                            index: stats.messages,
                            log_time: header.log_time,
                            data: &data,
                        };
                        f(msg).map_err(ReadError::Callback)?;
                        stats.messages += 1;
                        if last_topic.as_deref() != Some(ch.topic.as_str()) {
                            last_topic = Some(ch.topic.clone());
                        }
                    }
                    Record::Chunk { .. } => stats.chunks += 1,
                    _ => {}
                }
            }
        }
    }
    Ok(stats)
}

/// Chunk compression for [`Ros2Writer`].
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ChunkCompression {
    /// zstd.
    Zstd,
    /// lz4.
    Lz4,
    /// Chunked, uncompressed.
    None,
    /// No chunks at all.
    Unchunked,
}

/// Writes a ROS 2 style MCAP file.
pub struct Ros2Writer {
    inner: mcap::Writer<BufWriter<File>>,
    schemas: BTreeMap<String, u16>,
    seq: u32,
}

impl Ros2Writer {
    /// Create `path`.
    ///
    /// # Errors
    /// If the file cannot be created.
    pub fn create(path: &Path, compression: ChunkCompression) -> Result<Self, mcap::McapError> {
        let file = File::create(path)?;
        let opts = mcap::WriteOptions::new().profile("ros2").library("affmap");
        let opts = match compression {
            ChunkCompression::Zstd => opts.compression(Some(mcap::Compression::Zstd)),
            ChunkCompression::Lz4 => opts.compression(Some(mcap::Compression::Lz4)),
            ChunkCompression::None => opts.compression(None),
            ChunkCompression::Unchunked => opts.compression(None).use_chunks(false),
        };
        Ok(Self {
            inner: opts.create(BufWriter::new(file))?,
            schemas: BTreeMap::new(),
            seq: 0,
        })
    }
    /// Declare a topic with a `ros2msg` schema; returns its channel id.
    ///
    /// # Errors
    /// On write failure.
    pub fn add_topic(
        &mut self,
        topic: &str,
        schema_name: &str,
        schema_text: &str,
    ) -> Result<u16, mcap::McapError> {
        let sid = match self.schemas.get(schema_name) {
            Some(id) => *id,
            None => {
                let id = self
                    .inner
                    .add_schema(schema_name, "ros2msg", schema_text.as_bytes())?;
                self.schemas.insert(schema_name.to_owned(), id);
                id
            }
        };
        self.inner.add_channel(sid, topic, "cdr", &BTreeMap::new())
    }
    /// Write one message.
    ///
    /// # Errors
    /// On write failure.
    pub fn write(
        &mut self,
        channel: u16,
        time_ns: u64,
        data: &[u8],
    ) -> Result<(), mcap::McapError> {
        self.seq += 1;
        let header = mcap::records::MessageHeader {
            channel_id: channel,
            sequence: self.seq,
            log_time: time_ns,
            publish_time: time_ns,
        };
        self.inner.write_to_known_channel(&header, data)
    }
    /// Finish the file (summary, footer).
    ///
    /// # Errors
    /// On write failure.
    pub fn finish(mut self) -> Result<(), mcap::McapError> {
        self.inner.finish()?;
        Ok(())
    }
}
