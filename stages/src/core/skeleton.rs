//! The virtual humans: one 15-joint skeleton (CAD-60 order) per affordance, as JSON files
//! (`affordance`, `torso_height_m`, `joints`). The three built-in affordances' files ship in
//! `data/skeletons/` and are compiled in ([`builtin`]); any other affordance's file is read at
//! run time ([`read_dir`]: featurise's `skeletons` input), and replaces a built-in one of the
//! same name. Featurise records the skeleton it placed in every shard's `affmap.features`
//! metadata ([`Placed`]), so every later stage draws or checks the skeleton the features were
//! made with, whatever its source.

use serde::Deserialize;

use crate::core::affordance::Affordance;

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
/// A message naming what is wrong (a malformed affordance name, missing or misordered joints,
/// non-finite values).
pub fn parse(text: &str) -> Result<Skeleton, String> {
    let f: File = serde_json::from_str(text).map_err(|e| format!("not a skeleton file: {e}"))?;
    let affordance = Affordance::parse(&f.affordance)?;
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
    if !(f.torso_height_m > 0.0 && f.torso_height_m < 3.0) {
        return Err(format!(
            "torso_height_m = {} is not a person's torso height (0 < h < 3 m)",
            f.torso_height_m
        ));
    }
    Ok(Skeleton {
        affordance,
        torso_height_m: f.torso_height_m,
        joints,
    })
}

/// The shipped JSON of a built-in affordance's skeleton (`data/skeletons/<name>.json`,
/// compiled in); `None` for any other affordance.
pub fn shipped_text(a: Affordance) -> Option<&'static str> {
    Some(match a.name() {
        "sitting_relaxing" => include_str!("../../../data/skeletons/sitting_relaxing.json"),
        "sitting_working" => include_str!("../../../data/skeletons/sitting_working.json"),
        "standing_working" => include_str!("../../../data/skeletons/standing_working.json"),
        _ => return None,
    })
}

/// A skeleton with the file it came from: what featurise places and records in its shards'
/// metadata (`skeleton`: the file's BLAKE3 and its JSON), and what later stages read back
/// ([`Placed::from_meta`]).
#[derive(Debug, Clone, PartialEq)]
pub struct Placed {
    /// The skeleton.
    pub skeleton: Skeleton,
    /// The file's text.
    pub text: String,
}

impl std::ops::Deref for Placed {
    type Target = Skeleton;
    fn deref(&self) -> &Skeleton {
        &self.skeleton
    }
}

impl Placed {
    /// Parse a skeleton file's text.
    ///
    /// # Errors
    /// As [`parse`].
    pub fn from_text(text: String) -> Result<Self, String> {
        Ok(Self {
            skeleton: parse(&text)?,
            text,
        })
    }

    /// The built-in skeleton of `a`, if it has one.
    pub fn builtin(a: Affordance) -> Option<Self> {
        shipped_text(a).map(|t| Self {
            skeleton: builtin_parsed(a, t),
            text: t.to_owned(),
        })
    }

    /// BLAKE3 of the file's bytes, hex.
    pub fn blake3(&self) -> String {
        blake3::hash(self.text.as_bytes()).to_hex().to_string()
    }

    /// `{"blake3": …, "file": <the file's JSON>}`, as featurise records it.
    pub fn to_meta(&self) -> serde_json::Value {
        let file: serde_json::Value =
            serde_json::from_str(&self.text).unwrap_or(serde_json::Value::Null);
        serde_json::json!({ "blake3": self.blake3(), "file": file })
    }

    /// The skeleton recorded by [`Placed::to_meta`] (the file's JSON re-serialised: the same
    /// skeleton, not necessarily the same bytes, so the recorded BLAKE3 is returned beside it).
    ///
    /// # Errors
    /// When the value is not such a record.
    pub fn from_meta(v: &serde_json::Value) -> Result<(Skeleton, String), String> {
        let blake3 = v["blake3"]
            .as_str()
            .ok_or("the skeleton record has no blake3")?
            .to_owned();
        let skeleton = parse(&v["file"].to_string())?;
        Ok((skeleton, blake3))
    }
}

/// Every skeleton file (`*.json`) in `dir`, by the affordance each names; two files naming
/// one affordance are an error.
///
/// # Errors
/// When the directory cannot be read, a file is not a skeleton (the message names it), or two
/// files name the same affordance.
pub fn read_dir(
    dir: &std::path::Path,
) -> Result<std::collections::BTreeMap<Affordance, (std::path::PathBuf, Placed)>, String> {
    let rd = std::fs::read_dir(dir).map_err(|e| format!("cannot list {}: {e}", dir.display()))?;
    let mut files: Vec<std::path::PathBuf> = Vec::new();
    for e in rd {
        let p = e
            .map_err(|e| format!("cannot list {}: {e}", dir.display()))?
            .path();
        if p.extension().is_some_and(|x| x == "json") {
            files.push(p);
        }
    }
    files.sort();
    let mut out = std::collections::BTreeMap::new();
    for p in files {
        let text =
            std::fs::read_to_string(&p).map_err(|e| format!("cannot read {}: {e}", p.display()))?;
        let placed = Placed::from_text(text).map_err(|e| format!("{}: {e}", p.display()))?;
        let a = placed.skeleton.affordance;
        if let Some((first, _)) = out.insert(a, (p.clone(), placed)) {
            return Err(format!(
                "{} and {} are both skeletons of affordance {a}: keep one",
                first.display(),
                p.display()
            ));
        }
    }
    Ok(out)
}

/// What the compiled-in skeletons of `affordances` contribute to a stage's cache key
/// ([`pipeline::Stage::embedded`]): `{"skeletons": {name: BLAKE3 of the JSON file}}` for the
/// built-in ones (others come from input files, which the key holds by content), so an edited
/// `data/skeletons/*.json` reruns the stages that place or draw skeletons.
pub fn key_data(affordances: &[Affordance]) -> serde_json::Value {
    let files: serde_json::Map<String, serde_json::Value> = affordances
        .iter()
        .filter_map(|a| {
            shipped_text(*a).map(|t| {
                (
                    a.name().to_owned(),
                    blake3::hash(t.as_bytes()).to_hex().to_string().into(),
                )
            })
        })
        .collect();
    serde_json::json!({ "skeletons": files })
}

/// The shipped skeleton of a built-in affordance; `None` for any other.
pub fn builtin(a: Affordance) -> Option<Skeleton> {
    shipped_text(a).map(|t| builtin_parsed(a, t))
}

/// A shipped file, parsed. The shipped files are checked by the tests below; a parse failure
/// here is a packaging bug.
fn builtin_parsed(a: Affordance, text: &str) -> Skeleton {
    parse(text).unwrap_or_else(|e| unreachable_skeleton(a, &e))
}

#[allow(clippy::panic)]
fn unreachable_skeleton(a: Affordance, e: &str) -> Skeleton {
    panic!("the shipped skeleton for {a:?} does not parse: {e} (this is a bug in affmap)")
}

/// A skeleton placed at a pose: joint positions in the grid frame.
pub fn place(s: &Skeleton, pose: [f64; 4]) -> [[f64; 3]; 15] {
    let (sn, cs) = pose[3].sin_cos();
    let mut out = [[0.0; 3]; 15];
    for (o, j) in out.iter_mut().zip(&s.joints) {
        *o = [
            pose[0] + cs * j[0] - sn * j[1],
            pose[1] + sn * j[0] + cs * j[1],
            pose[2] + j[2],
        ];
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The key data hashes the files as they are in `data/skeletons/`, one entry per
    /// affordance asked for, so an edited file changes the key of every stage that uses it.
    #[test]
    fn the_key_data_is_the_hash_of_each_shipped_file() {
        let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../data/skeletons");
        let k = key_data(&Affordance::BUILTIN);
        let files = k["skeletons"].as_object().unwrap();
        assert_eq!(files.len(), 3);
        for a in Affordance::BUILTIN {
            let bytes = std::fs::read(dir.join(format!("{}.json", a.name()))).unwrap();
            assert_eq!(files[a.name()], blake3::hash(&bytes).to_hex().to_string());
        }
        let one = key_data(&[Affordance::SITTING_WORKING]);
        assert_eq!(one["skeletons"].as_object().unwrap().len(), 1);
        assert_ne!(one, k);
    }

    #[test]
    fn shipped_skeletons_are_plausible() {
        for a in Affordance::BUILTIN {
            let s = builtin(a).unwrap();
            assert_eq!(s.affordance, a);
            let head = s.torso_height_m + s.joints[0][2];
            let foot = s.torso_height_m + s.joints[13][2];
            assert!(foot.abs() < 0.1, "{a:?}: feet at {foot}");
            match a {
                Affordance::STANDING_WORKING => {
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

/// Bones drawn in pictures: pairs of joint indices.
pub const BONES: [(usize, usize); 14] = [
    (0, 1),
    (1, 2),
    (1, 3),
    (3, 4),
    (4, 11),
    (1, 5),
    (5, 6),
    (6, 12),
    (2, 7),
    (7, 8),
    (8, 13),
    (2, 9),
    (9, 10),
    (10, 14),
];

/// An SVG picture of the shipped skeletons: a front view (x, z) and a side view (y, z) of
/// each, on a floor line, with heights in metres. `data/skeletons/skeletons.svg` is this.
pub fn skeletons_svg() -> String {
    let scale = 160.0; // px per metre
    let (w, h) = (3.0 * 2.0 * 0.9 * scale + 40.0, 2.1 * scale + 60.0);
    let mut s = format!(
        "<svg xmlns=\"http://www.w3.org/2000/svg\" width=\"{w:.0}\" height=\"{h:.0}\" viewBox=\"0 0 {w:.0} {h:.0}\" font-family=\"sans-serif\" font-size=\"11\">\n<rect width=\"100%\" height=\"100%\" fill=\"white\"/>\n"
    );
    let floor = 1.95 * scale + 20.0;
    for (i, a) in Affordance::BUILTIN.iter().enumerate() {
        let sk = builtin_parsed(*a, shipped_text(*a).unwrap_or_default());
        for (v, (axis, label)) in [(0usize, "front"), (1usize, "side")].iter().enumerate() {
            let cx = 20.0 + (i as f64 * 2.0 + v as f64) * 0.9 * scale + 0.45 * scale;
            let px = |p: &[f64; 3]| {
                (
                    cx + p[*axis] * scale,
                    floor - (sk.torso_height_m + p[2]) * scale,
                )
            };
            s.push_str(&format!(
                "<line x1=\"{:.1}\" y1=\"{floor:.1}\" x2=\"{:.1}\" y2=\"{floor:.1}\" stroke=\"#999\"/>\n",
                cx - 0.4 * scale,
                cx + 0.4 * scale
            ));
            for (a0, b0) in BONES {
                let (x1, y1) = px(&sk.joints[a0]);
                let (x2, y2) = px(&sk.joints[b0]);
                s.push_str(&format!("<line x1=\"{x1:.1}\" y1=\"{y1:.1}\" x2=\"{x2:.1}\" y2=\"{y2:.1}\" stroke=\"#1f4e8c\" stroke-width=\"3\"/>\n"));
            }
            for (k, p) in sk.joints.iter().enumerate() {
                let (x, y) = px(p);
                let fill = if k == 2 { "#c0392b" } else { "#1f4e8c" };
                s.push_str(&format!(
                    "<circle cx=\"{x:.1}\" cy=\"{y:.1}\" r=\"4\" fill=\"{fill}\"/>\n"
                ));
            }
            s.push_str(&format!(
                "<text x=\"{cx:.1}\" y=\"{:.1}\" text-anchor=\"middle\">{} · {label}</text>\n",
                floor + 22.0,
                a.name().split('_').collect::<Vec<_>>().join(" ")
            ));
        }
    }
    s.push_str(&format!("<text x=\"20\" y=\"16\">torso (red) heights: relaxing 0.72 m, working 0.82 m, standing 1.20 m; 1 m = {scale:.0} px</text>\n</svg>\n"));
    s
}

#[cfg(test)]
mod picture_tests {
    #[test]
    fn the_shipped_picture_is_current() {
        let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
            .join("../data/skeletons/skeletons.svg");
        let want = super::skeletons_svg();
        if std::env::var_os("AFFMAP_UPDATE_PICTURES").is_some() {
            std::fs::write(&path, &want).unwrap();
        }
        let have = std::fs::read_to_string(&path).unwrap_or_default();
        assert!(
            have == want,
            "data/skeletons/skeletons.svg is stale: rerun with AFFMAP_UPDATE_PICTURES=1"
        );
    }
}
