//! Typed columns of scalars: the per-point properties a scan carries beyond position, colour,
//! intensity and normals (a PLY `label`, a PCD `curvature`, a LAS `classification`, an NPZ
//! `instance` array), kept in the type the source stored them in so that they reach the
//! scene cloud's Parquet exactly.

use std::sync::Arc;

use arrow::array::{
    Array, ArrayRef, Float32Array, Float64Array, Int8Array, Int16Array, Int32Array, Int64Array,
    UInt8Array, UInt16Array, UInt32Array, UInt64Array,
};
use arrow::datatypes::DataType;

macro_rules! scalar_kinds {
    ($($v:ident: $t:ty, $arr:ty, $dt:ident, $name:literal;)*) => {
        /// A scalar type (the ten PLY/PCD/NumPy/LAS fixed-size number types).
        #[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
        pub enum Kind {
            $(
                #[doc = concat!("`", $name, "`")]
                $v,
            )*
        }

        /// A column of one [`Kind`].
        #[derive(Debug, Clone, PartialEq)]
        pub enum Values {
            $(
                #[doc = concat!("`", $name, "` values")]
                $v(Vec<$t>),
            )*
        }

        impl Kind {
            /// Bytes per value.
            pub fn size(self) -> usize {
                match self { $(Self::$v => std::mem::size_of::<$t>(),)* }
            }
            /// The Arrow type the scene cloud stores it as.
            pub fn data_type(self) -> DataType {
                match self { $(Self::$v => DataType::$dt,)* }
            }
            /// The NumPy-style name (`uint8`, `float32`, …).
            pub fn name(self) -> &'static str {
                match self { $(Self::$v => $name,)* }
            }
            /// An empty column of this kind with room for `cap` values.
            pub fn column(self, cap: usize) -> Values {
                match self { $(Self::$v => Values::$v(Vec::with_capacity(cap)),)* }
            }
        }

        impl Values {
            /// The kind.
            pub fn kind(&self) -> Kind {
                match self { $(Self::$v(_) => Kind::$v,)* }
            }
            /// Number of values.
            pub fn len(&self) -> usize {
                match self { $(Self::$v(v) => v.len(),)* }
            }
            /// Whether there are none.
            pub fn is_empty(&self) -> bool {
                self.len() == 0
            }
            /// Value `i` as f64 (exact for every kind but 64-bit integers beyond 2^53).
            pub fn f64_at(&self, i: usize) -> f64 {
                match self { $(Self::$v(v) => v[i] as f64,)* }
            }
            /// Append one value from its `size()` bytes in the given byte order.
            ///
            /// # Panics
            /// If `b` is shorter than the kind's size (callers slice exact records).
            pub fn push_bytes(&mut self, b: &[u8], big_endian: bool) {
                match self {
                    $(Self::$v(v) => {
                        const N: usize = std::mem::size_of::<$t>();
                        let mut a = [0u8; N];
                        a.copy_from_slice(&b[..N]);
                        v.push(if big_endian { <$t>::from_be_bytes(a) } else { <$t>::from_le_bytes(a) });
                    })*
                }
            }
            /// Append one value parsed from text (`nan`, `inf` accepted for floats).
            ///
            /// # Errors
            /// When the text is not a value of the kind.
            pub fn push_str(&mut self, s: &str) -> Result<(), String> {
                match self {
                    $(Self::$v(v) => v.push(s.parse::<$t>().map_err(|e| format!("{s:?} is not a {} ({e})", $name))?),)*
                }
                Ok(())
            }
            /// Keep the values where `keep` is true.
            pub fn retain_mask(&mut self, keep: &[bool]) {
                match self {
                    $(Self::$v(v) => {
                        let mut i = 0;
                        v.retain(|_| { let k = keep.get(i).copied().unwrap_or(false); i += 1; k });
                    })*
                }
            }
            /// Append `other`'s values (of the same kind; others are ignored).
            pub fn extend(&mut self, other: &Values) {
                match (self, other) {
                    $((Self::$v(a), Values::$v(b)) => a.extend_from_slice(b),)*
                    _ => {}
                }
            }
            /// Rows `r` as an Arrow array.
            pub fn array(&self, r: std::ops::Range<usize>) -> ArrayRef {
                match self { $(Self::$v(v) => Arc::new(<$arr>::from(v[r].to_vec())),)* }
            }
            /// A column from an Arrow array of one of the kinds (None for other types).
            pub fn from_array(a: &dyn Array) -> Option<Values> {
                $(
                    if let Some(x) = a.as_any().downcast_ref::<$arr>() {
                        return Some(Values::$v(x.values().to_vec()));
                    }
                )*
                None
            }
        }
    };
}

scalar_kinds! {
    I8: i8, Int8Array, Int8, "int8";
    U8: u8, UInt8Array, UInt8, "uint8";
    I16: i16, Int16Array, Int16, "int16";
    U16: u16, UInt16Array, UInt16, "uint16";
    I32: i32, Int32Array, Int32, "int32";
    U32: u32, UInt32Array, UInt32, "uint32";
    I64: i64, Int64Array, Int64, "int64";
    U64: u64, UInt64Array, UInt64, "uint64";
    F32: f32, Float32Array, Float32, "float32";
    F64: f64, Float64Array, Float64, "float64";
}

impl Kind {
    /// Whether it is a floating-point kind.
    pub fn is_float(self) -> bool {
        matches!(self, Self::F32 | Self::F64)
    }
    /// The kind of a NumPy `descr` type code without its byte order (`f4`, `u1`, `i8`, …),
    /// with whether it is big-endian. `None` for codes that are not fixed-size numbers.
    pub fn from_numpy(descr: &str) -> Option<(Self, bool)> {
        let (big, code) = match descr.as_bytes().first() {
            Some(b'>') => (true, &descr[1..]),
            Some(b'<' | b'=' | b'|') => (false, &descr[1..]),
            _ => (false, descr),
        };
        let k = match code {
            "i1" | "b" => Self::I8,
            "u1" | "B" => Self::U8,
            "i2" => Self::I16,
            "u2" => Self::U16,
            "i4" => Self::I32,
            "u4" => Self::U32,
            "i8" => Self::I64,
            "u8" => Self::U64,
            "f4" => Self::F32,
            "f8" => Self::F64,
            _ => return None,
        };
        Some((k, big))
    }
}

/// A named extra column of a scene cloud.
#[derive(Debug, Clone, PartialEq)]
pub struct Extra {
    /// Column name (the source's property name).
    pub name: String,
    /// The values, one per point.
    pub values: Values,
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn bytes_text_and_arrow_round_trip() {
        let mut v = Kind::I16.column(4);
        v.push_bytes(&(-3i16).to_le_bytes(), false);
        v.push_bytes(&(7i16).to_be_bytes(), true);
        v.push_str("-32768").unwrap();
        assert!(v.push_str("40000").is_err());
        assert!(v.push_str("1.5").is_err());
        assert_eq!(v, Values::I16(vec![-3, 7, -32768]));
        let a = v.array(0..3);
        assert_eq!(Values::from_array(a.as_ref()), Some(v.clone()));
        v.retain_mask(&[true, false, true]);
        assert_eq!(v, Values::I16(vec![-3, -32768]));
        let mut f = Kind::F32.column(1);
        f.push_str("nan").unwrap();
        assert!(f.f64_at(0).is_nan());
        assert_eq!(Kind::from_numpy("<f8"), Some((Kind::F64, false)));
        assert_eq!(Kind::from_numpy(">u2"), Some((Kind::U16, true)));
        assert_eq!(Kind::from_numpy("|u1"), Some((Kind::U8, false)));
        assert_eq!(Kind::from_numpy("<U8"), None);
    }
}
