//! The interface every scan reader offers the stage, and the byte-level helpers they share.

use std::io::{BufRead, Read};

use crate::core::formats::cloud::{Columns, Kind, SceneCloud};

/// Points per chunk a reader hands the stage: what memory holds of the scan at a time.
pub const CHUNK: usize = 1 << 16;

/// A scan read a chunk at a time.
pub trait ScanReader {
    /// The scene-cloud columns beside x, y, z and frame.
    fn columns(&self) -> Columns;
    /// The extra columns, in order.
    fn extra(&self) -> Vec<(String, Kind)>;
    /// The next chunk of at most [`CHUNK`] points, in the file's own coordinates; `None` at
    /// the end.
    ///
    /// # Errors
    /// Where the file is cut short or malformed, said with the record's index.
    fn next_chunk(&mut self) -> Result<Option<SceneCloud>, String>;
    /// The points the header declares.
    fn points(&self) -> u64;
    /// What the header said (format, declared counts, …), for the cloud's metadata.
    fn header(&self) -> serde_json::Value;
}

/// Read exactly `buf.len()` bytes, naming what was being read when the file ends early.
///
/// # Errors
/// When the file ends first or cannot be read.
pub fn read_exact(
    r: &mut impl Read,
    buf: &mut [u8],
    what: impl Fn() -> String,
) -> Result<(), String> {
    r.read_exact(buf).map_err(|e| {
        if e.kind() == std::io::ErrorKind::UnexpectedEof {
            format!("the file ends inside {}: it is cut short", what())
        } else {
            format!("cannot read {}: {e}", what())
        }
    })
}

/// Whitespace-separated tokens of a text body, a line at a time.
pub struct Tokens<R> {
    r: R,
    line: String,
    pos: usize,
    /// 1-based number of the line the last token came from (counting from the body's start).
    pub line_no: u64,
}

impl<R: BufRead> Tokens<R> {
    /// Tokens of `r`.
    pub fn new(r: R) -> Self {
        Self {
            r,
            line: String::new(),
            pos: 0,
            line_no: 0,
        }
    }
    /// The next token, `None` at the end.
    ///
    /// # Errors
    /// When the text cannot be read (or is not UTF-8).
    pub fn next_token(&mut self) -> Result<Option<&str>, String> {
        loop {
            let rest = &self.line[self.pos..];
            let skip = rest.len() - rest.trim_start().len();
            self.pos += skip;
            let rest = &self.line[self.pos..];
            if !rest.is_empty() {
                let len = rest.find(char::is_whitespace).unwrap_or(rest.len());
                let start = self.pos;
                self.pos += len;
                return Ok(Some(&self.line[start..start + len]));
            }
            self.line.clear();
            self.pos = 0;
            self.line_no += 1;
            let n = self
                .r
                .read_line(&mut self.line)
                .map_err(|e| format!("cannot read line {}: {e}", self.line_no))?;
            if n == 0 {
                return Ok(None);
            }
        }
    }
    /// The rest of the current line (and move past it).
    pub fn skip_line(&mut self) {
        self.pos = self.line.len();
    }
}

/// A header line of at most 64 KiB (`None` at the end of the file), without its line ending.
///
/// # Errors
/// When the line is longer, not UTF-8 or cannot be read.
pub fn header_line(r: &mut impl BufRead, what: &str) -> Result<Option<String>, String> {
    let mut buf = Vec::new();
    let n = r
        .by_ref()
        .take(64 * 1024)
        .read_until(b'\n', &mut buf)
        .map_err(|e| format!("cannot read the {what} header: {e}"))?;
    if n == 0 {
        return Ok(None);
    }
    if buf.last() != Some(&b'\n') && n == 64 * 1024 {
        return Err(format!(
            "a line of the {what} header is longer than 64 KiB: this is not a {what} file"
        ));
    }
    while matches!(buf.last(), Some(b'\n' | b'\r')) {
        buf.pop();
    }
    String::from_utf8(buf)
        .map(Some)
        .map_err(|_| format!("the {what} header is not text: this is not a {what} file"))
}
