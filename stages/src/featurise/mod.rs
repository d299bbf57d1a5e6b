//! Featurise building blocks (issue #5, in progress): the skeleton models and the per-pose
//! distance, collision and normal features of the first paper (section III), computed from a
//! voxel grid. The `featurise` stage kind that sweeps the full pose grid into Parquet shards
//! builds on these; it is not registered yet.

pub mod features;
pub mod skeleton;
