//! Featurise (first paper, section III): the skeleton models ([`skeleton`]), the per-pose
//! distance, collision and normal features ([`features`]), and the `featurise` stage kind that
//! sweeps a room's pose grid into Parquet shards ([`stage`]).

pub mod features;
pub mod prototypes;
pub mod skeleton;
pub mod stage;
