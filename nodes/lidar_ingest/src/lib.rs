//! `lidar_ingest`: the IP-S2's three line scanners, GNSS, IMU and wheel odometry in;
//! georeferenced world-frame PointCloud2 tiles out (`/lidar/cloud`).
//!
//! # Trajectory: why a filter with a backward pass
//! The vehicle pose at every ray's time comes from an error-state Kalman filter
//! ([`ins`]): the IMU drives the prediction at its own rate (200 Hz on the IP-S2); GNSS
//! fixes correct position (lever arm from `/tf_static`); wheel speed and the
//! non-holonomic constraint (a car does not slide sideways or jump) correct velocity and
//! estimate the odometer's scale error. A filter alone is causal and its estimate lags
//! and jumps at each fix; since a point cloud tolerates a few seconds of latency, the
//! node keeps a window of filter steps and runs a Rauch–Tung–Striebel backward pass over
//! it before georeferencing, so each ray gets the estimate that uses the fixes after it
//! as well. This is what survey post-processing (forward/backward smoothing) does, cut
//! to a fixed lag so it also runs live. GNSS outages are bridged by IMU + odometry; the
//! points of an outage are held (bounded, `max_hold_s`) until fixes return, so the
//! backward pass ties both ends of the gap. A sliding-window least-squares smoother
//! would reach the same accuracy at a higher cost; the filter is linear in time and its
//! memory is bounded by the window.
//!
//! `Imu.orientation` is not used: a raw IMU does not provide it (and the test world's is
//! its truth), so attitude comes from the gyro, gravity and motion alone.
//!
//! # One code path
//! [`Ingest`] takes messages in any order from any source (bag, DDS, iceoryx2) and
//! returns tiles; [`node`] only moves messages between topics and it.

pub mod geo;
pub mod ingest;
pub mod ins;
pub mod node;
pub mod offline;
pub mod ouster;

pub use ingest::{GeoPoint, Ingest, IngestConfig, IngestStats, Tile};
