//! The whole MCAP reading path: records, chunks (zstd/lz4), CRCs, schemas and channels,
//! CDR decoding of PointCloud2 and TFMessage, TF lookup and registration.
#![no_main]

use libfuzzer_sys::fuzz_target;
use stages::ingest_mcap::{IngestMcapParams, ingest_reader};

fuzz_target!(|data: &[u8]| {
    let p = IngestMcapParams { assume_target_frame: true, max_bad_messages: 1000, ..IngestMcapParams::default() };
    let _ = ingest_reader(std::path::Path::new("fuzz.mcap"), || Ok(data), &p, |_| {}, &pipeline::progress::Progress::hidden());
});
