//! Shared helpers of the sago command-line tools.
