//! The ROS 2 messages affmap reads and writes: `sensor_msgs/msg/PointCloud2` and
//! `tf2_msgs/msg/TFMessage`, with their `ros2msg` schema texts (as `ros2 bag record` stores
//! them in MCAP) and CDR encoding.

use super::cdr::{CdrError, CdrReader, CdrWriter};

/// `builtin_interfaces/Time`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Default)]
pub struct Time {
    /// Seconds.
    pub sec: i32,
    /// Nanoseconds, 0..1e9.
    pub nanosec: u32,
}

impl Time {
    /// Nanoseconds since the epoch.
    pub fn as_nanos(&self) -> i64 {
        i64::from(self.sec) * 1_000_000_000 + i64::from(self.nanosec)
    }
    /// From nanoseconds since the epoch.
    pub fn from_nanos(ns: i64) -> Self {
        Self {
            sec: i32::try_from(ns.div_euclid(1_000_000_000)).unwrap_or(i32::MAX),
            nanosec: u32::try_from(ns.rem_euclid(1_000_000_000)).unwrap_or(0),
        }
    }
}

/// `std_msgs/Header`.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct Header {
    /// Acquisition time.
    pub stamp: Time,
    /// Frame of the data.
    pub frame_id: String,
}

fn read_header(r: &mut CdrReader<'_>) -> Result<Header, CdrError> {
    let sec = r.i32()?;
    let nanosec = r.u32()?;
    Ok(Header {
        stamp: Time { sec, nanosec },
        frame_id: r.string()?,
    })
}

fn write_header(w: &mut CdrWriter, h: &Header) {
    w.i32(h.stamp.sec);
    w.u32(h.stamp.nanosec);
    w.string(&h.frame_id);
}

/// PointField datatypes (`sensor_msgs/PointField` constants).
pub mod datatype {
    /// int8
    pub const INT8: u8 = 1;
    /// uint8
    pub const UINT8: u8 = 2;
    /// int16
    pub const INT16: u8 = 3;
    /// uint16
    pub const UINT16: u8 = 4;
    /// int32
    pub const INT32: u8 = 5;
    /// uint32
    pub const UINT32: u8 = 6;
    /// float32
    pub const FLOAT32: u8 = 7;
    /// float64
    pub const FLOAT64: u8 = 8;
    /// Size in bytes of a datatype, or `None` for an unknown code.
    pub fn size(dt: u8) -> Option<usize> {
        match dt {
            INT8 | UINT8 => Some(1),
            INT16 | UINT16 => Some(2),
            INT32 | UINT32 | FLOAT32 => Some(4),
            FLOAT64 => Some(8),
            _ => None,
        }
    }
}

/// `sensor_msgs/PointField`.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct PointField {
    /// Field name.
    pub name: String,
    /// Byte offset in a point.
    pub offset: u32,
    /// One of [`datatype`].
    pub datatype: u8,
    /// Elements in the field.
    pub count: u32,
}

/// `sensor_msgs/msg/PointCloud2`, with its data borrowed from the message.
#[derive(Debug, Clone, PartialEq)]
pub struct PointCloud2<'a> {
    /// Header.
    pub header: Header,
    /// Rows (1 for unorganised clouds).
    pub height: u32,
    /// Points per row.
    pub width: u32,
    /// Field layout.
    pub fields: Vec<PointField>,
    /// Byte order of `data`.
    pub is_bigendian: bool,
    /// Bytes per point.
    pub point_step: u32,
    /// Bytes per row.
    pub row_step: u32,
    /// The points.
    pub data: std::borrow::Cow<'a, [u8]>,
    /// Whether there are no invalid points (not trusted by the reader).
    pub is_dense: bool,
}

impl<'a> PointCloud2<'a> {
    /// Decode from a CDR payload.
    ///
    /// # Errors
    /// If the payload is malformed.
    pub fn decode(payload: &'a [u8]) -> Result<Self, CdrError> {
        let mut r = CdrReader::new(payload)?;
        let header = read_header(&mut r)?;
        let height = r.u32()?;
        let width = r.u32()?;
        let nfields = r.seq_len(4 + 1 + 4 + 1 + 4)?;
        let mut fields = Vec::with_capacity(nfields);
        for _ in 0..nfields {
            let name = r.string()?;
            let offset = r.u32()?;
            let datatype = r.u8()?;
            let count = r.u32()?;
            fields.push(PointField {
                name,
                offset,
                datatype,
                count,
            });
        }
        let is_bigendian = r.bool()?;
        let point_step = r.u32()?;
        let row_step = r.u32()?;
        let data = r.bytes()?;
        let is_dense = r.bool()?;
        Ok(Self {
            header,
            height,
            width,
            fields,
            is_bigendian,
            point_step,
            row_step,
            data: std::borrow::Cow::Borrowed(data),
            is_dense,
        })
    }
    /// Encode to a CDR payload.
    pub fn encode(&self) -> Vec<u8> {
        let mut w = CdrWriter::new();
        write_header(&mut w, &self.header);
        w.u32(self.height);
        w.u32(self.width);
        w.u32(u32::try_from(self.fields.len()).unwrap_or(u32::MAX));
        for f in &self.fields {
            w.string(&f.name);
            w.u32(f.offset);
            w.u8(f.datatype);
            w.u32(f.count);
        }
        w.bool(self.is_bigendian);
        w.u32(self.point_step);
        w.u32(self.row_step);
        w.bytes(&self.data);
        w.bool(self.is_dense);
        w.finish()
    }
}

/// `geometry_msgs/TransformStamped`.
#[derive(Debug, Clone, PartialEq)]
pub struct TransformStamped {
    /// Header: time and parent frame.
    pub header: Header,
    /// The child frame.
    pub child_frame_id: String,
    /// Translation of the child origin in the parent frame, metres.
    pub translation: [f64; 3],
    /// Rotation (x, y, z, w) taking child coordinates to parent coordinates.
    pub rotation: [f64; 4],
}

/// `tf2_msgs/msg/TFMessage`.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct TfMessage {
    /// The transforms.
    pub transforms: Vec<TransformStamped>,
}

impl TfMessage {
    /// Decode from a CDR payload.
    ///
    /// # Errors
    /// If the payload is malformed.
    pub fn decode(payload: &[u8]) -> Result<Self, CdrError> {
        let mut r = CdrReader::new(payload)?;
        let n = r.seq_len(4 + 4 + 4 + 4 + 56)?;
        let mut transforms = Vec::with_capacity(n);
        for _ in 0..n {
            let header = read_header(&mut r)?;
            let child_frame_id = r.string()?;
            let translation = [r.f64()?, r.f64()?, r.f64()?];
            let rotation = [r.f64()?, r.f64()?, r.f64()?, r.f64()?];
            transforms.push(TransformStamped {
                header,
                child_frame_id,
                translation,
                rotation,
            });
        }
        Ok(Self { transforms })
    }
    /// Encode to a CDR payload.
    pub fn encode(&self) -> Vec<u8> {
        let mut w = CdrWriter::new();
        w.u32(u32::try_from(self.transforms.len()).unwrap_or(u32::MAX));
        for t in &self.transforms {
            write_header(&mut w, &t.header);
            w.string(&t.child_frame_id);
            for v in t.translation {
                w.f64(v);
            }
            for v in t.rotation {
                w.f64(v);
            }
        }
        w.finish()
    }
}

const SEP: &str =
    "================================================================================\n";

/// The `ros2msg` schema of `sensor_msgs/msg/PointCloud2`, with its dependencies.
pub fn pointcloud2_schema() -> String {
    format!(
        "std_msgs/Header header\nuint32 height\nuint32 width\nPointField[] fields\nbool is_bigendian\n\
         uint32 point_step\nuint32 row_step\nuint8[] data\nbool is_dense\n\
         {SEP}MSG: std_msgs/Header\nbuiltin_interfaces/Time stamp\nstring frame_id\n\
         {SEP}MSG: builtin_interfaces/Time\nint32 sec\nuint32 nanosec\n\
         {SEP}MSG: sensor_msgs/PointField\nuint8 INT8    = 1\nuint8 UINT8   = 2\nuint8 INT16   = 3\n\
         uint8 UINT16  = 4\nuint8 INT32   = 5\nuint8 UINT32  = 6\nuint8 FLOAT32 = 7\nuint8 FLOAT64 = 8\n\
         string name\nuint32 offset\nuint8 datatype\nuint32 count\n"
    )
}

/// The `ros2msg` schema of `tf2_msgs/msg/TFMessage`, with its dependencies.
pub fn tfmessage_schema() -> String {
    format!(
        "geometry_msgs/TransformStamped[] transforms\n\
         {SEP}MSG: geometry_msgs/TransformStamped\nstd_msgs/Header header\nstring child_frame_id\n\
         Transform transform\n\
         {SEP}MSG: geometry_msgs/Transform\nVector3 translation\nQuaternion rotation\n\
         {SEP}MSG: geometry_msgs/Vector3\nfloat64 x\nfloat64 y\nfloat64 z\n\
         {SEP}MSG: geometry_msgs/Quaternion\nfloat64 x 0\nfloat64 y 0\nfloat64 z 0\nfloat64 w 1\n\
         {SEP}MSG: std_msgs/Header\nbuiltin_interfaces/Time stamp\nstring frame_id\n\
         {SEP}MSG: builtin_interfaces/Time\nint32 sec\nuint32 nanosec\n"
    )
}

/// Schema name of point clouds.
pub const POINTCLOUD2: &str = "sensor_msgs/msg/PointCloud2";
/// Schema name of TF messages.
pub const TFMESSAGE: &str = "tf2_msgs/msg/TFMessage";

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn pointcloud2_round_trip() {
        let pc = PointCloud2 {
            header: Header {
                stamp: Time { sec: 5, nanosec: 7 },
                frame_id: "cam".into(),
            },
            height: 1,
            width: 2,
            fields: vec![
                PointField {
                    name: "x".into(),
                    offset: 0,
                    datatype: datatype::FLOAT32,
                    count: 1,
                },
                PointField {
                    name: "y".into(),
                    offset: 4,
                    datatype: datatype::FLOAT32,
                    count: 1,
                },
            ],
            is_bigendian: false,
            point_step: 8,
            row_step: 16,
            data: std::borrow::Cow::Owned((0u8..16).collect()),
            is_dense: true,
        };
        let b = pc.encode();
        assert_eq!(PointCloud2::decode(&b).unwrap(), pc);
        for cut in 0..b.len() {
            assert!(PointCloud2::decode(&b[..cut]).is_err(), "cut at {cut}");
        }
    }

    #[test]
    fn tf_round_trip() {
        let tf = TfMessage {
            transforms: vec![TransformStamped {
                header: Header {
                    stamp: Time::from_nanos(1_700_000_000_123_456_789),
                    frame_id: "map".into(),
                },
                child_frame_id: "base_link".into(),
                translation: [1.0, 2.0, 3.0],
                rotation: [0.0, 0.0, 0.0, 1.0],
            }],
        };
        assert_eq!(TfMessage::decode(&tf.encode()).unwrap(), tf);
        assert_eq!(
            tf.transforms[0].header.stamp.as_nanos(),
            1_700_000_000_123_456_789
        );
    }
}
