//! The shared vocabulary every stage builds on; no stage kind lives here, and nothing here
//! imports a stage.
//!
//! - [`affordance`]: the affordance set; [`skeleton`]: the virtual skeletons that test them
//!   (joints, bones, placing one at a pose, the shipped files and their hashes for cache keys).
//! - [`geom`]: frame and heading conventions; [`pose`]: the pose grid over a voxel grid;
//!   [`raycast`]: ray casting against boxes and grids (scans, viewpoints); [`edt`]: the exact
//!   Euclidean distance transform; [`rng`]: the deterministic random numbers.
//! - [`svg`]: the figure primitives (plans, heat maps, 3-D views).
//! - [`table`]: the one Parquet writer and reader of the small tables and the compression of
//!   every Parquet file; [`formats`]: the typed files stages hand each other.
//! - [`ros`] and [`mcapio`]: ROS 2 messages and MCAP, read and written.

pub mod affordance;
pub mod edt;
pub mod formats;
pub mod geom;
pub mod mcapio;
pub mod pose;
pub mod raycast;
pub mod rng;
pub mod ros;
pub mod skeleton;
pub mod svg;
pub mod table;
