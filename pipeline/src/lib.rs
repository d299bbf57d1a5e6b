//! The affmap engine: declarative TOML pipelines, a content-addressed artefact cache keyed by
//! a hash of each stage's config and inputs, a parallel runner and the command line.
//!
//! The pieces, in the order data flows through them:
//! - [`config`] loads a pipeline file (with `-P` overrides) into a validated
//!   [`config::PipelineSpec`]; [`graph`] wires its stages into a DAG.
//! - [`stage`] defines the [`stage::Stage`] trait the `stages` crate implements, and the
//!   [`stage::Registry`] of kinds.
//! - [`cache`] computes keys, stores artefacts atomically and explains re-runs.
//! - [`runner`] walks the DAG: keys, cache lookups, parallel execution, reports.
//! - [`tasks`] cuts a pipeline into tasks (stage × scene batch) for cluster schedulers;
//!   [`cluster`] writes Slurm and Kubernetes job definitions that run them.
//! - [`export_dir`] copies artefacts out of the store (`export = { … }`): "export" means that
//!   alone; `affmap export slurm|k8s` is the command-line name of [`cluster`].
//! - [`ranks`] is how the processes (or threads) of one job that share its data exchange
//!   values, for the stages that run across ranks.
//! - [`cli`] is the `affmap` command line as a library function, one module per command.
//!
//! This crate knows nothing about point clouds or SVMs; `stages` depends on it, never the
//! reverse.

// Unused dependencies are kept out: a dependency the library no longer uses warns (and
// fails CI, which denies warnings). Test builds are exempt: they also link dev-dependencies.
#![cfg_attr(not(test), warn(unused_crate_dependencies))]

// Not called, but depended on for their features: the test build's dev-dependencies turn
// those on, and naming them here keeps `cargo test --release` from rebuilding the binary's
// dependency tree (the workspace Cargo.toml says more).
use bitflags as _;
use regex_syntax as _;

pub mod cache;
pub mod cli;
pub mod cluster;
pub mod config;
pub mod export_dir;
pub mod graph;
pub mod hint;
pub mod interrupt;
pub mod progress;
pub mod ranks;
pub mod runner;
pub mod stage;
pub mod tasks;

pub use stage::{
    Bound, Input, IoAbort, MemoryClaim, MemoryPool, Mode, ParamError, Registry, RunSummary, Slot,
    Stage, StageCtx, StageError,
};
