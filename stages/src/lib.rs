//! affmap's stage kinds. Each module implements one `kind`; [`registry`] lists them all.
//! Depends on the `pipeline` engine, never the reverse.

use pipeline::Registry;

/// Every stage kind the `affmap` binary knows.
pub fn registry() -> Registry {
    Registry::new()
}
