//! The affordance set: what a skeleton pose can support. Every stage reads affordances by
//! this type, and files name them by [`Affordance::name`].

use serde::{Deserialize, Serialize};

/// The three affordances.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Affordance {
    /// Sitting and relaxing.
    SittingRelaxing,
    /// Sitting and working.
    SittingWorking,
    /// Standing and working.
    StandingWorking,
}

impl Affordance {
    /// All, in order.
    pub const ALL: [Affordance; 3] = [
        Affordance::SittingRelaxing,
        Affordance::SittingWorking,
        Affordance::StandingWorking,
    ];
    /// snake_case name.
    pub fn name(self) -> &'static str {
        match self {
            Affordance::SittingRelaxing => "sitting_relaxing",
            Affordance::SittingWorking => "sitting_working",
            Affordance::StandingWorking => "standing_working",
        }
    }
    /// Parse a snake_case name.
    pub fn from_name(s: &str) -> Option<Self> {
        Self::ALL.into_iter().find(|a| a.name() == s)
    }
}
