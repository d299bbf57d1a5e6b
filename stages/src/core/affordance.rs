//! The affordance set: what a skeleton pose can support. An affordance is data — a name and a
//! skeleton (see [`crate::core::skeleton`]) — not a closed list: the first paper's three ship
//! with affmap ([`Affordance::BUILTIN`], their skeletons compiled in), and a pipeline declares
//! more by giving featurise a skeleton file for each (its `skeletons` input) and listing the
//! name in the stages' `affordances` params. Every stage reads affordances by this type, and
//! files (label files, shard folders, model folders) name them by [`Affordance::name`].

use std::collections::BTreeSet;
use std::path::Path;
use std::sync::Mutex;

use serde::{Deserialize, Serialize};

use pipeline::StageError;

/// An affordance, by name: lower-case ASCII letters, digits and `_`, starting with a letter,
/// at most [`Affordance::MAX_NAME_LEN`] bytes. Cheap to copy and compare; ordered by name
/// (which for the three built-ins is the paper's order).
#[derive(Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub struct Affordance(&'static str);

/// The distinct names made at run time (from files and params), kept for the process's life
/// so that [`Affordance`] stays `Copy`: one small string per distinct name.
static NAMES: Mutex<BTreeSet<&'static str>> = Mutex::new(BTreeSet::new());

impl Affordance {
    /// Sitting and relaxing (sofas, armchairs).
    pub const SITTING_RELAXING: Affordance = Affordance("sitting_relaxing");
    /// Sitting and working (a chair at a desk or table).
    pub const SITTING_WORKING: Affordance = Affordance("sitting_working");
    /// Standing and working (a counter or workbench).
    pub const STANDING_WORKING: Affordance = Affordance("standing_working");
    /// The first paper's three, with skeletons shipped in `data/skeletons/`; the default set
    /// of every stage's `affordances` param.
    pub const BUILTIN: [Affordance; 3] = [
        Affordance::SITTING_RELAXING,
        Affordance::SITTING_WORKING,
        Affordance::STANDING_WORKING,
    ];
    /// The longest name accepted.
    pub const MAX_NAME_LEN: usize = 64;

    /// snake_case name.
    pub fn name(self) -> &'static str {
        self.0
    }

    /// Whether it is one of the [`Affordance::BUILTIN`] three.
    pub fn is_builtin(self) -> bool {
        Self::BUILTIN.contains(&self)
    }

    /// The affordance of a name, or why the name cannot be one.
    ///
    /// # Errors
    /// When `s` is not lower-case letters, digits and `_` starting with a letter (at most
    /// [`Affordance::MAX_NAME_LEN`] bytes).
    pub fn parse(s: &str) -> Result<Self, String> {
        let ok = !s.is_empty()
            && s.len() <= Self::MAX_NAME_LEN
            && s.starts_with(|c: char| c.is_ascii_lowercase())
            && s.chars()
                .all(|c| c.is_ascii_lowercase() || c.is_ascii_digit() || c == '_');
        if !ok {
            return Err(format!(
                "{s:?} is not an affordance name (lower-case letters, digits and _, starting \
                 with a letter, at most {} characters)",
                Self::MAX_NAME_LEN
            ));
        }
        if let Some(b) = Self::BUILTIN.into_iter().find(|a| a.0 == s) {
            return Ok(b);
        }
        let mut names = NAMES
            .lock()
            .unwrap_or_else(std::sync::PoisonError::into_inner);
        if let Some(n) = names.get(s) {
            return Ok(Affordance(n));
        }
        let leaked: &'static str = Box::leak(s.to_owned().into_boxed_str());
        names.insert(leaked);
        Ok(Affordance(leaked))
    }

    /// [`Affordance::parse`], `None` for a malformed name.
    pub fn from_name(s: &str) -> Option<Self> {
        Self::parse(s).ok()
    }

    /// The names of `set`, comma-separated, for messages.
    pub fn list(set: &[Affordance]) -> String {
        set.iter().map(|a| a.name()).collect::<Vec<_>>().join(", ")
    }

    /// The affordances that have a folder in `dir` (shards, models, maps are laid out
    /// `<dir>/<affordance>/…`), sorted; other entries are ignored.
    ///
    /// # Errors
    /// When `dir` cannot be listed.
    pub fn folders_in(dir: &Path) -> Result<Vec<Affordance>, StageError> {
        let rd = std::fs::read_dir(dir).map_err(|e| StageError::io("list directory", dir, e))?;
        let mut out = Vec::new();
        for e in rd {
            let e = e.map_err(|e| StageError::io("list directory", dir, e))?;
            if !e.path().is_dir() {
                continue;
            }
            if let Some(a) = e.file_name().to_str().and_then(Affordance::from_name) {
                out.push(a);
            }
        }
        out.sort();
        Ok(out)
    }
}

impl std::fmt::Debug for Affordance {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.0)
    }
}

impl std::fmt::Display for Affordance {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.0)
    }
}

impl Serialize for Affordance {
    fn serialize<S: serde::Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        s.serialize_str(self.0)
    }
}

impl<'de> Deserialize<'de> for Affordance {
    fn deserialize<D: serde::Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        let s = String::deserialize(d)?;
        Affordance::parse(&s).map_err(serde::de::Error::custom)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn names_round_trip_and_order_as_the_paper_lists_them() {
        for a in Affordance::BUILTIN {
            assert_eq!(Affordance::parse(a.name()), Ok(a));
            assert!(a.is_builtin());
        }
        let mut sorted = Affordance::BUILTIN;
        sorted.sort();
        assert_eq!(sorted, Affordance::BUILTIN);
        let lying = Affordance::parse("lying_down").unwrap();
        assert_eq!(lying.name(), "lying_down");
        assert!(!lying.is_builtin());
        assert_eq!(Affordance::parse("lying_down").unwrap(), lying);
        assert_eq!(
            serde_json::to_string(&Affordance::SITTING_WORKING).unwrap(),
            "\"sitting_working\""
        );
        let back: Vec<Affordance> =
            serde_json::from_str("[\"standing_working\", \"lying_down\"]").unwrap();
        assert_eq!(back, vec![Affordance::STANDING_WORKING, lying]);
    }

    #[test]
    fn malformed_names_are_refused_with_the_rule() {
        for bad in ["", "Sitting", "1st", "sit-down", "a b", &"x".repeat(65)] {
            let e = Affordance::parse(bad).unwrap_err();
            assert!(e.contains("is not an affordance name"), "{bad:?}: {e}");
        }
        let e = serde_json::from_str::<Affordance>("\"Lying\"").unwrap_err();
        assert!(
            e.to_string()
                .contains("\"Lying\" is not an affordance name"),
            "{e}"
        );
    }
}
