//! The trainer's simulator: the humanoid from MJCF in rapier3d, PD control, the five tasks,
//! a procedural reference gait for pretraining,
//! vectorised environments and a throughput benchmark.

pub mod adaptive_starts;
pub mod bench;
pub mod character;
pub mod gait;
pub mod mjcf;
pub mod target_search;
pub mod tasks;
pub mod vec_env;
pub mod world;

pub use character::{CharacterModel, JointModel, PdMode, SimConfig};
pub use mjcf::{MjcfError, MjcfModel};
pub use world::{SceneObject, World, WorldState};
