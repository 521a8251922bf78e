//! KITTI raw layout: calibration text, velodyne scans, frame paths and keys.

pub mod calib;
pub mod layout;
pub mod velodyne;

pub use calib::{CalibFile, StereoCalib};
pub use layout::{FrameRef, Side};
pub use velodyne::read_velodyne;
