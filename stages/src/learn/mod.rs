//! Learning (sections IV–VI of the S-SVM paper): label joins and imbalance-aware splits
//! ([`split`]), the F1-optimised structural SVM ([`ssvm`], its contingency-table argmax in
//! [`contingency`], its QP in [`qp`]), the linear SVM solver the baselines use ([`dcd`]), the
//! methods with their selection rules ([`methods`]), metrics ([`metrics`]), detection-level
//! matching ([`detection`]) and the `train` stage ([`train`]). Data in memory and the shared
//! parallel kernels: [`data`].

pub mod affine;
pub mod affordance_map;
pub mod boosting;
pub mod bundle;
pub mod contingency;
pub mod data;
pub mod dcd;
pub mod detection;
pub mod evaluate;
pub mod logistic;
pub mod methods;
pub mod metrics;
pub mod qp;
pub mod split;
pub mod ssvm;
pub mod train;
