//! lidar_ingest
