//! The trainer's simulator: the humanoid from MJCF in rapier3d, PD control, the five tasks,
//! vectorised environments and a throughput benchmark.

pub mod bench;
pub mod character;
pub mod mjcf;
pub mod tasks;
pub mod vec_env;
pub mod world;

pub use character::{CharacterModel, PdMode, SimConfig};
pub use mjcf::{MjcfError, MjcfModel};
pub use world::{SceneObject, World};
