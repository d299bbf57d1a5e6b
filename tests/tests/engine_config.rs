//! Config errors: a table of bad pipeline files, each with the exact message (file, line and
//! column, TOML path, value, hint) and exit code 2.

#![allow(clippy::unwrap_used)]

mod common;

use common::{Workspace, text};

const HEAD: &str = "version = 1\n[dataset]\nscenes = { stage = \"gen.scenes\" }\n";
const GEN: &str = "[stages.gen]\nkind = \"gen_scenes\"\nparams = { count = 2 }\n";
const STATS: &str =
    "[stages.stats]\nkind = \"scene_stats\"\ninputs = { scene = \"dataset.scenes\" }\n";

fn check(body: &str, args: &[&str], expected: &str) {
    let ws = Workspace::new();
    ws.write("bad.toml", &format!("{HEAD}{body}"));
    let mut a = vec!["plan", "bad.toml"];
    a.extend_from_slice(args);
    let out = ws.testkit(&a);
    assert_eq!(out.status.code(), Some(2), "{body}\n{}", text(&out.stderr));
    let err = text(&out.stderr);
    assert_eq!(err.trim_end(), format!("error: {expected}"), "for:\n{body}");
    assert!(!err.contains("panicked") && !err.contains("backtrace"));
}

#[test]
fn unknown_keys_name_the_key_and_suggest() {
    check(
        &format!("colour = 1\n{GEN}"),
        &[],
        "bad.toml:4:1: dataset.colour: unknown key \"colour\" (allowed keys: scenes, labels)",
    );
    check(
        "[stages.gen]\nkidn = \"gen_scenes\"\nkind = \"gen_scenes\"\n",
        &[],
        "bad.toml:5:1: stages.gen.kidn: unknown key \"kidn\"; did you mean \"kind\"? (allowed keys: \
         kind, inputs, params, description, export)",
    );
    check(
        "[stages.gen]\nkind = \"gen_scenes\"\nparams = { count = 2, sede = 3 }\n",
        &[],
        "bad.toml:6:23: stages.gen.params.sede: unknown key \"sede\"; did you mean \"seed\"? \
         (allowed keys: count, seed, values_per_scene, corrupt)",
    );
    check(
        &format!("[store]\npth = \"x\"\n{GEN}"),
        &[],
        "bad.toml:5:1: store.pth: unknown key \"pth\"; did you mean \"path\"? (allowed keys: path, url)",
    );
}

#[test]
fn wrong_types_and_ranges_name_the_value() {
    check(
        "[stages.gen]\nkind = \"gen_scenes\"\nparams = { count = \"two\" }\n",
        &[],
        "bad.toml:6:20: stages.gen.params.count: invalid type: string \"two\", expected u32",
    );
    check(
        "[stages.gen]\nkind = \"gen_scenes\"\nparams = { count = 0 }\n",
        &[],
        "bad.toml:6:20: stages.gen.params.count: must be in 1..=1000, got 0",
    );
    check(
        &format!(
            "{GEN}[stages.stats]\nkind = \"scene_stats\"\ninputs = {{ scene = \"dataset.scenes\" }}\nparams = {{ scale = -0.5 }}\n"
        ),
        &[],
        "bad.toml:10:20: stages.stats.params.scale: must be > 0, got -0.5",
    );
    check(
        &format!("[resources]\nmemory_mb = 10\n{GEN}"),
        &[],
        "bad.toml:5:13: resources.memory_mb: must be at least 64 (MiB: what a run needs for its \
         own buffers), got 10",
    );
    check(
        GEN,
        &["-P", "version=2"],
        "bad.toml: version: unsupported pipeline file version 2; this affmap reads version 1 (set by -P)",
    );
}

#[test]
fn unknown_kinds_and_missing_inputs() {
    check(
        "[stages.gen]\nkind = \"gen_scenez\"\n",
        &[],
        "bad.toml:5:8: stages.gen.kind: unknown stage kind \"gen_scenez\"; did you mean \
         \"gen_scenes\"? (known kinds: aggregate, gen_scenes, label_join, scene_stats, summarise)",
    );
    check(
        &format!(
            "{GEN}{STATS}[stages.total]\nkind = \"aggregate\"\ninputs = {{ stats = \"stat.stats\" }}\n"
        ),
        &[],
        "bad.toml:12:20: stages.total.inputs.stats: reads \"stat.stats\", but no stage is named \
         \"stat\"; did you mean \"stats\"?",
    );
    check(
        &format!(
            "{GEN}{STATS}[stages.total]\nkind = \"aggregate\"\ninputs = {{ stats = \"stats.stat\" }}\n"
        ),
        &[],
        "bad.toml:12:20: stages.total.inputs.stats: reads \"stats.stat\", but stage \"stats\" \
         (scene_stats) has no output \"stat\"; did you mean \"stats\"? (outputs: stats)",
    );
    check(
        &format!("{GEN}[stages.total]\nkind = \"aggregate\"\n"),
        &[],
        "bad.toml:7:9: stages.total.inputs: missing input \"stats\" (per-scene): every scene's stats",
    );
    check(
        &format!(
            "{GEN}{STATS}[stages.sum]\nkind = \"summarise\"\ninputs = {{ table = \"stats.stats\" }}\n"
        ),
        &[],
        "bad.toml:12:20: stages.sum.inputs.table: input \"table\" of kind \"summarise\" takes a \
         single input, but \"stats.stats\" is per-scene",
    );
    check(
        &format!(
            "{GEN}{STATS}[stages.j]\nkind = \"label_join\"\ninputs = {{ stats = \"stats.stats\", labels = \"dataset.labels\" }}\n"
        ),
        &[],
        "bad.toml:12:44: stages.j.inputs.labels: reads \"dataset.labels\", but the dataset \
         declares no labels; add labels = { glob = \"…\" } or labels = { stage = \"…\" } \
         ([dataset], or the table of the named source they label)",
    );
}

#[test]
fn list_inputs() {
    check(
        &format!(
            "{GEN}{STATS}[stages.total]\nkind = \"aggregate\"\ninputs = {{ stats = [\"stats.stats\"] }}\n"
        ),
        &[],
        "bad.toml:12:20: stages.total.inputs.stats: input \"stats\" of kind \"aggregate\" takes \
         one artefact, not a list",
    );
    check(
        &format!(
            "{GEN}{STATS}[stages.sum]\nkind = \"summarise\"\ninputs = {{ table = [\"stats.stats\"] }}\n"
        ),
        &[],
        "bad.toml:12:20: stages.sum.inputs.table: input \"table\" of kind \"summarise\" takes a \
         single input, but \"stats.stats\" is per-scene",
    );
    check(
        &format!(
            "{GEN}{STATS}[stages.sum]\nkind = \"summarise\"\ninputs = {{ table = [\"stast.x\"] }}\n"
        ),
        &[],
        "bad.toml:12:20: stages.sum.inputs.table: reads \"stast.x\", but no stage is named \
         \"stast\"; did you mean \"stats\"?",
    );
    check(
        &format!("{GEN}[stages.sum]\nkind = \"summarise\"\ninputs = {{ table = 5 }}\n"),
        &[],
        "bad.toml:9:20: stages.sum.inputs.table: invalid type: integer `5`, expected \
         \"<stage>.<slot>\" (or \"dataset.scenes\", \"dataset.labels\"), a list of \"<stage>.<slot>\", \
         { bundle = \"<dir>\" } or { dir = \"<dir>\" }",
    );
    check(
        &format!("{GEN}[stages.sum]\nkind = \"summarise\"\ninputs = {{ table = [] }}\n"),
        &[],
        "bad.toml:9:20: stages.sum.inputs.table: the list names no artefact",
    );
}

#[test]
fn cycles_duplicates_and_syntax() {
    check(
        &format!(
            "{GEN}{STATS}[stages.a]\nkind = \"label_join\"\ninputs = {{ stats = \"stats.stats\", labels = \"b.table\" }}\n\
             [stages.b]\nkind = \"label_join\"\ninputs = {{ stats = \"stats.stats\", labels = \"a.table\" }}\n"
        ),
        &[],
        "bad.toml:10:9: stages.a: stages form a cycle: a -> b -> a",
    );
    check(
        &format!("{GEN}{GEN}"),
        &[],
        "bad.toml:7:9: invalid TOML: duplicate key",
    );
    check(
        "[stages.gen\nkind = 1\n",
        &[],
        "bad.toml:4:12: invalid TOML: unclosed table, expected `]`",
    );
}

#[test]
fn overrides_are_typed_and_checked() {
    check(
        GEN,
        &["-P", "stages.gen.params.count=-1"],
        "bad.toml: stages.gen.params.count: invalid value: integer `-1`, expected u32 (set by -P)",
    );
    check(
        GEN,
        &["-P", "stages.gen.params.cont=1"],
        "bad.toml: stages.gen.params.cont: unknown key \"cont\"; did you mean \"count\"? (allowed \
         keys: count, seed, values_per_scene, corrupt) (set by -P)",
    );
    check(
        GEN,
        &["-P", "stages.gen.kind.x=1"],
        "bad.toml: stages.gen.kind.x: stages.gen.kind is not a table, so it has no key \"x\" (set by -P)",
    );
    // A valid override is applied, typed like the file.
    let ws = Workspace::new();
    ws.write("ok.toml", &format!("{HEAD}{GEN}"));
    let out = ws.testkit(&[
        "config",
        "show",
        "ok.toml",
        "-P",
        "stages.gen.params.count=3",
    ]);
    assert!(
        text(&out.stdout).contains("count = 3"),
        "{}",
        text(&out.stdout)
    );
}

#[test]
fn missing_file() {
    let ws = Workspace::new();
    let out = ws.testkit(&["run", "nope.toml"]);
    assert_eq!(out.status.code(), Some(2));
    assert_eq!(
        text(&out.stderr).trim_end(),
        "error: nope.toml: cannot read the pipeline file: No such file or directory (os error 2) \
         (check the path; pipeline files live in configs/)"
    );
}

/// As [`check`], for a whole file (no [`HEAD`]).
fn check_file(file: &str, expected: &str) {
    let ws = Workspace::new();
    ws.write("bad.toml", file);
    let out = ws.testkit(&["plan", "bad.toml"]);
    assert_eq!(out.status.code(), Some(2), "{file}\n{}", text(&out.stderr));
    let err = text(&out.stderr);
    assert_eq!(err.trim_end(), format!("error: {expected}"), "for:\n{file}");
}

#[test]
fn named_scene_sources_are_checked_key_by_key() {
    let stats = "[stages.stats]\nkind = \"scene_stats\"\ninputs = { scene = \"dataset.scenes\" }\n";
    check_file(
        &format!(
            "version = 1\n[dataset]\nlabels = {{ glob = \"l/*.csv\" }}\n[dataset.scenes.a]\nglob = \
             \"s/*.txt\"\n{stats}"
        ),
        "bad.toml:3:1: dataset.labels: with named scene sources, labels belong to the source they \
         label: move them into its table ([dataset.scenes.<name>] labels = { … }); a source \
         without labels is mapped but not trained on",
    );
    check_file(
        &format!(
            "version = 1\n[dataset.scenes.a]\nglob = \"s/*.txt\"\nlables = {{ glob = \"l/*.csv\" }}\n{stats}"
        ),
        "bad.toml:4:1: dataset.scenes.a.lables: unknown key \"lables\"; did you mean \"labels\"? \
         (allowed keys: glob, files, stage, labels)",
    );
    check_file(
        &format!(
            "version = 1\n[dataset.scenes.a]\nglob = \"s/*.txt\"\nfiles = [\"x.txt\"]\n{stats}"
        ),
        "bad.toml:2:17: dataset.scenes.a: give exactly one of glob = \"…\", files = [\"…\"] or \
         stage = \"<stage>.<slot>\"",
    );
    check_file(
        &format!("version = 1\n[dataset]\nscenes = {{ glbo = \"s/*.txt\" }}\n{stats}"),
        "bad.toml:3:10: dataset.scenes: \"glbo\" is neither a source key (glob, files, stage) nor \
         a named source (a table [dataset.scenes.glbo] with glob, files or stage, and labels if it \
         has any)",
    );
    check_file(
        &format!("version = 1\n[dataset.scenes.my-scans_2]\nstage = \"nope.scenes\"\n{stats}"),
        "bad.toml:3:9: dataset.scenes.my-scans_2.stage: no stage named \"nope\"",
    );
    check_file(
        &format!(
            "version = 1\n[dataset.scenes.a]\nglob = \"s/*.txt\"\nlabels = {{ stage = \"x\" }}\n{stats}"
        ),
        "bad.toml:4:20: dataset.scenes.a.labels.stage: expected \"<stage>.<slot>\", got \"x\"",
    );
}

#[test]
fn bundle_and_dir_inputs_are_single_existing_directories() {
    check(
        &format!(
            "{GEN}[stages.sum]\nkind = \"summarise\"\ninputs = {{ table = {{ bundel = \"m\" }} }}\n"
        ),
        &[],
        "bad.toml:9:22: stages.sum.inputs.table.bundel: unknown key \"bundel\"; did you mean \
         \"bundle\"? (allowed keys: bundle, dir)",
    );
    check(
        &format!(
            "{GEN}[stages.stats]\nkind = \"scene_stats\"\ninputs = {{ scene = {{ bundle = \".\" }} }}\n"
        ),
        &[],
        "bad.toml:9:20: stages.stats.inputs.scene: input \"scene\" of kind \"scene_stats\" takes \
         a per-scene input; a bundle directory is a single artefact",
    );
    let ws = Workspace::new();
    ws.write(
        "bad.toml",
        &format!(
            "{HEAD}{GEN}[stages.sum]\nkind = \"summarise\"\ninputs = {{ table = {{ bundle = \"models/x\" }} }}\n"
        ),
    );
    let out = ws.testkit(&["plan", "bad.toml"]);
    assert_eq!(out.status.code(), Some(2));
    let err = text(&out.stderr);
    assert!(
        err.starts_with(
            "error: bad.toml:9:20: stages.sum.inputs.table: the bundle directory \"models/x\" ("
        ) && err.contains(
            ") does not exist: export one from the training pipeline (a bundle stage with export \
             = { bundle = \"…\" }); the path is relative to the pipeline file's directory"
        ),
        "{err}"
    );
    // `{ dir = "<dir>" }`: the same rules, its own words.
    check(
        &format!(
            "{GEN}[stages.stats]\nkind = \"scene_stats\"\ninputs = {{ scene = {{ dir = \".\" }} }}\n"
        ),
        &[],
        "bad.toml:9:20: stages.stats.inputs.scene: input \"scene\" of kind \"scene_stats\" takes \
         a per-scene input; a directory is a single artefact",
    );
    ws.write(
        "bad.toml",
        &format!(
            "{HEAD}{GEN}[stages.sum]\nkind = \"summarise\"\ninputs = {{ table = {{ dir = \"skeletons\" }} }}\n"
        ),
    );
    let out = ws.testkit(&["plan", "bad.toml"]);
    assert_eq!(out.status.code(), Some(2));
    let err = text(&out.stderr);
    assert!(
        err.starts_with(
            "error: bad.toml:9:20: stages.sum.inputs.table: the directory \"skeletons\" ("
        ) && err.contains(
            ") does not exist: make it, or correct the path; the path is relative to the \
             pipeline file's directory"
        ),
        "{err}"
    );
}
