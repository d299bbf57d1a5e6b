//! "Did you mean …?" hints for near-miss names (stage kinds, stage names, slots, param keys).
//!
//! The distance is the optimal-string-alignment edit distance (Levenshtein plus adjacent
//! transpositions, `strsim::osa_distance`), the measure cargo's `edit_distance.rs` uses for the
//! same purpose.

use std::fmt;

/// A rendered hint: empty, or `"; did you mean \"x\"?"`. Carried in error variants so the
/// message reads naturally whether or not a suggestion exists.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct DidYouMean(pub Option<String>);

impl DidYouMean {
    /// The closest of `candidates` to `name`, if it is close enough to be a plausible typo.
    pub fn new<'a>(name: &str, candidates: impl IntoIterator<Item = &'a str>) -> Self {
        Self(closest(name, candidates).map(str::to_owned))
    }
}

impl fmt::Display for DidYouMean {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match &self.0 {
            Some(s) => write!(f, "; did you mean {s:?}?"),
            None => Ok(()),
        }
    }
}

/// The candidate nearest to `name` within a third of its length (at least 1, at most 3 edits).
/// Ties go to the candidate listed first, so callers pass candidates in a stable order.
pub fn closest<'a>(name: &str, candidates: impl IntoIterator<Item = &'a str>) -> Option<&'a str> {
    let limit = (name.chars().count() / 3).clamp(1, 3);
    let mut best: Option<(usize, &'a str)> = None;
    for c in candidates {
        let d = edit_distance(&name.to_lowercase(), &c.to_lowercase());
        if d <= limit && best.is_none_or(|(bd, _)| d < bd) {
            best = Some((d, c));
        }
    }
    best.map(|(_, c)| c)
}

/// Optimal string alignment distance between `a` and `b`, counted in chars.
pub fn edit_distance(a: &str, b: &str) -> usize {
    strsim::osa_distance(a, b)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn distances() {
        assert_eq!(edit_distance("", ""), 0);
        assert_eq!(edit_distance("abc", ""), 3);
        assert_eq!(edit_distance("voxelise", "voxelize"), 1);
        assert_eq!(edit_distance("ab", "ba"), 1);
        assert_eq!(edit_distance("kitten", "sitting"), 3);
    }

    #[test]
    fn suggestions() {
        let kinds = ["ingest_mcap", "voxelise", "featurise"];
        assert_eq!(closest("voxelize", kinds), Some("voxelise"));
        assert_eq!(closest("featurize", kinds), Some("featurise"));
        assert_eq!(closest("train", kinds), None);
        assert_eq!(
            DidYouMean::new("voxelse", kinds).to_string(),
            "; did you mean \"voxelise\"?"
        );
        assert_eq!(DidYouMean::new("zzz", kinds).to_string(), "");
    }
}
