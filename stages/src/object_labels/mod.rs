//! Stage kind `object_labels` (dataset-wide): scans annotated with *objects* (per-point class
//! and instance ids, as public indoor datasets give them) → affordance label boxes, by rules
//! that are data in the pipeline file.
//!
//! Per scene it reads the cloud's class and instance columns (carried by `ingest_scan` from
//! the PLY/NPY/LAS properties), names the class ids by a table (`"nyu40"` built in, or the
//! pipeline's own), takes the floor's height under each place from the floor-class points
//! (0.5 m cells; the lowest 5 cm of the scan, with a warning, when no point is floor), and
//! applies each rule to every object of its classes:
//!
//! - `seat` (sofas, armchairs): the seat is the densest 6 cm layer of the object's points in
//!   `seat_band_m` above the *local* floor, its footprint the layer's principal axes; the
//!   backrest is the object's points `back_above_seat_m`–1 m above the seat, and the side its
//!   centroid lies on. The torso stands `from_back_m` in front of the backrest's edge, along
//!   the seat less `lateral_inset_m` at each end, `torso_above_seat_m` up, facing away from
//!   the back. A seat with no backrest is sat on facing any way (the full turn).
//! - `seat_at_surface` (a chair at a desk or table): the torso over the seat centre (a square
//!   of `half_width_m`, shifted `toward_surface_m` toward the surface), `torso_above_seat_m`
//!   up, facing the nearest point of the nearest work top (`surface_classes`, top in
//!   `surface_band_m`) if it lies within `within_m`; a chair with none gets no box.
//! - `stand_at_surface` (counters, workbenches): at each side of the top whose strip
//!   `from_edge_m` out (less `end_inset_m` at each end) has floor seen in or next to at least
//!   `min_floor_seen` of its 10 cm cells and at most `max_blocked` of them holding a point `clear_band_m` above the
//!   floor, the torso `torso_above_floor_m` up, facing the top.
//!
//! Headings are ±`theta_tol_rad` about the facing. A footprint turned off the map axes is
//! covered by axis-aligned squares inscribed in it (no box reaches outside the region the
//! rule defines). The defaults are the generator's rules (`synth_scenes/room.rs`).
//!
//! Annotations come from the clouds' class and instance columns, or — with the optional
//! input `objects` — from a file with one row per object and its oriented box (`scene,
//! object_id, class, x_m, y_m, z_m, yaw_rad, size_x_m, size_y_m, size_z_m`, the layout of
//! synth_scenes' `objects.parquet`): each point takes the smallest box that holds it.
//!
//! Input `cloud` (per scene). Output `labels`: `labels.parquet` (the label format, `source`
//! naming the rule and object: `object_labels:sitting_working:chair#12`), which split,
//! train, evaluate and the label editor read unchanged, and `objects.json`: every object,
//! its points and local floor, and what each rule made of it and why.
//!
//! To train on the labels, attach them to their scene source — `[dataset.scenes.real]
//! glob = "scans/*.ply", labels = { stage = "objects.labels" }` with `source = "real"` here, so
//! the rows name the scenes as the source does (`room_a`, not `real.room_a`) — and read
//! `dataset.labels` in the split, as for any labelled source.
//!
//! Cache key: its params (rules and tables included) and the clouds' content.

pub mod boxes;
pub mod geometry;
pub mod rules;
pub mod stage;

pub use stage::*;
