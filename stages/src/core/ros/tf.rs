//! A TF buffer: the frame tree from `/tf` and `/tf_static`, looked up at a time stamp with
//! interpolation (linear in translation, slerp in rotation) between the samples around it.
//!
//! Each child frame has one parent. Static transforms hold at every time. A dynamic transform
//! is interpolated between the samples bracketing the requested stamp; a stamp outside the
//! recorded range is clamped to the nearest sample if it is within `tolerance_ns`, and is an
//! error otherwise (extrapolating a moving robot is how registrations go wrong silently).

use std::collections::BTreeMap;

use nalgebra::{Isometry3, Quaternion, Translation3, UnitQuaternion};

use super::msgs::TransformStamped;

/// Why a transform could not be had.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum TfError {
    /// A quaternion of zero or non-finite norm.
    #[error(
        "transform {parent:?} -> {child:?} has an invalid rotation {rotation:?} (zero or non-finite)"
    )]
    BadRotation {
        /// Parent frame.
        parent: String,
        /// Child frame.
        child: String,
        /// The (x, y, z, w) given.
        rotation: [f64; 4],
    },
    /// A frame was published with two different parents.
    #[error("frame {child:?} is published with two parents, {first:?} and {second:?}")]
    TwoParents {
        /// The child.
        child: String,
        /// First parent seen.
        first: String,
        /// Another parent.
        second: String,
    },
    /// No chain of transforms connects the frames.
    #[error("no TF path from frame {source_frame:?} to {target:?} (known frames: {known})")]
    NoPath {
        /// Source frame.
        source_frame: String,
        /// Target frame.
        target: String,
        /// Frames in the buffer.
        known: String,
    },
    /// The stamp lies outside the recorded samples of a dynamic transform.
    #[error(
        "no TF for {parent:?} -> {child:?} at t = {}: its samples cover {} to {}",
        secs(*stamp_ns), secs(*first_ns), secs(*last_ns)
    )]
    OutOfRange {
        /// Parent.
        parent: String,
        /// Child.
        child: String,
        /// Requested stamp.
        stamp_ns: i64,
        /// First sample.
        first_ns: i64,
        /// Last sample.
        last_ns: i64,
    },
}

impl TfError {
    /// For a stamp outside the samples: how far it is from the nearest one, ns.
    pub fn gap_ns(&self) -> Option<i64> {
        match self {
            Self::OutOfRange {
                stamp_ns,
                first_ns,
                last_ns,
                ..
            } => Some(if stamp_ns < first_ns {
                first_ns - stamp_ns
            } else {
                stamp_ns - last_ns
            }),
            _ => None,
        }
    }
}

/// A stamp in ns as seconds with every digit (`1712345678.000000123 s`): an f64 would round
/// an epoch stamp to a quarter of a microsecond.
pub fn secs(ns: i64) -> String {
    let sign = if ns < 0 { "-" } else { "" };
    let a = ns.unsigned_abs();
    format!("{sign}{}.{:09} s", a / 1_000_000_000, a % 1_000_000_000)
}

#[derive(Debug, Clone, Default)]
struct Edge {
    parent: String,
    is_static: bool,
    static_tf: Option<Isometry3<f64>>,
    samples: Vec<(i64, Isometry3<f64>)>,
}

/// The frame tree.
#[derive(Debug, Clone, Default)]
pub struct TfBuffer {
    edges: BTreeMap<String, Edge>,
    sorted: bool,
}

/// Parent-from-child isometry of a transform message, with its quaternion normalised.
///
/// # Errors
/// If the quaternion has zero or non-finite norm.
pub fn isometry_of(t: &TransformStamped) -> Result<Isometry3<f64>, TfError> {
    let [x, y, z, w] = t.rotation;
    let q = Quaternion::new(w, x, y, z);
    let n = q.norm();
    if !(n.is_finite() && n > 1e-9 && t.translation.iter().all(|v| v.is_finite())) {
        return Err(TfError::BadRotation {
            parent: t.header.frame_id.clone(),
            child: t.child_frame_id.clone(),
            rotation: t.rotation,
        });
    }
    let rot = UnitQuaternion::from_quaternion(q);
    let [tx, ty, tz] = t.translation;
    Ok(Isometry3::from_parts(Translation3::new(tx, ty, tz), rot))
}

fn strip(frame: &str) -> &str {
    frame.strip_prefix('/').unwrap_or(frame)
}

impl TfBuffer {
    /// An empty buffer.
    pub fn new() -> Self {
        Self::default()
    }
    /// Add one transform (from `/tf_static` when `is_static`).
    ///
    /// # Errors
    /// On an invalid rotation or a second parent.
    pub fn insert(&mut self, t: &TransformStamped, is_static: bool) -> Result<(), TfError> {
        let iso = isometry_of(t)?;
        let child = strip(&t.child_frame_id).to_owned();
        let parent = strip(&t.header.frame_id).to_owned();
        let e = self.edges.entry(child.clone()).or_insert_with(|| Edge {
            parent: parent.clone(),
            ..Edge::default()
        });
        if e.parent != parent {
            return Err(TfError::TwoParents {
                child,
                first: e.parent.clone(),
                second: parent,
            });
        }
        if is_static {
            e.is_static = true;
            e.static_tf = Some(iso);
        } else {
            e.samples.push((t.header.stamp.as_nanos(), iso));
            self.sorted = false;
        }
        Ok(())
    }
    /// Every frame named in the buffer, sorted.
    pub fn frames(&self) -> Vec<String> {
        let mut v: Vec<String> = self
            .edges
            .iter()
            .flat_map(|(c, e)| [c.clone(), e.parent.clone()])
            .collect();
        v.sort();
        v.dedup();
        v
    }
    fn finish(&mut self) {
        if !self.sorted {
            for e in self.edges.values_mut() {
                e.samples.sort_by_key(|s| s.0);
            }
            self.sorted = true;
        }
    }
    fn edge_at(&self, child: &str, e: &Edge, t: i64, tol: i64) -> Result<Isometry3<f64>, TfError> {
        if e.is_static
            && e.samples.is_empty()
            && let Some(s) = e.static_tf
        {
            return Ok(s);
        }
        let s = &e.samples;
        let (Some(first), Some(last)) = (s.first(), s.last()) else {
            return e.static_tf.ok_or_else(|| TfError::NoPath {
                source_frame: child.to_owned(),
                target: e.parent.clone(),
                known: String::new(),
            });
        };
        let out_of_range = || TfError::OutOfRange {
            parent: e.parent.clone(),
            child: child.to_owned(),
            stamp_ns: t,
            first_ns: first.0,
            last_ns: last.0,
        };
        if t <= first.0 {
            return if first.0 - t <= tol {
                Ok(first.1)
            } else {
                Err(out_of_range())
            };
        }
        if t >= last.0 {
            return if t - last.0 <= tol {
                Ok(last.1)
            } else {
                Err(out_of_range())
            };
        }
        let i = s.partition_point(|x| x.0 <= t);
        let (t0, a) = s[i - 1];
        let (t1, b) = s[i];
        if t1 == t0 {
            return Ok(b);
        }
        let f = (t - t0) as f64 / (t1 - t0) as f64;
        Ok(a.lerp_slerp(&b, f))
    }
    /// Chain from `frame` up to its root: (root, root_from_frame).
    fn to_root(&self, frame: &str, t: i64, tol: i64) -> Result<(String, Isometry3<f64>), TfError> {
        let mut cur = strip(frame).to_owned();
        let mut acc = Isometry3::identity();
        let mut steps = 0;
        while let Some(e) = self.edges.get(&cur) {
            acc = self.edge_at(&cur, e, t, tol)? * acc;
            cur.clone_from(&e.parent);
            steps += 1;
            if steps > self.edges.len() {
                break; // a loop in the published tree: treat the current frame as the root
            }
        }
        Ok((cur, acc))
    }
    /// `target_from_source` at time `t_ns`.
    ///
    /// # Errors
    /// If the frames are not connected or a dynamic link has no sample near `t_ns`.
    pub fn lookup(
        &mut self,
        target: &str,
        source: &str,
        t_ns: i64,
        tolerance_ns: i64,
    ) -> Result<Isometry3<f64>, TfError> {
        self.finish();
        if strip(target) == strip(source) {
            return Ok(Isometry3::identity());
        }
        let (rs, root_from_source) = self.to_root(source, t_ns, tolerance_ns)?;
        let (rt, root_from_target) = self.to_root(target, t_ns, tolerance_ns)?;
        if rs != rt {
            return Err(TfError::NoPath {
                source_frame: source.to_owned(),
                target: target.to_owned(),
                known: self.frames().join(", "),
            });
        }
        Ok(root_from_target.inverse() * root_from_source)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::core::ros::msgs::{Header, Time};

    fn tf(parent: &str, child: &str, t: i64, xyz: [f64; 3], yaw: f64) -> TransformStamped {
        let q = UnitQuaternion::from_euler_angles(0.0, 0.0, yaw);
        TransformStamped {
            header: Header {
                stamp: Time::from_nanos(t),
                frame_id: parent.into(),
            },
            child_frame_id: child.into(),
            translation: xyz,
            rotation: [q.i, q.j, q.k, q.w],
        }
    }

    #[test]
    fn chains_and_interpolates() {
        let mut b = TfBuffer::new();
        b.insert(&tf("map", "base_link", 0, [0.0, 0.0, 0.0], 0.0), false)
            .unwrap();
        b.insert(
            &tf(
                "map",
                "base_link",
                1_000,
                [2.0, 0.0, 0.0],
                std::f64::consts::FRAC_PI_2,
            ),
            false,
        )
        .unwrap();
        b.insert(&tf("base_link", "cam", 0, [0.0, 0.0, 1.0], 0.0), true)
            .unwrap();
        let m = b.lookup("map", "cam", 500, 0).unwrap();
        assert!((m.translation.vector - nalgebra::Vector3::new(1.0, 0.0, 1.0)).norm() < 1e-12);
        let (_, _, yaw) = m.rotation.euler_angles();
        assert!((yaw - std::f64::consts::FRAC_PI_4).abs() < 1e-12);
        // The inverse direction.
        let inv = b.lookup("cam", "map", 500, 0).unwrap();
        assert!((inv * m).translation.vector.norm() < 1e-12);
        let e = b.lookup("map", "cam", 2_000, 0).unwrap_err();
        assert_eq!(
            e.to_string(),
            "no TF for \"map\" -> \"base_link\" at t = 0.000002000 s: its samples cover \
             0.000000000 s to 0.000001000 s"
        );
        assert_eq!(e.gap_ns(), Some(1_000));
        assert_eq!(secs(1_712_345_678_000_000_123), "1712345678.000000123 s");
        assert_eq!(secs(-1_500_000_000), "-1.500000000 s");
        assert!(b.lookup("map", "cam", 1_050, 100).is_ok());
        assert!(matches!(
            b.lookup("map", "lidar", 0, 0),
            Err(TfError::NoPath { .. })
        ));
    }

    #[test]
    fn rejects_bad_quaternions_and_second_parents() {
        let mut b = TfBuffer::new();
        let mut t = tf("map", "a", 0, [0.0; 3], 0.0);
        t.rotation = [0.0; 4];
        assert!(matches!(
            b.insert(&t, false),
            Err(TfError::BadRotation { .. })
        ));
        // w = 0 is a valid half-turn.
        let mut t = tf("map", "a", 0, [0.0; 3], 0.0);
        t.rotation = [0.0, 0.0, 2.0, 0.0];
        b.insert(&t, true).unwrap();
        let m = b.lookup("map", "a", 0, 0).unwrap();
        assert!(
            (m * nalgebra::Point3::new(1.0, 0.0, 0.0) - nalgebra::Point3::new(-1.0, 0.0, 0.0))
                .norm()
                < 1e-12
        );
        assert!(matches!(
            b.insert(&tf("odom", "a", 0, [0.0; 3], 0.0), true),
            Err(TfError::TwoParents { .. })
        ));
    }
}
