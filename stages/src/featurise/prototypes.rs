//! Skeleton prototypes from recorded sequences (first paper, section III.A): parse CAD-60
//! skeleton files, bring every frame into the torso-centred, facing-+y frame, cluster the
//! postures with k-means, and take the most frequent posture of each cluster.
//!
//! CAD-60 text format: one frame per line, comma-separated: the frame number; then 11 joints
//! (head, neck, torso, left shoulder, left elbow, right shoulder, right elbow, left hip, left
//! knee, right hip, right knee) each as a 3×3 orientation (9 values), its confidence, a
//! position in millimetres (3 values) and its confidence; then 4 joints (left hand, right hand,
//! left foot, right foot) as a position in mm and a confidence. A line `END` closes a file.
//! Kinect coordinates are x right, y up, z away from the sensor; affmap's are x right,
//! y forward, z up, so (x, y, z) ↦ (x, −z, y).
//!
//! "Most frequent posture": the member with the most other members within `mode_radius_m`
//! (RMS joint distance) — the mode of the cluster — ties going to the one nearest the centroid.

use std::path::Path;

use crate::core::rng::Rng;
use crate::core::skeleton::JOINTS;

/// A posture: 15 joint positions.
pub type Posture = [[f64; 3]; 15];

/// Values per CAD-60 line.
pub const CAD60_VALUES: usize = 1 + 11 * 14 + 4 * 4;

/// Parse one CAD-60 file into frames of 15 joint positions (metres, affmap axes).
///
/// # Errors
/// A message naming the line and what is wrong.
pub fn parse_cad60(text: &str) -> Result<Vec<[[f64; 3]; 15]>, String> {
    let mut frames = Vec::new();
    for (ln, line) in text.lines().enumerate() {
        let line = line.trim();
        if line.is_empty() {
            continue;
        }
        if line == "END" {
            break;
        }
        let vals: Vec<f64> = line
            .trim_end_matches(',')
            .split(',')
            .map(|v| {
                v.trim()
                    .parse::<f64>()
                    .map_err(|_| format!("line {}: {v:?} is not a number", ln + 1))
            })
            .collect::<Result<_, _>>()?;
        if vals.len() != CAD60_VALUES {
            return Err(format!(
                "line {}: {} values, a CAD-60 frame has {CAD60_VALUES}",
                ln + 1,
                vals.len()
            ));
        }
        let mut f = [[0.0; 3]; 15];
        for (j, joint) in f.iter_mut().enumerate() {
            let base = if j < 11 {
                1 + j * 14 + 10
            } else {
                1 + 11 * 14 + (j - 11) * 4
            };
            let (x, y, z) = (
                vals[base] / 1000.0,
                vals[base + 1] / 1000.0,
                vals[base + 2] / 1000.0,
            );
            *joint = [x, -z, y];
        }
        frames.push(f);
    }
    Ok(frames)
}

/// Torso at the origin, shoulders along +x (so the person faces +y).
pub fn normalise(f: &[[f64; 3]; 15]) -> [[f64; 3]; 15] {
    let t = f[2];
    let (l, r) = (f[3], f[5]);
    let a = (r[1] - l[1]).atan2(r[0] - l[0]);
    let (s, c) = (-a).sin_cos();
    let mut out = [[0.0; 3]; 15];
    for (o, p) in out.iter_mut().zip(f) {
        let (x, y) = (p[0] - t[0], p[1] - t[1]);
        *o = [c * x - s * y, s * x + c * y, p[2] - t[2]];
    }
    out
}

/// The postures assigned to cluster `c`.
fn cluster_members<'a>(pts: &'a [Posture], assign: &[usize], c: usize) -> Vec<&'a Posture> {
    pts.iter()
        .zip(assign)
        .filter(|(_, a)| **a == c)
        .map(|(p, _)| p)
        .collect()
}

fn dist2(a: &[[f64; 3]; 15], b: &[[f64; 3]; 15]) -> f64 {
    a.iter()
        .zip(b)
        .map(|(p, q)| (p[0] - q[0]).powi(2) + (p[1] - q[1]).powi(2) + (p[2] - q[2]).powi(2))
        .sum()
}

fn lloyd(pts: &[[[f64; 3]; 15]], k: usize, seed: u64) -> (Vec<[[f64; 3]; 15]>, Vec<usize>) {
    let mut rng = Rng::new(seed);
    let mut centres = vec![pts[(rng.next_u64() % pts.len() as u64) as usize]];
    while centres.len() < k {
        let d: Vec<f64> = pts
            .iter()
            .map(|p| {
                centres
                    .iter()
                    .map(|c| dist2(p, c))
                    .fold(f64::INFINITY, f64::min)
            })
            .collect();
        let total: f64 = d.iter().sum();
        let mut target = rng.unit() * total;
        let mut pick = pts.len() - 1;
        for (i, di) in d.iter().enumerate() {
            if target <= *di {
                pick = i;
                break;
            }
            target -= di;
        }
        centres.push(pts[pick]);
    }
    let mut assign = vec![0usize; pts.len()];
    for _ in 0..100 {
        let mut changed = false;
        for (i, p) in pts.iter().enumerate() {
            let best = (0..k)
                .min_by(|a, b| dist2(p, &centres[*a]).total_cmp(&dist2(p, &centres[*b])))
                .unwrap_or(0);
            if best != assign[i] {
                assign[i] = best;
                changed = true;
            }
        }
        for (c, centre) in centres.iter_mut().enumerate() {
            let members = cluster_members(pts, &assign, c);
            if members.is_empty() {
                continue;
            }
            let mut m = [[0.0; 3]; 15];
            for p in &members {
                for j in 0..15 {
                    for a in 0..3 {
                        m[j][a] += p[j][a] / members.len() as f64;
                    }
                }
            }
            *centre = m;
        }
        if !changed {
            break;
        }
    }
    (centres, assign)
}

/// k-means (k-means++ seeding, Lloyd iterations, ten restarts) over normalised postures; returns each
/// cluster's most frequent posture and its size, largest cluster first.
///
/// # Errors
/// If there are fewer frames than clusters.
pub fn prototypes(
    frames: &[[[f64; 3]; 15]],
    k: usize,
    seed: u64,
    mode_radius_m: f64,
) -> Result<Vec<(Posture, usize)>, String> {
    if frames.len() < k || k == 0 {
        return Err(format!("{} frames cannot make {k} clusters", frames.len()));
    }
    let pts: Vec<[[f64; 3]; 15]> = frames.iter().map(normalise).collect();
    // Ten k-means++ restarts; keep the lowest within-cluster sum of squares.
    let mut best: Option<(f64, Vec<Posture>, Vec<usize>)> = None;
    for restart in 0..10u64 {
        let (centres, assign) = lloyd(&pts, k, seed.wrapping_add(restart));
        let inertia: f64 = pts
            .iter()
            .zip(&assign)
            .map(|(p, a)| dist2(p, &centres[*a]))
            .sum();
        if best.as_ref().is_none_or(|b| inertia < b.0) {
            best = Some((inertia, centres, assign));
        }
    }
    let Some((_, centres, assign)) = best else {
        return Err("no clustering".into());
    };
    let r2 = mode_radius_m * mode_radius_m * 15.0;
    let mut out = Vec::new();
    for (c, centre) in centres.iter().enumerate() {
        let members = cluster_members(&pts, &assign, c);
        if members.is_empty() {
            continue;
        }
        let best = members
            .iter()
            .map(|p| {
                (
                    members.iter().filter(|q| dist2(p, q) <= r2).count(),
                    -dist2(p, centre),
                    *p,
                )
            })
            .max_by(|a, b| a.0.cmp(&b.0).then(a.1.total_cmp(&b.1)))
            .map(|x| *x.2);
        if let Some(b) = best {
            out.push((b, members.len()));
        }
    }
    out.sort_by_key(|x| std::cmp::Reverse(x.1));
    Ok(out)
}

/// Write a posture in CAD-60 text format (orientations identity, confidences 1), inverting
/// the axis change of [`parse_cad60`]. For tests and for exporting prototypes.
pub fn to_cad60_line(frame_no: usize, f: &[[f64; 3]; 15]) -> String {
    let mut v: Vec<String> = vec![frame_no.to_string()];
    for (j, p) in f.iter().enumerate() {
        let mm = [p[0] * 1000.0, p[2] * 1000.0, -p[1] * 1000.0];
        if j < 11 {
            v.extend(
                ["1", "0", "0", "0", "1", "0", "0", "0", "1", "1"]
                    .iter()
                    .map(|s| (*s).to_owned()),
            );
        }
        v.extend(mm.iter().map(|x| format!("{x:.1}")));
        v.push("1".into());
    }
    v.join(",")
}

/// Derive prototypes from CAD-60 files and write them as skeleton JSON (`prototype_<i>.json`).
///
/// # Errors
/// A message naming the file on a parse or write failure.
pub fn derive_files(
    files: &[std::path::PathBuf],
    k: usize,
    seed: u64,
    out: &Path,
) -> Result<Vec<std::path::PathBuf>, String> {
    let mut frames = Vec::new();
    for f in files {
        let text = std::fs::read_to_string(f).map_err(|e| format!("{}: {e}", f.display()))?;
        frames.extend(parse_cad60(&text).map_err(|e| format!("{}: {e}", f.display()))?);
    }
    let protos = prototypes(&frames, k, seed, 0.05)?;
    std::fs::create_dir_all(out).map_err(|e| format!("{}: {e}", out.display()))?;
    let mut written = Vec::new();
    for (i, (p, n)) in protos.iter().enumerate() {
        let feet = p[13][2].min(p[14][2]);
        let doc = serde_json::json!({
            "affordance": format!("prototype_{i}"),
            "frame": "torso-centred: x right, y forward, z up; metres",
            "torso_height_m": -feet + 0.05,
            "provenance": format!("k-means prototype {i} of {k} (the most frequent of {n} postures) from {} CAD-60 files", files.len()),
            "joints": JOINTS.iter().zip(p).map(|(name, q)| serde_json::json!({"name": name, "x_m": q[0], "y_m": q[1], "z_m": q[2]})).collect::<Vec<_>>(),
        });
        let path = out.join(format!("prototype_{i}.json"));
        std::fs::write(&path, serde_json::to_vec_pretty(&doc).unwrap_or_default())
            .map_err(|e| format!("{}: {e}", path.display()))?;
        written.push(path);
    }
    Ok(written)
}

/// `affmap skeletons`: derive skeleton prototypes by k-means from CAD-60 recordings.
pub fn skeletons_extension() -> pipeline::cli::Extension {
    let command = clap::Command::new("skeletons")
        .about("Derive skeleton prototypes (k-means, most frequent posture per cluster) from CAD-60 skeleton files")
        .arg(clap::Arg::new("k").long("k").value_parser(clap::value_parser!(usize)).default_value("3").help("clusters"))
        .arg(clap::Arg::new("seed").long("seed").value_parser(clap::value_parser!(u64)).default_value("0").help("seed"))
        .arg(clap::Arg::new("out").long("out").required(true).value_parser(clap::value_parser!(std::path::PathBuf)).help("output directory"))
        .arg(clap::Arg::new("files").required(true).num_args(1..).value_parser(clap::value_parser!(std::path::PathBuf)).help("CAD-60 text files"));
    pipeline::cli::Extension {
        command,
        handler: run_skeletons,
    }
}

fn run_skeletons(m: &clap::ArgMatches) -> std::process::ExitCode {
    let files: Vec<std::path::PathBuf> = m
        .get_many::<std::path::PathBuf>("files")
        .map(|v| v.cloned().collect())
        .unwrap_or_default();
    let k = m.get_one::<usize>("k").copied().unwrap_or(3);
    let seed = m.get_one::<u64>("seed").copied().unwrap_or(0);
    let Some(out) = m.get_one::<std::path::PathBuf>("out") else {
        return std::process::ExitCode::from(2);
    };
    match derive_files(&files, k, seed, out) {
        Ok(w) => {
            for p in w {
                eprintln!("wrote {}", p.display());
            }
            std::process::ExitCode::SUCCESS
        }
        Err(e) => {
            eprintln!("error: affmap skeletons: {e}");
            std::process::ExitCode::from(pipeline::cli::EXIT_USAGE)
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::core::affordance::Affordance;
    use crate::core::skeleton::builtin;

    #[test]
    fn jittered_recordings_give_back_the_shipped_skeletons() {
        let mut rng = Rng::new(21);
        let mut text_files = Vec::new();
        for (ai, a) in Affordance::BUILTIN.iter().enumerate() {
            let s = builtin(*a).unwrap();
            let mut lines = Vec::new();
            // 200 frames near the posture, plus 40 transitional frames between postures.
            for n in 0..240 {
                let (yaw, tx, ty) = (
                    rng.range(-3.0, 3.0),
                    rng.range(-2.0, 2.0),
                    rng.range(1.0, 4.0),
                );
                let (sn, cs) = yaw.sin_cos();
                let noise = if n < 200 { 0.01 } else { 0.06 };
                let mut f = [[0.0; 3]; 15];
                for (j, p) in s.joints.iter().enumerate() {
                    let q = [
                        p[0] + noise * rng.normal(),
                        p[1] + noise * rng.normal(),
                        p[2] + noise * rng.normal(),
                    ];
                    f[j] = [
                        tx + cs * q[0] - sn * q[1],
                        ty + sn * q[0] + cs * q[1],
                        s.torso_height_m + q[2],
                    ];
                }
                lines.push(to_cad60_line(n + 1, &f));
            }
            lines.push("END".into());
            text_files.push((ai, lines.join("\n")));
        }
        let mut frames = Vec::new();
        for (_, t) in &text_files {
            frames.extend(parse_cad60(t).unwrap());
        }
        assert_eq!(frames.len(), 720);
        let protos = prototypes(&frames, 3, 5, 0.05).unwrap();
        assert_eq!(protos.len(), 3);
        for a in Affordance::BUILTIN {
            let s = builtin(a).unwrap();
            let truth = normalise(&s.joints);
            let best = protos
                .iter()
                .map(|(p, _)| (dist2(p, &truth) / 15.0).sqrt())
                .fold(f64::INFINITY, f64::min);
            assert!(best < 0.03, "{a:?}: nearest prototype is {best} m RMS away");
        }
        assert!(parse_cad60("1,2,3").unwrap_err().contains("171"));
    }
}
