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
    /// The file ended inside a record or before its footer (a recording cut off): every
    /// complete record before that point was read, and this says where it stopped.
    pub cut_off: Option<String>,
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

/// Stream every message of `path` to `f`, in file order. A file that ends early (no footer,
/// or a last record cut short) is read up to its last complete record and reported in
/// [`ReadStats::cut_off`], not refused.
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

/// A bounds-checked little-endian reader over one record body. The `mcap` crate's own
/// record parser trusts string and array lengths (a corrupt length makes it allocate
/// gigabytes, found by fuzzing), so the records affmap uses are parsed here.
struct Body<'a> {
    b: &'a [u8],
    pos: usize,
}

impl<'a> Body<'a> {
    fn take(&mut self, n: usize) -> Result<&'a [u8], String> {
        let end = self
            .pos
            .checked_add(n)
            .filter(|e| *e <= self.b.len())
            .ok_or_else(|| {
                format!(
                    "record truncated: needs {n} bytes at offset {} of {}",
                    self.pos,
                    self.b.len()
                )
            })?;
        let s = &self.b[self.pos..end];
        self.pos = end;
        Ok(s)
    }
    fn u16(&mut self) -> Result<u16, String> {
        let s = self.take(2)?;
        Ok(u16::from_le_bytes([s[0], s[1]]))
    }
    fn u32(&mut self) -> Result<u32, String> {
        let s = self.take(4)?;
        Ok(u32::from_le_bytes([s[0], s[1], s[2], s[3]]))
    }
    fn u64(&mut self) -> Result<u64, String> {
        let s = self.take(8)?;
        let mut a = [0u8; 8];
        a.copy_from_slice(s);
        Ok(u64::from_le_bytes(a))
    }
    fn string(&mut self) -> Result<String, String> {
        let n = self.u32()? as usize;
        let s = self.take(n)?;
        String::from_utf8(s.to_vec()).map_err(|_| "string is not UTF-8".to_owned())
    }
    fn rest(&mut self) -> &'a [u8] {
        let s = &self.b[self.pos.min(self.b.len())..];
        self.pos = self.b.len();
        s
    }
}

const OP_SCHEMA: u8 = 0x03;
const OP_CHANNEL: u8 = 0x04;
const OP_MESSAGE: u8 = 0x05;

struct State<'f, F> {
    schemas: BTreeMap<u16, (String, String)>,
    channels: BTreeMap<u16, ChannelInfo>,
    stats: ReadStats,
    last_topic: Option<String>,
    f: &'f mut F,
}

enum Fail<E> {
    Bad(String),
    Callback(E),
}

impl<F> State<'_, F> {
    fn record<E>(&mut self, opcode: u8, data: &[u8]) -> Result<(), Fail<E>>
    where
        F: FnMut(RawMsg<'_>) -> Result<(), E>,
    {
        let mut b = Body { b: data, pos: 0 };
        match opcode {
            OP_SCHEMA => {
                let id = b.u16().map_err(Fail::Bad)?;
                let name = b.string().map_err(Fail::Bad)?;
                let encoding = b.string().map_err(Fail::Bad)?;
                self.schemas.insert(id, (name, encoding));
            }
            OP_CHANNEL => {
                let id = b.u16().map_err(Fail::Bad)?;
                let schema_id = b.u16().map_err(Fail::Bad)?;
                let topic = b.string().map_err(Fail::Bad)?;
                let message_encoding = b.string().map_err(Fail::Bad)?;
                let (schema_name, schema_encoding) = match self.schemas.get(&schema_id) {
                    Some(s) => s.clone(),
                    None if schema_id == 0 => Default::default(),
                    None => {
                        return Err(Fail::Bad(format!(
                            "channel {id} ({topic:?}) names schema {schema_id} before it is defined"
                        )));
                    }
                };
                self.channels.insert(
                    id,
                    ChannelInfo {
                        id,
                        topic,
                        message_encoding,
                        schema_name,
                        schema_encoding,
                    },
                );
            }
            OP_MESSAGE => {
                let channel_id = b.u16().map_err(Fail::Bad)?;
                let _sequence = b.u32().map_err(Fail::Bad)?;
                let log_time = b.u64().map_err(Fail::Bad)?;
                let _publish_time = b.u64().map_err(Fail::Bad)?;
                let payload = b.rest();
                let Some(ch) = self.channels.get(&channel_id) else {
                    return Err(Fail::Bad(format!(
                        "message {} is on channel {channel_id}, which is never declared",
                        self.stats.messages
                    )));
                };
                let msg = RawMsg {
                    channel: ch,
                    index: self.stats.messages,
                    log_time,
                    data: payload,
                };
                (self.f)(msg).map_err(Fail::Callback)?;
                self.stats.messages += 1;
                if self.last_topic.as_deref() != Some(ch.topic.as_str()) {
                    self.last_topic = Some(ch.topic.clone());
                }
            }
            _ => {}
        }
        Ok(())
    }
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
    // The linear reader frames the records (magic, opcodes, lengths, data-section CRC),
    // decompresses each chunk (zstd, lz4, none) and checks its CRC before it yields any of
    // its records, so a corrupt chunk gives none of its messages and a recording cut off
    // inside a chunk keeps only whole, checked chunks. A corrupt length field must not make
    // us allocate gigabytes: records, compressed chunks and the chunks decompressed whole for
    // their CRC check over MAX_RECORD_BYTES are rejected (a chunk without a CRC is streamed
    // record by record, each record under the same limit), and reads are capped at 16 MiB at
    // a time.
    let opts = LinearReaderOptions::default()
        .with_emit_chunks(false)
        .with_prevalidate_chunk_crcs(true)
        .with_validate_data_section_crc(true)
        .with_record_length_limit(MAX_RECORD_BYTES);
    let mut reader = LinearReader::new_with_options(opts);
    let mut st = State {
        schemas: BTreeMap::new(),
        channels: BTreeMap::new(),
        stats: ReadStats::default(),
        last_topic: None,
        f: &mut f,
    };
    let bad = |m: String, st: &ReadStats, topic: &Option<String>| ReadError::Mcap {
        message: m,
        after_message: st.messages,
        topic: topic.clone(),
    };
    while let Some(event) = reader.next_event() {
        let event = match event {
            // A recording cut off (the recorder killed, a disk full, a copy stopped): what
            // came before is whole — every chunk read was complete and its CRC checked — so
            // it is kept, as `mcap recover` does; the caller says so.
            // (Past 8 bytes the magic was checked: a wrong one is `BadMagic`.)
            Err(mcap::McapError::UnexpectedEof) if st.stats.file_bytes >= 8 => {
                st.stats.cut_off = Some(format!(
                    "the file ends after {} bytes, inside a record or before its footer; the {} \
                     messages of its complete records were read",
                    st.stats.file_bytes, st.stats.messages
                ));
                break;
            }
            Err(mcap::McapError::UnexpectedEof) => {
                return Err(bad(
                    format!(
                        "the file is {} bytes, shorter than the MCAP magic",
                        st.stats.file_bytes
                    ),
                    &st.stats,
                    &st.last_topic,
                ));
            }
            e => e.map_err(|e| bad(e.to_string(), &st.stats, &st.last_topic))?,
        };
        match event {
            LinearReadEvent::ReadRequest(n) => {
                let buf = reader.insert(n.clamp(1 << 16, 1 << 24));
                let got = file.read(buf)?;
                st.stats.file_bytes += got as u64;
                reader.notify_read(got);
            }
            LinearReadEvent::Record { opcode, data } => match st.record(opcode, data) {
                Ok(()) => {}
                Err(Fail::Bad(m)) => return Err(bad(m, &st.stats, &st.last_topic)),
                Err(Fail::Callback(e)) => return Err(ReadError::Callback(e)),
            },
        }
    }
    Ok(st.stats)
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
    /// Declare a topic whose messages are JSON with a `jsonschema` schema (Foxglove's
    /// `foxglove.*` types); returns its channel id.
    ///
    /// # Errors
    /// On write failure.
    pub fn add_json_topic(
        &mut self,
        topic: &str,
        schema_name: &str,
        json_schema: &str,
    ) -> Result<u16, mcap::McapError> {
        let sid = match self.schemas.get(schema_name) {
            Some(id) => *id,
            None => {
                let id =
                    self.inner
                        .add_schema(schema_name, "jsonschema", json_schema.as_bytes())?;
                self.schemas.insert(schema_name.to_owned(), id);
                id
            }
        };
        self.inner.add_channel(sid, topic, "json", &BTreeMap::new())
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
