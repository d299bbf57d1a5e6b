//! ROS 2 interop: CDR ([`cdr`]), the messages affmap reads and writes ([`msgs`]) and a TF
//! buffer ([`tf`]).

pub mod cdr;
pub mod msgs;
pub mod tf;
