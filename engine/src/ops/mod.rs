//! GPU primitives built from kernels: each records its dispatches into a [`crate::Recording`].

pub mod bandwidth;
pub mod scan;
pub mod sort;

pub use scan::{Count, Scan};
pub use sort::{RadixSort, SortBuffers, SortConfig};
