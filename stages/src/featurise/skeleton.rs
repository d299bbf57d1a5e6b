//! The virtual humans: one 15-joint skeleton (CAD-60 order) per affordance, shipped as JSON in
//! `data/skeletons/` and embedded in the binary so it is self-contained.

use serde::Deserialize;

use crate::synth::room::Affordance;

/// CAD-60 joint order.
pub const JOINTS: [&str; 15] = [
    "head",
    "neck",
    "torso",
    "left_shoulder",
    "left_elbow",
    "right_shoulder",
    "right_elbow",
    "left_hip",
    "left_knee",
    "right_hip",
    "right_knee",
    "left_hand",
    "right_hand",
    "left_foot",
    "right_foot",
];

/// A skeleton in its torso-centred frame (x right, y forward, z up), metres.
#[derive(Debug, Clone, PartialEq)]
pub struct Skeleton {
    /// The affordance it models.
    pub affordance: Affordance,
    /// Torso height above the floor in the modelled pose.
    pub torso_height_m: f64,
    /// Joint positions, in [`JOINTS`] order.
    pub joints: [[f64; 3]; 15],
}

#[derive(Deserialize)]
struct Joint {
    name: String,
    x_m: f64,
    y_m: f64,
    z_m: f64,
}

#[derive(Deserialize)]
struct File {
    affordance: String,
    torso_height_m: f64,
    joints: Vec<Joint>,
}

/// Parse a skeleton file.
///
/// # Errors
/// A message naming what is wrong (unknown affordance, missing or misordered joints,
/// non-finite values).
pub fn parse(text: &str) -> Result<Skeleton, String> {
    let f: File = serde_json::from_str(text).map_err(|e| format!("not a skeleton file: {e}"))?;
    let affordance = Affordance::from_name(&f.affordance)
        .ok_or_else(|| format!("unknown affordance {:?}", f.affordance))?;
    if f.joints.len() != 15 {
        return Err(format!("{} joints, expected 15", f.joints.len()));
    }
    let mut joints = [[0.0; 3]; 15];
    for (i, (j, want)) in f.joints.iter().zip(JOINTS).enumerate() {
        if j.name != want {
            return Err(format!(
                "joint {i} is {:?}, expected {want:?} (CAD-60 order)",
                j.name
            ));
        }
        if ![j.x_m, j.y_m, j.z_m, f.torso_height_m]
            .iter()
            .all(|v| v.is_finite())
        {
            return Err(format!("joint {want:?} has a non-finite coordinate"));
        }
        joints[i] = [j.x_m, j.y_m, j.z_m];
    }
    Ok(Skeleton {
        affordance,
        torso_height_m: f.torso_height_m,
        joints,
    })
}

/// The shipped skeleton for `a`.
pub fn builtin(a: Affordance) -> Skeleton {
    let text = match a {
        Affordance::SittingRelaxing => {
            include_str!("../../../data/skeletons/sitting_relaxing.json")
        }
        Affordance::SittingWorking => include_str!("../../../data/skeletons/sitting_working.json"),
        Affordance::StandingWorking => {
            include_str!("../../../data/skeletons/standing_working.json")
        }
    };
    // The shipped files are checked by the tests below; a parse failure here is a packaging bug.
    parse(text).unwrap_or_else(|e| unreachable_skeleton(a, &e))
}

#[allow(clippy::panic)]
fn unreachable_skeleton(a: Affordance, e: &str) -> Skeleton {
    panic!("the shipped skeleton for {a:?} does not parse: {e} (this is a bug in affmap)")
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn shipped_skeletons_are_plausible() {
        for a in Affordance::ALL {
            let s = builtin(a);
            assert_eq!(s.affordance, a);
            let head = s.torso_height_m + s.joints[0][2];
            let foot = s.torso_height_m + s.joints[13][2];
            assert!(foot.abs() < 0.1, "{a:?}: feet at {foot}");
            match a {
                Affordance::StandingWorking => {
                    assert!((head - 1.7).abs() < 0.08, "{a:?}: head at {head}")
                }
                _ => assert!((1.1..1.4).contains(&head), "{a:?}: head at {head}"),
            }
            // Left and right are mirror images across x = 0.
            for (l, r) in [(3, 5), (4, 6), (7, 9), (8, 10), (11, 12), (13, 14)] {
                assert!(
                    (s.joints[l][0] + s.joints[r][0]).abs() < 1e-9,
                    "{a:?}: {l} vs {r}"
                );
            }
        }
        assert!(parse("{}").is_err());
    }
}
