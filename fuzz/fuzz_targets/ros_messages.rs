//! CDR decoding of PointCloud2 (with point extraction) and TFMessage (with TF insertion and
//! lookups) on arbitrary payloads.
#![no_main]

use libfuzzer_sys::fuzz_target;
use stages::core::ros::msgs::TfMessage;
use stages::core::ros::tf::TfBuffer;

fuzz_target!(|data: &[u8]| {
    let _ = stages::ingest_mcap::count_valid_points(data);
    if let Ok(m) = TfMessage::decode(data) {
        let mut b = TfBuffer::new();
        for t in &m.transforms {
            let _ = b.insert(t, t.header.stamp.sec % 2 == 0);
        }
        let frames = b.frames();
        for a in &frames {
            for c in &frames {
                let _ = b.lookup(a, c, 0, 1_000_000);
            }
        }
    }
});
