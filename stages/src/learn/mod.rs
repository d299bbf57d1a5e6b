//! The learning library (sections IV–VI of the S-SVM paper) that the `split`, `train`,
//! `evaluate`, `affordance_map` and `bundle` stages share; no stage kind lives here. The
//! F1-optimised structural SVM ([`ssvm`], its contingency-table argmax in [`contingency`], its
//! QP in [`qp`]), the linear SVM solvers the baselines use ([`dcd`], [`hinge_cp`]), logistic regression
//! ([`logistic`]), boosted trees ([`boosting`]), the methods with their selection rules and
//! model files ([`methods`]), metrics ([`metrics`]), detection-level matching
//! ([`detection`]), standardisation ([`affine`]), the ranks one training is split over ([`ranks`]). Feature matrices in memory or spilled and
//! the shared parallel kernels: [`data`].

pub mod affine;
pub mod boosting;
pub mod contingency;
pub mod data;
pub mod dcd;
pub mod detection;
pub mod evaluation;
pub mod hinge_cp;
pub mod logistic;
pub mod methods;
pub mod metrics;
pub mod model;
pub mod qp;
pub mod ranks;
pub mod ssvm;
pub mod widening;
