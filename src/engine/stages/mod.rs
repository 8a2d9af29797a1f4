//! The three stages of a render, each on its own thread(s), joined by bounded channels: the
//! reader ([`read`]), the compute stage on the worker pool ([`compute`]) and the writer
//! ([`write`](mod@write)).

pub(crate) mod compute;
pub(crate) mod read;
pub(crate) mod write;
