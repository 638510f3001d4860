//! The `scoopnet` binary end to end: one test binary, one module per command.

mod experiment;
mod readme;
mod record;
mod remote;
mod serve;
mod sim;
