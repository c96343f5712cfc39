//! `tjy_drive_sim`: the test world. A seeded procedural road scene with exact ground
//! truth, an IP-S2 mobile-mapping drive simulator (three line scanners, GNSS, IMU, wheel
//! odometry) and a UAV five-route survey simulator, writing MCAP bags through the same
//! writer as `tjy bag record`, plus the truth beside them.

pub mod common;
pub mod drive;
pub mod geom;
pub mod node;
pub mod scene;
pub mod uav;
pub mod uav_cloud;
pub mod world;

pub use scene::{Scene, SceneConfig};
pub use world::{generate, generate_with_progress, WorldConfig};
