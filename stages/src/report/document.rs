//! The report as data: a title and sections of blocks (paragraphs, lists, tables, figures),
//! one serde model rendered by two templates into `report.md` and `index.html`
//! (`stages/templates/`). Text is written once, in the small Markdown subset the report uses
//! (`**bold**`, `` `code` ``, `[text](link)`); the HTML template escapes it and turns those
//! three into tags ([`inline_html`]), and anything it prints without that filter is escaped by
//! the template engine (the `.html` template autoescapes). Rendering is deterministic: the same
//! document gives the same bytes.

use serde::Serialize;

use pipeline::StageError;

use crate::core::svg::esc;

/// The Markdown template.
const MD_TEMPLATE: &str = include_str!("../../templates/report.md.j2");
/// The HTML template.
const HTML_TEMPLATE: &str = include_str!("../../templates/index.html.j2");

/// The whole report.
#[derive(Debug, Serialize)]
pub struct Document {
    /// Its title (the page's and the first heading).
    pub title: String,
    /// Its sections in order.
    pub sections: Vec<Section>,
}

/// One `##` section.
#[derive(Debug, Serialize)]
pub struct Section {
    /// Its heading.
    pub heading: String,
    /// Its blocks in order.
    pub blocks: Vec<Block>,
}

/// One block of a section.
#[derive(Debug, Serialize)]
#[serde(tag = "kind", rename_all = "snake_case")]
pub enum Block {
    /// A paragraph.
    Text {
        /// Its text (inline Markdown).
        text: String,
    },
    /// A bulleted list.
    List {
        /// Its items (inline Markdown).
        items: Vec<String>,
    },
    /// A table.
    Table {
        /// Column headings (plain text).
        header: Vec<String>,
        /// Per column: right-aligned (numbers).
        right: Vec<bool>,
        /// Rows of cells (inline Markdown), each as long as the header.
        rows: Vec<Vec<String>>,
    },
    /// A figure: `figures/<file>` beside `report.md`, inline in `index.html`.
    Figure {
        /// Its file name under `figures/`.
        file: String,
        /// Its alternative text in Markdown.
        alt: String,
        /// A caption under it (inline Markdown), if any.
        caption: Option<String>,
        /// The SVG.
        svg: String,
    },
}

impl Section {
    /// An empty section under `heading`.
    pub fn new(heading: impl Into<String>) -> Self {
        Self {
            heading: heading.into(),
            blocks: Vec::new(),
        }
    }
    /// Appends a paragraph.
    pub fn text(&mut self, text: impl Into<String>) {
        self.blocks.push(Block::Text { text: text.into() });
    }
    /// Appends a table whose columns are all left-aligned.
    pub fn table(&mut self, header: &[&str], rows: Vec<Vec<String>>) {
        self.table_aligned(header, &vec![false; header.len()], rows);
    }
    /// Appends a table; `right[i]` right-aligns column `i`.
    pub fn table_aligned(&mut self, header: &[&str], right: &[bool], rows: Vec<Vec<String>>) {
        debug_assert!(right.len() == header.len() && rows.iter().all(|r| r.len() == header.len()));
        self.blocks.push(Block::Table {
            header: header.iter().map(|h| (*h).to_owned()).collect(),
            right: right.to_vec(),
            rows,
        });
    }
    /// Appends a figure.
    pub fn figure(&mut self, file: String, alt: impl Into<String>, svg: String) {
        self.blocks.push(Block::Figure {
            file,
            alt: alt.into(),
            caption: None,
            svg,
        });
    }
}

impl Document {
    /// Every figure (file name, SVG) in the order the report shows them.
    pub fn figures(&self) -> impl Iterator<Item = (&str, &str)> {
        self.sections
            .iter()
            .flat_map(|s| &s.blocks)
            .filter_map(|b| match b {
                Block::Figure { file, svg, .. } => Some((file.as_str(), svg.as_str())),
                _ => None,
            })
    }

    /// `(report.md, index.html)`.
    ///
    /// # Errors
    /// A template error (a bug in the shipped templates, reported with its line).
    pub fn render(&self) -> Result<(String, String), StageError> {
        let mut env = minijinja::Environment::new();
        env.set_trim_blocks(true);
        env.set_lstrip_blocks(true);
        env.set_keep_trailing_newline(true);
        env.set_undefined_behavior(minijinja::UndefinedBehavior::Strict);
        env.add_filter("inline", |s: String| {
            minijinja::Value::from_safe_string(inline_html(&s))
        });
        let failed = |e: minijinja::Error| StageError::Failed(format!("report template: {e:#}"));
        env.add_template("report.md", MD_TEMPLATE).map_err(failed)?;
        env.add_template("index.html", HTML_TEMPLATE)
            .map_err(failed)?;
        let render = |name: &str| {
            env.get_template(name)
                .and_then(|t| t.render(self))
                .map_err(failed)
        };
        Ok((render("report.md")?, render("index.html")?))
    }
}

/// Inline Markdown (`**bold**`, `` `code` ``, `[text](link)`) as HTML, everything else
/// escaped. An unpaired `**` or `` ` `` stays as it is.
pub fn inline_html(s: &str) -> String {
    let e = esc(s);
    let mut out = String::with_capacity(e.len());
    let mut rest = e.as_str();
    while let Some(i) = rest.find(['*', '`', '[']) {
        out.push_str(&rest[..i]);
        let tail = &rest[i..];
        if let Some(body) = tail.strip_prefix("**")
            && let Some(j) = body.find("**")
        {
            out.push_str("<b>");
            out.push_str(&inline_html_escaped(&body[..j]));
            out.push_str("</b>");
            rest = &body[j + 2..];
        } else if let Some(body) = tail.strip_prefix('`')
            && let Some(j) = body.find('`')
        {
            out.push_str("<code>");
            out.push_str(&body[..j]);
            out.push_str("</code>");
            rest = &body[j + 1..];
        } else if let Some((text, link, after)) = link_at(tail) {
            out.push_str("<a href=\"");
            out.push_str(link);
            out.push_str("\">");
            out.push_str(text);
            out.push_str("</a>");
            rest = after;
        } else {
            let n = tail.chars().next().map_or(1, char::len_utf8);
            out.push_str(&tail[..n]);
            rest = &tail[n..];
        }
    }
    out.push_str(rest);
    out
}

/// [`inline_html`] of text that is already escaped (the inside of a bold run).
fn inline_html_escaped(s: &str) -> String {
    // Only `code` can nest in bold in the report's text; escaping twice would double `&amp;`.
    let mut out = String::new();
    let mut rest = s;
    while let Some(i) = rest.find('`') {
        let tail = &rest[i + 1..];
        let Some(j) = tail.find('`') else { break };
        out.push_str(&rest[..i]);
        out.push_str("<code>");
        out.push_str(&tail[..j]);
        out.push_str("</code>");
        rest = &tail[j + 1..];
    }
    out.push_str(rest);
    out
}

/// `[text](link)` at the start of `s`: (text, link, what follows). The link has no spaces.
fn link_at(s: &str) -> Option<(&str, &str, &str)> {
    let body = s.strip_prefix('[')?;
    let close = body.find(']')?;
    let (text, after) = (&body[..close], &body[close + 1..]);
    let after = after.strip_prefix('(')?;
    let end = after.find(')')?;
    let link = &after[..end];
    if text.is_empty() || link.is_empty() || link.contains(char::is_whitespace) {
        return None;
    }
    Some((text, link, &after[end + 1..]))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn inline_markdown_becomes_tags_and_the_rest_is_escaped() {
        assert_eq!(
            inline_html("**Data**: a <b> & `x.md` [t.md](t.md) [95 % CI] 2 * 3"),
            "<b>Data</b>: a &lt;b&gt; &amp; <code>x.md</code> <a href=\"t.md\">t.md</a> \
             [95 % CI] 2 * 3"
        );
        assert_eq!(inline_html("**0.50 ± 0.10**"), "<b>0.50 ± 0.10</b>");
        assert_eq!(inline_html("**`a` b**"), "<b><code>a</code> b</b>");
        assert_eq!(inline_html("a ** b"), "a ** b");
        assert_eq!(inline_html("[a](b c)"), "[a](b c)");
    }

    #[test]
    fn one_document_renders_as_markdown_and_as_escaped_html() {
        let mut s = Section::new("Tables & figures");
        s.text("Some **bold** <text>.");
        s.table_aligned(
            &["name", "n"],
            &[false, true],
            vec![vec!["a|b".into(), "**1**".into()]],
        );
        s.figure("f.svg".into(), "alt", "<svg></svg>".into());
        s.blocks.push(Block::List {
            items: vec!["one".into(), "`two`".into()],
        });
        let d = Document {
            title: "T <1>".into(),
            sections: vec![s],
        };
        let (md, html) = d.render().unwrap();
        assert_eq!(
            md,
            "# T <1>\n\n## Tables & figures\n\nSome **bold** <text>.\n\n| name | n |\n|---|---:|\n\
             | a\\|b | **1** |\n\n![alt](figures/f.svg)\n\n- one\n- `two`\n"
        );
        assert!(html.starts_with("<!DOCTYPE html>"), "{html}");
        for part in [
            "<title>T &lt;1&gt;</title>",
            "<h2>Tables &amp; figures</h2>",
            "<p>Some <b>bold</b> &lt;text&gt;.</p>",
            "<th>name</th><th class=\"num\">n</th>",
            "<td>a|b</td><td class=\"num\"><b>1</b></td>",
            "<figure><svg></svg></figure>",
            "<li><code>two</code></li>",
        ] {
            assert!(html.contains(part), "{part} not in {html}");
        }
        assert_eq!(d.figures().collect::<Vec<_>>(), [("f.svg", "<svg></svg>")]);
        assert_eq!(
            d.render().unwrap(),
            (md, html),
            "rendering is deterministic"
        );
    }
}
