//! CPU twins of the GPU kernels, written in the kernels' structure (same passes, same
//! tables) so a divergence can be located pass by pass. They are the tests' oracles.

pub mod adam;
pub mod bandwidth;
pub mod densify;
pub mod effnet;
pub mod gold;
pub mod gold_grad;
pub mod loss;
pub mod nn;
pub mod nn_bwd;
pub mod project;
pub mod raster;
pub mod raster_bwd;
pub mod reg3d;
pub mod render_ids;
pub mod scan;
pub mod sort;
pub mod tape;
