//! The lab against real data: training on recordings, and the shipped weights.

mod shipped_weights;
mod train;
