//! Featurise (first paper, section III): the per-pose distance, collision and normal features
//! ([`features`]), skeleton prototypes from CAD-60 recordings and the `affmap skeletons`
//! command ([`prototypes`]), and the `featurise` stage kind that sweeps a room's pose grid into
//! Parquet shards ([`stage`]). The skeleton models themselves are shared data:
//! [`crate::core::skeleton`].

pub mod features;
pub mod prototypes;
pub mod stage;
