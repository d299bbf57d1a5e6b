//! The report's table of departures from the papers: every setting that decides the numbers,
//! the papers' value, this run's — read from what the run's artefacts record (the voxel grids'
//! metadata, the feature shards' `affmap.features`, the models' params, the searches'
//! `search.json`), never from a second copy of the config — and whether it departs.

use std::collections::BTreeSet;

use crate::learn::evaluation::Evaluation;
use crate::learn::methods::{IterateRule, Method, Selection};
use crate::learn::ssvm::Slack;

/// What a run did, setting by setting, as its artefacts record it. Each list holds the
/// distinct values found (one where every scene and stage agrees).
#[derive(Debug, Clone, Default, PartialEq)]
pub struct RunSettings {
    /// The scenes: whether those in the folds are generated rooms, how many, and the held-out
    /// sources (name, scenes).
    pub synthetic: bool,
    /// Scenes in the folds.
    pub fold_scenes: usize,
    /// Held-out sources: (name, scenes).
    pub held_out: Vec<(String, usize)>,
    /// Whether every affordance's skeleton is affmap's built-in, hand-built prototype.
    pub builtin_skeletons: bool,
    /// Voxel edges, metres.
    pub voxel_m: Vec<f64>,
    /// Points a voxel needs to be occupied.
    pub min_points: Vec<u32>,
    /// What the distance transform measures distance to (`occupied`, `horizontal`).
    pub dt_source: Vec<String>,
    /// How the distance features sample it (`nearest`, `trilinear`).
    pub lookup: Vec<String>,
    /// (headings, step in radians).
    pub headings: Vec<(u64, f64)>,
    /// Levels around the torso height.
    pub z_levels: Vec<Vec<i64>>,
    /// Every n-th voxel column.
    pub xy_stride: Vec<u64>,
    /// Whether poses with the torso in an occupied voxel were left out.
    pub pruned: Vec<bool>,
    /// The normal cube (size, cell, components, source), or `None` without normal features.
    pub normal_cube: Vec<Option<(f64, f64, usize, String)>>,
    /// Per S-SVM stage: (stage, slack, bias, standardised, iterate rule, ε, C grid).
    pub ssvm: Vec<SsvmForm>,
    /// Per train stage: (stage, selection).
    pub selection: Vec<(String, Selection)>,
    /// Whether a Gaussian model was trained.
    pub gaussian: bool,
    /// Folds.
    pub k: u32,
    /// What drove each object search (its maps' method, and whether it read the Gaussian
    /// model's log-likelihood as eq. 7's likelihood); empty without a search.
    pub search: Vec<(String, bool)>,
}

/// One S-SVM stage's form.
#[derive(Debug, Clone, PartialEq)]
pub struct SsvmForm {
    /// The stage.
    pub stage: String,
    /// One slack pooled or per scene.
    pub slack: Slack,
    /// A bias feature.
    pub bias: bool,
    /// Standardised features.
    pub standardise: bool,
    /// The validation-best iterate kept.
    pub by_iterate: bool,
    /// ε.
    pub epsilon: Option<f64>,
    /// The C values tried.
    pub c_grid: Vec<f64>,
}

/// One row: the setting, the papers' value, this run's, and whether it departs (`None`: the
/// papers do not say, so no value of it departs).
#[derive(Debug, Clone, PartialEq)]
pub struct Departure {
    /// The setting.
    pub setting: &'static str,
    /// What the papers do.
    pub paper: &'static str,
    /// What this run did.
    pub here: String,
    /// Whether it departs from the papers.
    pub departs: Option<bool>,
}

/// Distinct values, in first-seen order.
fn push<T: PartialEq>(v: &mut Vec<T>, x: T) {
    if !v.contains(&x) {
        v.push(x);
    }
}

impl RunSettings {
    /// Gather the featurise settings, the models' forms and the folds from an evaluation
    /// (the rest — data, skeletons, grids, searches — the caller adds).
    pub fn from_evaluation(ev: &Evaluation) -> Self {
        let mut s = RunSettings::default();
        for spec in ev.featurise.values() {
            if let Some(l) = spec["lookup"].as_str() {
                push(&mut s.lookup, l.to_owned());
            }
            if let (Some(n), Some(step)) = (
                spec["theta_steps"].as_u64(),
                spec["theta_step_rad"].as_f64(),
            ) {
                push(&mut s.headings, (n, step));
            }
            if let Some(z) = spec["z_levels"].as_array() {
                push(
                    &mut s.z_levels,
                    z.iter().filter_map(serde_json::Value::as_i64).collect(),
                );
            }
            if let Some(x) = spec["xy_stride"].as_u64() {
                push(&mut s.xy_stride, x);
            }
            if let Some(p) = spec["prune_torso_in_obstacle"].as_bool() {
                push(&mut s.pruned, p);
            }
            let c = &spec["normal_cube"];
            push(
                &mut s.normal_cube,
                c.as_object().map(|_| {
                    (
                        c["size_m"].as_f64().unwrap_or(f64::NAN),
                        c["cell_m"].as_f64().unwrap_or(f64::NAN),
                        c["components"].as_array().map_or(0, Vec::len),
                        c["source"].as_str().unwrap_or("voxel_centre").to_owned(),
                    )
                }),
            );
        }
        let mut seen = BTreeSet::new();
        for f in &ev.folds {
            s.k = s.k.max(f.fold + 1);
            if !seen.insert(f.name.clone()) {
                continue;
            }
            s.selection.push((f.name.clone(), f.selection));
            s.gaussian |= f.method == Method::Gaussian;
            if f.method == Method::SsvmF1 {
                let fm = f.formulation.unwrap_or_default();
                let mut c_grid: Vec<f64> = Vec::new();
                for c in &f.candidates {
                    if let Some(v) = c.hyper.get("c") {
                        push(&mut c_grid, *v);
                    }
                }
                s.ssvm.push(SsvmForm {
                    stage: f.name.clone(),
                    slack: fm.slack,
                    bias: fm.bias,
                    standardise: fm.standardise,
                    by_iterate: f.iterate == Some(IterateRule::ValidationBest),
                    epsilon: f.epsilon,
                    c_grid,
                });
            }
        }
        s
    }
}

/// `a, b (stage)`-style lists.
fn list<T>(v: &[T], f: impl Fn(&T) -> String) -> String {
    if v.is_empty() {
        "—".to_owned()
    } else {
        v.iter().map(f).collect::<Vec<_>>().join("; ")
    }
}

/// Whether any value departs from `paper` (`None` for no values).
fn any_not<T>(v: &[T], ok: impl Fn(&T) -> bool) -> Option<bool> {
    (!v.is_empty()).then(|| v.iter().any(|x| !ok(x)))
}

/// Once where every stage agrees, else each value with the stages that ran it (values in
/// first-seen order).
fn per_stage(v: &[(String, String)]) -> String {
    let mut groups: Vec<(&String, Vec<&str>)> = Vec::new();
    for (stage, x) in v {
        match groups.iter_mut().find(|g| g.0 == x) {
            Some(g) => g.1.push(stage),
            None => groups.push((x, vec![stage])),
        }
    }
    match groups.as_slice() {
        [] => "—".into(),
        [(x, _)] => (*x).clone(),
        _ => list(&groups, |(x, st)| format!("{x} ({})", st.join(", "))),
    }
}

/// The table's rows for `s`.
pub fn departures(s: &RunSettings) -> Vec<Departure> {
    let mut rows = Vec::new();
    let mut row = |setting, paper, here: String, departs| {
        rows.push(Departure {
            setting,
            paper,
            here,
            departs,
        });
    };
    let mut data = if s.synthetic {
        format!(
            "{} generated rooms (`synth_scenes`, labels from the generator's rules)",
            s.fold_scenes
        )
    } else {
        format!("{} scenes of the pipeline's dataset", s.fold_scenes)
    };
    for (src, n) in &s.held_out {
        data.push_str(&format!(
            "; source `{src}` ({n} scenes) held out as a test set"
        ));
    }
    row(
        "data",
        "real 3-D scans of indoor rooms, labelled by hand",
        data,
        s.synthetic.then_some(true),
    );
    row(
        "skeleton prototypes",
        "derived from CAD-60 recordings",
        if s.builtin_skeletons {
            "affmap's built-in prototypes, hand-built from adult anthropometry".into()
        } else {
            "the pipeline's skeleton files".into()
        },
        s.builtin_skeletons.then_some(true),
    );
    row(
        "voxel size",
        "0.1 m",
        list(&s.voxel_m, |v| format!("{v} m")),
        any_not(&s.voxel_m, |v| (*v - 0.1).abs() < 1e-9),
    );
    row(
        "occupied voxel",
        "a voxel holding a point of the cloud",
        list(&s.min_points, |n| {
            format!("≥ {n} point{}", if *n == 1 { "" } else { "s" })
        }),
        any_not(&s.min_points, |n| *n <= 1),
    );
    let gaussian_dt = if s.gaussian {
        " (the Gaussian model's too: the second paper uses OC_h, horizontal surfaces)"
    } else {
        ""
    };
    row(
        "distance transform of",
        "every occupied voxel, OC (eq. 1); the object-search paper's Gaussian model: OC_h",
        list(&s.dt_source, |d| format!("{d}{gaussian_dt}")),
        any_not(&s.dt_source, |d| d == "occupied" && !s.gaussian),
    );
    row(
        "distance lookup at a joint",
        "DT at the joint's position (eq. 2; how it is sampled is not stated)",
        list(&s.lookup, String::clone),
        None,
    );
    row(
        "headings",
        "63 × 0.1 rad",
        list(&s.headings, |(n, st)| format!("{n} × {st} rad")),
        any_not(&s.headings, |(n, st)| *n == 63 && (*st - 0.1).abs() < 1e-9),
    );
    row(
        "heights",
        "the torso's level and one voxel above and below",
        list(&s.z_levels, |z| format!("levels {z:?} around the torso")),
        any_not(&s.z_levels, |z| *z == [-1, 0, 1]),
    );
    row(
        "voxel columns",
        "every column",
        list(&s.xy_stride, |x| {
            if *x == 1 {
                "every column".into()
            } else {
                format!("one column in {x} along x and along y")
            }
        }),
        any_not(&s.xy_stride, |x| *x == 1),
    );
    row(
        "poses left out",
        "none (every grid location)",
        list(&s.pruned, |p| {
            if *p {
                "poses with the torso in an occupied voxel".into()
            } else {
                "none".into()
            }
        }),
        any_not(&s.pruned, |p| !p),
    );
    row(
        "normal cube",
        "1 m cube of 0.1 m cells, 3 components",
        list(&s.normal_cube, |c| match c {
            Some((size, cell, comp, _)) => format!(
                "{size} m cube of {cell} m cells, {comp} component{}",
                if *comp == 1 { "" } else { "s" }
            ),
            None => "no normal features".into(),
        }),
        any_not(&s.normal_cube, |c| {
            c.as_ref().is_some_and(|(size, cell, comp, _)| {
                (*size - 1.0).abs() < 1e-9 && (*cell - 0.1).abs() < 1e-9 && *comp == 3
            })
        }),
    );
    let cubes: Vec<&(f64, f64, usize, String)> = s.normal_cube.iter().flatten().collect();
    row(
        "a cell's normal",
        "the mean of the normals of the cloud points inside it",
        list(&cubes, |c| match c.3.as_str() {
            "cell_points" => "the mean of the points' normals (cell_points)".into(),
            other => format!("{other}: the voxel normal sampled at the cell's centre"),
        }),
        any_not(&cubes, |c| c.3 == "cell_points"),
    );
    let form = |f: fn(&SsvmForm) -> String| -> Vec<(String, String)> {
        s.ssvm.iter().map(|x| (x.stage.clone(), f(x))).collect()
    };
    let has = !s.ssvm.is_empty();
    row(
        "S-SVM slack",
        "one per training scene (eq. 6)",
        per_stage(&form(|x| match x.slack {
            Slack::Pooled => "one, pooled".into(),
            Slack::PerScene => "one per scene".into(),
        })),
        has.then(|| s.ssvm.iter().any(|x| x.slack != Slack::PerScene)),
    );
    row(
        "S-SVM model",
        "the iterate best on validation (section IV)",
        per_stage(&form(|x| {
            if x.by_iterate {
                "the validation-best iterate".into()
            } else {
                "the converged optimum".into()
            }
        })),
        has.then(|| s.ssvm.iter().any(|x| !x.by_iterate)),
    );
    row(
        "S-SVM bias feature",
        "not stated",
        per_stage(&form(|x| if x.bias { "yes".into() } else { "no".into() })),
        None,
    );
    row(
        "S-SVM feature scaling",
        "not stated",
        per_stage(&form(|x| {
            if x.standardise {
                "standardised".into()
            } else {
                "raw".into()
            }
        })),
        None,
    );
    row(
        "S-SVM ε and C grid",
        "not stated (SVM-perf)",
        per_stage(&form(|x| {
            format!(
                "ε = {}, C ∈ {:?}",
                x.epsilon.map_or("?".into(), |e| e.to_string()),
                x.c_grid
            )
        })),
        None,
    );
    let sel: Vec<(String, String)> = s
        .selection
        .iter()
        .map(|(st, x)| {
            (
                st.clone(),
                match x {
                    Selection::Holdout => "the split's validation scenes".to_owned(),
                    Selection::Rotated => "rotated over every training scene".to_owned(),
                },
            )
        })
        .collect();
    row(
        "selection",
        "a validation set",
        per_stage(&sel),
        (!sel.is_empty()).then(|| s.selection.iter().any(|x| x.1 != Selection::Holdout)),
    );
    row(
        "evaluation",
        "k-fold cross-validation over scenes (k not stated)",
        format!("k = {} folds grouped by scene", s.k),
        None,
    );
    if !s.search.is_empty() {
        row(
            "object search driven by",
            "the Gaussian model's affordance likelihood (eq. 7)",
            list(&s.search, |(m, eq7)| {
                if *eq7 {
                    "the Gaussian model's eq. 7".into()
                } else {
                    format!("the {m} model's map")
                }
            }),
            Some(s.search.iter().any(|x| !x.1)),
        );
    }
    rows
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The papers' own settings.
    fn paper() -> RunSettings {
        RunSettings {
            synthetic: false,
            fold_scenes: 12,
            held_out: vec![],
            builtin_skeletons: false,
            voxel_m: vec![0.1],
            min_points: vec![1],
            dt_source: vec!["occupied".into()],
            lookup: vec!["nearest".into()],
            headings: vec![(63, 0.1)],
            z_levels: vec![vec![-1, 0, 1]],
            xy_stride: vec![1],
            pruned: vec![false],
            normal_cube: vec![Some((1.0, 0.1, 3, "cell_points".into()))],
            ssvm: vec![SsvmForm {
                stage: "ssvm".into(),
                slack: Slack::PerScene,
                bias: true,
                standardise: true,
                by_iterate: true,
                epsilon: Some(0.01),
                c_grid: vec![0.1, 1.0],
            }],
            selection: vec![("ssvm".into(), Selection::Holdout)],
            gaussian: false,
            k: 3,
            search: vec![("gaussian".into(), true)],
        }
    }

    fn departing(s: &RunSettings) -> Vec<&'static str> {
        departures(s)
            .into_iter()
            .filter(|d| d.departs == Some(true))
            .map(|d| d.setting)
            .collect()
    }

    /// The papers' settings depart nowhere; each setting changed makes its own row depart,
    /// with the run's value in it.
    #[test]
    fn a_changed_setting_changes_its_row() {
        let base = paper();
        assert_eq!(departing(&base), Vec::<&str>::new());
        let here = |s: &RunSettings, setting: &str| {
            departures(s)
                .into_iter()
                .find(|d| d.setting == setting)
                .unwrap()
                .here
        };
        type Case = (&'static str, Box<dyn Fn(&mut RunSettings)>, &'static str);
        let cases: Vec<Case> = vec![
            (
                "headings",
                Box::new(|s| s.headings = vec![(8, 0.5)]),
                "8 × 0.5 rad",
            ),
            (
                "voxel columns",
                Box::new(|s| s.xy_stride = vec![2]),
                "one column in 2",
            ),
            (
                "occupied voxel",
                Box::new(|s| s.min_points = vec![2]),
                "≥ 2 points",
            ),
            (
                "heights",
                Box::new(|s| s.z_levels = vec![vec![0]]),
                "levels [0]",
            ),
            (
                "normal cube",
                Box::new(|s| s.normal_cube = vec![Some((0.6, 0.2, 3, "cell_points".into()))]),
                "0.6 m cube of 0.2 m cells",
            ),
            (
                "a cell's normal",
                Box::new(|s| s.normal_cube = vec![Some((1.0, 0.1, 3, "voxel_centre".into()))]),
                "voxel_centre",
            ),
            (
                "S-SVM slack",
                Box::new(|s| s.ssvm[0].slack = Slack::Pooled),
                "one, pooled",
            ),
            (
                "S-SVM model",
                Box::new(|s| s.ssvm[0].by_iterate = false),
                "the converged optimum",
            ),
            (
                "selection",
                Box::new(|s| s.selection[0].1 = Selection::Rotated),
                "rotated",
            ),
            (
                "skeleton prototypes",
                Box::new(|s| s.builtin_skeletons = true),
                "hand-built",
            ),
            (
                "data",
                Box::new(|s| s.synthetic = true),
                "12 generated rooms",
            ),
            (
                "poses left out",
                Box::new(|s| s.pruned = vec![true]),
                "torso in an occupied voxel",
            ),
            (
                "distance transform of",
                Box::new(|s| s.dt_source = vec!["horizontal".into()]),
                "horizontal",
            ),
            (
                "object search driven by",
                Box::new(|s| s.search = vec![("gradient_boosting".into(), false)]),
                "gradient_boosting",
            ),
            ("voxel size", Box::new(|s| s.voxel_m = vec![0.05]), "0.05 m"),
        ];
        for (setting, change, shows) in cases {
            let mut s = base.clone();
            change(&mut s);
            assert_eq!(departing(&s), vec![setting], "{setting}");
            assert!(
                here(&s, setting).contains(shows),
                "{setting}: {}",
                here(&s, setting)
            );
        }
        // Stages that differ are named, each with its value.
        let mut s = base.clone();
        let mut other = s.ssvm[0].clone();
        other.stage = "ssvm_pooled".into();
        other.slack = Slack::Pooled;
        s.ssvm.push(other);
        assert_eq!(
            here(&s, "S-SVM slack"),
            "one per scene (ssvm); one, pooled (ssvm_pooled)"
        );
        let mut third = s.ssvm[1].clone();
        third.stage = "ssvm_hat".into();
        s.ssvm.push(third);
        assert_eq!(
            here(&s, "S-SVM slack"),
            "one per scene (ssvm); one, pooled (ssvm_pooled, ssvm_hat)"
        );
        // A Gaussian model on the full occupancy departs from the second paper's OC_h.
        let mut s = base;
        s.gaussian = true;
        assert_eq!(departing(&s), vec!["distance transform of"]);
    }
}
