//! The typed files stages hand each other, each read and written in one place: the scene
//! cloud ([`cloud`], its extra columns [`values`]), the voxel grid ([`grid`]) and its cell points ([`points`]), the
//! generated rooms' ground truth ([`rooms`]), label files ([`labels`]), the split ([`split`]) and the affordance map's
//! poses ([`map`]). Model files and evaluation results belong to the learning library
//! ([`crate::learn::model`], [`crate::learn::evaluation`]).

pub mod bundle;
pub mod cloud;
pub mod features;
pub mod grid;
pub mod labels;
pub mod map;
pub mod points;
pub mod rooms;
pub mod split;
pub mod values;
