//! `affmap show`: print an artefact — a stage's output as the pipeline file resolves it now
//! (`affmap show PIPELINE STAGE[.OUTPUT] [--scene S]`), or a file or folder given by path
//! (`affmap show PATH`). A folder lists its files; a Parquet table prints its schema, row
//! count, row groups, the keys of its metadata and its first rows (`--rows`, `--columns`, as
//! an aligned text table or `--csv`); JSON and text files print as they are.
//!
//! Parquet is read through its footer and only the picked columns of the row groups holding
//! the rows printed (the reader stops at `--rows`), so a look at a paper-scale shard does not
//! decode the shard.

use std::path::{Path, PathBuf};

use arrow::array::{Array, RecordBatch};
use arrow::util::display::{ArrayFormatter, FormatOptions};
use parquet::arrow::ProjectionMask;
use parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder;

/// What to print of a table.
#[derive(Debug, Clone)]
pub struct ShowOptions {
    /// Rows printed (from the first).
    pub rows: usize,
    /// Only these columns (all when empty).
    pub columns: Vec<String>,
    /// Rows as CSV (header line, then rows) instead of the aligned table, and nothing else.
    pub csv: bool,
    /// A cell wider than this is cut with `…` (text table only).
    pub max_width: usize,
    /// At most this many bytes of a file that is not a table are printed (0: all of it); the
    /// file is streamed, never read whole.
    pub max_bytes: u64,
}

impl Default for ShowOptions {
    fn default() -> Self {
        Self {
            rows: 10,
            columns: Vec::new(),
            csv: false,
            max_width: 40,
            max_bytes: 1 << 20,
        }
    }
}

/// The `show` subcommand.
pub fn extension() -> pipeline::cli::Extension {
    use clap::{Arg, ArgAction, value_parser};
    let command = clap::Command::new("show")
        .about("Print an artefact: a stage's output (affmap show PIPELINE STAGE[.OUTPUT] [--scene S]) or a file or folder (affmap show PATH); Parquet tables show schema, metadata keys and their first rows")
        .arg(Arg::new("target").required(true).value_parser(value_parser!(PathBuf)).help("a pipeline file (with STAGE[.OUTPUT]), or a Parquet/JSON file or folder to show"))
        .arg(Arg::new("artefact").help("STAGE or STAGE.OUTPUT of the pipeline (e.g. features, split.split)"))
        .arg(Arg::new("scene").long("scene").help("the scene, for a per-scene stage (default: the first)"))
        .arg(Arg::new("file").long("file").value_name("PATH").help("the file within the artefact to show (default: its only or first table)"))
        .arg(Arg::new("rows").long("rows").short('n').value_parser(value_parser!(usize)).default_value("10").help("rows to print"))
        .arg(Arg::new("columns").long("columns").short('c').value_delimiter(',').help("only these columns (comma-separated)"))
        .arg(Arg::new("max-bytes").long("max-bytes").value_name("N").value_parser(value_parser!(u64)).default_value("1048576").help("print at most N bytes of a file that is not a table (0: all of it)"))
        .arg(Arg::new("csv").long("csv").action(ArgAction::SetTrue).help("the rows as CSV, nothing else"))
        .arg(Arg::new("set").short('P').value_name("PATH=VALUE").action(ArgAction::Append).help("override a value of the pipeline file, as for `affmap run`"))
        .arg(Arg::new("store").long("store").value_name("DIR|URL").help("the artefact store instead of the file's [store]"));
    pipeline::cli::Extension {
        command,
        handler: run,
    }
}

fn run(m: &clap::ArgMatches) -> std::process::ExitCode {
    let opts = ShowOptions {
        rows: m.get_one::<usize>("rows").copied().unwrap_or(10),
        columns: m
            .get_many::<String>("columns")
            .map(|v| v.cloned().collect())
            .unwrap_or_default(),
        csv: m.get_flag("csv"),
        max_bytes: m.get_one::<u64>("max-bytes").copied().unwrap_or(1 << 20),
        ..ShowOptions::default()
    };
    let result = (|| -> Result<(), Failure> {
        let target = m
            .get_one::<PathBuf>("target")
            .ok_or_else(|| Failure::Usage("a target is required".into()))?;
        let path = match m.get_one::<String>("artefact") {
            Some(a) => resolve(m, target, a)?,
            None => {
                if !target.exists() {
                    return Err(Failure::Usage(format!(
                        "{}: no such file",
                        target.display()
                    )));
                }
                target.clone()
            }
        };
        let path = match m.get_one::<String>("file") {
            Some(f) if path.is_dir() => path.join(f),
            Some(_) => {
                return Err(Failure::Usage(format!(
                    "--file needs a folder to look in; {} is a file",
                    path.display()
                )));
            }
            None => path,
        };
        let stdout = std::io::stdout();
        let mut out = stdout.lock();
        show(&path, &opts, &mut out).map_err(Failure::Other)
    })();
    match result {
        Ok(()) => std::process::ExitCode::SUCCESS,
        // `affmap show … | head`: the reader has what it wanted.
        Err(Failure::Other(e)) if e == BROKEN_PIPE => std::process::ExitCode::SUCCESS,
        Err(Failure::Usage(e)) => {
            eprintln!("error: affmap show: {e}");
            std::process::ExitCode::from(pipeline::cli::EXIT_USAGE)
        }
        Err(Failure::Other(e)) => {
            eprintln!("error: affmap show: {e}");
            std::process::ExitCode::from(pipeline::cli::EXIT_FAILED)
        }
    }
}

/// What [`show`] returns when its output was closed early.
const BROKEN_PIPE: &str = "output closed";

/// A failed write to the output, as [`show`] reports it.
fn write_failure(e: std::io::Error) -> String {
    if e.kind() == std::io::ErrorKind::BrokenPipe {
        BROKEN_PIPE.to_owned()
    } else {
        format!("cannot write output: {e}")
    }
}

/// Why `show` stopped: bad arguments (exit 2) or a file it could not read (exit 1).
enum Failure {
    Usage(String),
    Other(String),
}

/// The `-P PATH=VALUE` overrides of a command that reads a pipeline file (`show`, `label`).
pub(crate) fn overrides(m: &clap::ArgMatches) -> Result<Vec<pipeline::config::Override>, String> {
    m.get_many::<String>("set")
        .into_iter()
        .flatten()
        .map(|s| s.parse::<pipeline::config::Override>())
        .collect::<Result<Vec<_>, _>>()
        .map_err(|e| format!("-P: {e}"))
}

/// The directory of `STAGE[.OUTPUT]` of pipeline `file`.
fn resolve(m: &clap::ArgMatches, file: &Path, artefact: &str) -> Result<PathBuf, Failure> {
    let overrides = overrides(m).map_err(Failure::Usage)?;
    let (stage, output) = match artefact.split_once('.') {
        Some((s, o)) => (s, Some(o)),
        None => (artefact, None),
    };
    let scene = m.get_one::<String>("scene").map(String::as_str);
    let dirs = pipeline::cli::artefact_dirs(
        &crate::registry(),
        file,
        &overrides,
        m.get_one::<String>("store").map(String::as_str),
        stage,
        output,
        scene,
    )
    .map_err(Failure::Usage)?;
    let first = dirs
        .into_iter()
        .next()
        .ok_or_else(|| Failure::Usage(format!("stage {stage:?} has no jobs (no scenes yet)")))?;
    if let Some(sc) = &first.scene
        && scene.is_none()
    {
        eprintln!("scene {sc} (the first; --scene picks another)");
    }
    Ok(first.dir)
}

/// Print `path` (a folder, a Parquet table, or a text file) to `out`.
///
/// # Errors
/// A file that cannot be read, a table that is not Parquet, a column not in the table.
pub fn show(path: &Path, opts: &ShowOptions, out: &mut dyn std::io::Write) -> Result<(), String> {
    let w = write_failure;
    if path.is_dir() {
        let files = list_files(path)?;
        if !opts.csv {
            writeln!(out, "{}", path.display()).map_err(w)?;
            for (rel, bytes) in &files {
                writeln!(out, "  {rel}  ({})", pipeline::stage::human_bytes(*bytes)).map_err(w)?;
            }
        }
        // The table shown: the only one, or the first in file order.
        let Some((rel, _)) = files.iter().find(|(r, _)| r.ends_with(".parquet")) else {
            return Ok(());
        };
        if !opts.csv {
            writeln!(out).map_err(w)?;
        }
        return show_parquet(&path.join(rel), opts, out);
    }
    // A FIFO would block until something writes to it, a device may never end.
    if let Ok(m) = std::fs::metadata(path)
        && !m.is_file()
    {
        return Err(format!(
            "{}: not a regular file or folder (a pipe, socket or device); show prints files \
             and artefact folders",
            path.display()
        ));
    }
    if path.extension().is_some_and(|e| e == "parquet") {
        return show_parquet(path, opts, out);
    }
    show_text(path, opts.max_bytes, out)
}

/// Stream a file that is not a table: text as it is, up to `max_bytes` (0: all), then a line
/// saying how much was left out; binary data (a NUL or bytes that are not UTF-8 in its first
/// 64 KiB) as one line giving its size.
fn show_text(path: &Path, max_bytes: u64, out: &mut dyn std::io::Write) -> Result<(), String> {
    use std::io::Read;
    let w = write_failure;
    let cannot = |e: std::io::Error| format!("cannot read {}: {e}", path.display());
    let mut f = std::fs::File::open(path).map_err(cannot)?;
    let size = f.metadata().map_err(cannot)?.len();
    let mut buf = vec![0_u8; 64 << 10];
    let mut first = true;
    let mut printed = 0_u64;
    loop {
        let n = match f.read(&mut buf) {
            Ok(0) => break,
            Ok(n) => n,
            Err(e) if e.kind() == std::io::ErrorKind::Interrupted => continue,
            Err(e) => return Err(cannot(e)),
        };
        let chunk = &buf[..n];
        if first {
            first = false;
            if looks_binary(chunk) {
                return writeln!(
                    out,
                    "{}: {} of binary data (not a table affmap prints)",
                    path.display(),
                    pipeline::stage::human_bytes(size)
                )
                .map_err(w);
            }
        }
        let room = if max_bytes == 0 {
            n
        } else {
            usize::try_from(max_bytes.saturating_sub(printed)).map_or(n, |r| r.min(n))
        };
        out.write_all(&chunk[..room]).map_err(w)?;
        printed += room as u64;
        if room < n {
            break;
        }
    }
    if max_bytes != 0 && printed < size {
        writeln!(
            out,
            "\n… {} of {} not shown (--max-bytes {} printed the first; --max-bytes 0 prints all)",
            pipeline::stage::human_bytes(size - printed),
            pipeline::stage::human_bytes(size),
            max_bytes
        )
        .map_err(w)?;
    }
    Ok(())
}

/// Whether the first bytes of a file are binary: a NUL, or not UTF-8 (a character cut at the
/// end of the chunk does not count).
fn looks_binary(chunk: &[u8]) -> bool {
    if chunk.contains(&0) {
        return true;
    }
    match std::str::from_utf8(chunk) {
        Ok(_) => false,
        Err(e) => e.error_len().is_some(),
    }
}

/// Every file under `dir` (relative path, bytes), sorted.
fn list_files(dir: &Path) -> Result<Vec<(String, u64)>, String> {
    let mut out = Vec::new();
    let mut todo = vec![dir.to_path_buf()];
    while let Some(d) = todo.pop() {
        let entries =
            std::fs::read_dir(&d).map_err(|e| format!("cannot list {}: {e}", d.display()))?;
        for e in entries {
            let e = e.map_err(|e| format!("cannot list {}: {e}", d.display()))?;
            let p = e.path();
            if p.is_dir() {
                todo.push(p);
            } else {
                let rel = p.strip_prefix(dir).unwrap_or(&p).display().to_string();
                out.push((rel, e.metadata().map_or(0, |m| m.len())));
            }
        }
    }
    out.sort();
    Ok(out)
}

/// A Parquet table: its shape and metadata keys, then its first rows.
fn show_parquet(
    path: &Path,
    opts: &ShowOptions,
    out: &mut dyn std::io::Write,
) -> Result<(), String> {
    let w = write_failure;
    let bad = |e: &dyn std::fmt::Display| {
        format!("{}: not a readable Parquet table: {e}", path.display())
    };
    let file =
        std::fs::File::open(path).map_err(|e| format!("cannot open {}: {e}", path.display()))?;
    let builder = ParquetRecordBatchReaderBuilder::try_new(file).map_err(|e| bad(&e))?;
    let schema = builder.schema().clone();
    let meta = builder.metadata().clone();
    let picked: Vec<usize> = if opts.columns.is_empty() {
        (0..schema.fields().len()).collect()
    } else {
        opts.columns
            .iter()
            .map(|c| {
                schema.index_of(c).map_err(|_| {
                    let names: Vec<&str> =
                        schema.fields().iter().map(|f| f.name().as_str()).collect();
                    format!(
                        "{}: no column {c:?} (columns: {})",
                        path.display(),
                        names.join(", ")
                    )
                })
            })
            .collect::<Result<_, _>>()?
    };
    if !opts.csv {
        let fm = meta.file_metadata();
        writeln!(
            out,
            "{}: {} rows, {} columns, {} row groups",
            path.display(),
            fm.num_rows(),
            schema.fields().len(),
            meta.num_row_groups()
        )
        .map_err(w)?;
        for f in schema.fields() {
            writeln!(
                out,
                "  {}: {}{}",
                f.name(),
                f.data_type(),
                if f.is_nullable() { " (nullable)" } else { "" }
            )
            .map_err(w)?;
        }
        if let Some(kv) = fm.key_value_metadata() {
            let keys: Vec<String> = kv
                .iter()
                .filter(|k| k.key != "ARROW:schema")
                .map(|k| {
                    let n = k.value.as_ref().map_or(0, String::len);
                    format!("{} ({n} bytes)", k.key)
                })
                .collect();
            if !keys.is_empty() {
                writeln!(out, "  metadata: {}", keys.join(", ")).map_err(w)?;
            }
        }
        writeln!(out).map_err(w)?;
    }
    let mask = ProjectionMask::roots(builder.parquet_schema(), picked.iter().copied());
    let reader = builder
        .with_projection(mask)
        .with_limit(opts.rows)
        .with_batch_size(opts.rows.clamp(1, 8192))
        .build()
        .map_err(|e| bad(&e))?;
    let mut batches: Vec<RecordBatch> = Vec::new();
    let mut got = 0;
    for b in reader {
        let b = b.map_err(|e| bad(&e))?;
        got += b.num_rows();
        batches.push(b);
        if got >= opts.rows {
            break;
        }
    }
    // The projected batches hold the picked columns in file order: reorder as asked.
    let names: Vec<String> = picked
        .iter()
        .map(|&i| schema.field(i).name().clone())
        .collect();
    let mut rows: Vec<Vec<String>> = Vec::new();
    let fo = FormatOptions::default().with_null("null");
    for b in &batches {
        let cols: Vec<ArrayFormatter<'_>> = names
            .iter()
            .map(|n| {
                let c = b.column_by_name(n).map(|c| c.as_ref() as &dyn Array);
                c.ok_or_else(|| bad(&format!("column {n} missing from a batch")))
                    .and_then(|c| ArrayFormatter::try_new(c, &fo).map_err(|e| bad(&e)))
            })
            .collect::<Result<_, _>>()?;
        for i in 0..b.num_rows() {
            if rows.len() == opts.rows {
                break;
            }
            rows.push(cols.iter().map(|f| f.value(i).to_string()).collect());
        }
    }
    if opts.csv {
        writeln!(
            out,
            "{}",
            names
                .iter()
                .map(|n| csv_cell(n))
                .collect::<Vec<_>>()
                .join(",")
        )
        .map_err(w)?;
        for r in &rows {
            writeln!(
                out,
                "{}",
                r.iter().map(|c| csv_cell(c)).collect::<Vec<_>>().join(",")
            )
            .map_err(w)?;
        }
        return Ok(());
    }
    let cut = |s: &str| -> String {
        if s.chars().count() <= opts.max_width {
            s.to_owned()
        } else {
            let mut t: String = s.chars().take(opts.max_width.saturating_sub(1)).collect();
            t.push('…');
            t
        }
    };
    let cells: Vec<Vec<String>> = rows
        .iter()
        .map(|r| r.iter().map(|c| cut(c)).collect())
        .collect();
    let widths: Vec<usize> = (0..names.len())
        .map(|j| {
            cells
                .iter()
                .map(|r| r[j].chars().count())
                .chain(std::iter::once(names[j].chars().count()))
                .max()
                .unwrap_or(0)
        })
        .collect();
    let line = |r: &[String]| -> String {
        r.iter()
            .zip(&widths)
            .map(|(c, w)| format!("{c:<w$}"))
            .collect::<Vec<_>>()
            .join("  ")
            .trim_end()
            .to_owned()
    };
    writeln!(out, "{}", line(&names)).map_err(w)?;
    for r in &cells {
        writeln!(out, "{}", line(r)).map_err(w)?;
    }
    let total = meta.file_metadata().num_rows();
    if (rows.len() as i64) < total {
        writeln!(out, "… {} of {total} rows shown (--rows)", rows.len()).map_err(w)?;
    }
    Ok(())
}

/// A CSV field, quoted where it holds a comma, a quote or a line break.
fn csv_cell(s: &str) -> String {
    if s.contains([',', '"', '\n', '\r']) {
        format!("\"{}\"", s.replace('"', "\"\""))
    } else {
        s.to_owned()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use arrow::array::{Float32Array, ListArray, StringArray, UInt32Array};
    use arrow::datatypes::{DataType, Field, Int32Type, Schema};
    use std::sync::Arc;

    fn table(dir: &Path) -> PathBuf {
        let schema = Arc::new(Schema::new(vec![
            Field::new("scene", DataType::Utf8, false),
            Field::new("ix", DataType::UInt32, false),
            Field::new("score", DataType::Float32, true),
            Field::new(
                "list",
                DataType::List(Arc::new(Field::new("item", DataType::Int32, true))),
                true,
            ),
        ]));
        let n = 25u32;
        let batch = RecordBatch::try_new(
            schema.clone(),
            vec![
                Arc::new(StringArray::from_iter_values((0..n).map(|i| {
                    if i == 0 {
                        "a,\"b\"".to_owned()
                    } else {
                        format!("room_{i:03}")
                    }
                }))),
                Arc::new(UInt32Array::from_iter_values(0..n)),
                Arc::new(Float32Array::from_iter(
                    (0..n).map(|i| (i != 1).then_some(i as f32 * 0.5)),
                )),
                Arc::new(ListArray::from_iter_primitive::<Int32Type, _, _>(
                    (0..n).map(|i| Some(vec![Some(i as i32), Some(-1)])),
                )),
            ],
        )
        .unwrap();
        let p = dir.join("t.parquet");
        let f = std::fs::File::create(&p).unwrap();
        let props = parquet::file::properties::WriterProperties::builder()
            .set_max_row_group_row_count(Some(10))
            .set_key_value_metadata(Some(vec![parquet::file::metadata::KeyValue::new(
                "affmap.features".into(),
                "{\"x\": 1}".to_owned(),
            )]))
            .build();
        let mut wr = parquet::arrow::ArrowWriter::try_new(f, schema, Some(props)).unwrap();
        wr.write(&batch).unwrap();
        wr.close().unwrap();
        p
    }

    fn shown(path: &Path, opts: &ShowOptions) -> Result<String, String> {
        let mut out = Vec::new();
        show(path, opts, &mut out)?;
        Ok(String::from_utf8(out).unwrap())
    }

    #[test]
    fn a_table_shows_its_shape_metadata_keys_and_first_rows() {
        let dir = tempfile::tempdir().unwrap();
        let p = table(dir.path());
        let o = shown(
            &p,
            &ShowOptions {
                rows: 3,
                ..ShowOptions::default()
            },
        )
        .unwrap();
        let lines: Vec<&str> = o.lines().collect();
        assert!(
            lines[0].ends_with("t.parquet: 25 rows, 4 columns, 3 row groups"),
            "{o}"
        );
        assert_eq!(lines[1], "  scene: Utf8");
        assert_eq!(lines[3], "  score: Float32 (nullable)");
        assert_eq!(lines[5], "  metadata: affmap.features (8 bytes)");
        assert_eq!(lines[7], "scene     ix  score  list");
        assert_eq!(lines[8], "a,\"b\"     0   0.0    [0, -1]");
        assert_eq!(lines[9], "room_001  1   null   [1, -1]");
        assert_eq!(lines[11], "… 3 of 25 rows shown (--rows)");
        assert_eq!(lines.len(), 12);
    }

    #[test]
    fn columns_pick_and_order_and_csv_quotes() {
        let dir = tempfile::tempdir().unwrap();
        let p = table(dir.path());
        let opts = ShowOptions {
            rows: 2,
            columns: vec!["ix".into(), "scene".into()],
            csv: true,
            ..ShowOptions::default()
        };
        assert_eq!(
            shown(&p, &opts).unwrap(),
            "ix,scene\n0,\"a,\"\"b\"\"\"\n1,room_001\n"
        );
        // Rows past the first row group are read too.
        let opts = ShowOptions {
            rows: 30,
            columns: vec!["ix".into()],
            csv: true,
            ..opts
        };
        assert_eq!(shown(&p, &opts).unwrap().lines().count(), 26);
        let e = shown(
            &p,
            &ShowOptions {
                columns: vec!["nope".into()],
                ..ShowOptions::default()
            },
        )
        .unwrap_err();
        assert!(
            e.contains("no column \"nope\" (columns: scene, ix, score, list)"),
            "{e}"
        );
    }

    #[test]
    fn a_folder_lists_its_files_and_shows_its_table() {
        let dir = tempfile::tempdir().unwrap();
        table(dir.path());
        std::fs::create_dir(dir.path().join("sub")).unwrap();
        std::fs::write(dir.path().join("sub/info.json"), "{\"a\": 1}\n").unwrap();
        let o = shown(
            dir.path(),
            &ShowOptions {
                rows: 1,
                ..ShowOptions::default()
            },
        )
        .unwrap();
        assert!(
            o.contains("\n  sub/info.json  (9 B)\n") && o.contains("\n  t.parquet  ("),
            "{o}"
        );
        assert!(o.contains("t.parquet: 25 rows"), "{o}");
        assert_eq!(
            shown(&dir.path().join("sub/info.json"), &ShowOptions::default()).unwrap(),
            "{\"a\": 1}\n"
        );
        let bad = dir.path().join("bad.parquet");
        std::fs::write(&bad, "not parquet").unwrap();
        let e = shown(&bad, &ShowOptions::default()).unwrap_err();
        assert!(
            e.contains("bad.parquet: not a readable Parquet table"),
            "{e}"
        );
    }

    #[test]
    fn a_large_text_file_prints_its_first_bytes_and_says_how_much_is_left() {
        let dir = tempfile::tempdir().unwrap();
        let big = dir.path().join("big.log");
        let line = "0123456789abcdef0123456789abcdef0123456789abcdef0123456789abcde\n";
        std::fs::write(&big, line.repeat(3 << 14)).unwrap(); // 3 MiB
        let opts = ShowOptions {
            max_bytes: 100_000,
            ..ShowOptions::default()
        };
        let o = shown(&big, &opts).unwrap();
        assert!(o.len() < 100_300, "{}", o.len());
        assert!(o.starts_with(line), "{}", &o[..80]);
        assert!(
            o.contains(" of 3 MiB not shown (--max-bytes 100000 printed"),
            "{}",
            &o[o.len() - 200..]
        );
        let all = shown(
            &big,
            &ShowOptions {
                max_bytes: 0,
                ..ShowOptions::default()
            },
        )
        .unwrap();
        assert_eq!(all.len(), 3 << 20);
        let bin = dir.path().join("blob.bin");
        let mut bytes = vec![0xff_u8; 200_000];
        bytes[5] = 0;
        std::fs::write(&bin, bytes).unwrap();
        assert_eq!(
            shown(&bin, &ShowOptions::default()).unwrap(),
            format!(
                "{}: 195 KiB of binary data (not a table affmap prints)\n",
                bin.display()
            )
        );
        // A FIFO nobody writes to is refused, not waited on.
        let fifo = dir.path().join("fifo");
        assert!(
            std::process::Command::new("mkfifo")
                .arg(&fifo)
                .status()
                .unwrap()
                .success()
        );
        let err = shown(&fifo, &ShowOptions::default()).unwrap_err();
        assert!(err.contains("not a regular file or folder"), "{err}");
    }
}
