//! `sensor_msgs`: point clouds, scans, images, cameras, GNSS and IMU.

use super::geometry_msgs::{Quaternion, Vector3};
use super::std_msgs::Header;
use crate::message::{MsgDescriptor, RosMessage};
use crate::ros_message;

ros_message! {
    /// One field of a [`PointCloud2`] point: name, byte offset in the point, type, count.
    "sensor_msgs"::PointField;
    deps [];
    text "uint8 INT8    = 1\nuint8 UINT8   = 2\nuint8 INT16   = 3\nuint8 UINT16  = 4\nuint8 INT32   = 5\nuint8 UINT32  = 6\nuint8 FLOAT32 = 7\nuint8 FLOAT64 = 8\nstring name\nuint32 offset\nuint8  datatype\nuint32 count\n";
    { name: String, offset: u32, datatype: u8, count: u32 }
}

impl PointField {
    pub const INT8: u8 = 1;
    pub const UINT8: u8 = 2;
    pub const INT16: u8 = 3;
    pub const UINT16: u8 = 4;
    pub const INT32: u8 = 5;
    pub const UINT32: u8 = 6;
    pub const FLOAT32: u8 = 7;
    pub const FLOAT64: u8 = 8;

    pub fn new(name: impl Into<String>, offset: u32, datatype: u8, count: u32) -> Self {
        Self { name: name.into(), offset, datatype, count }
    }

    /// Size in bytes of one element of `datatype`, or `None` for an unknown datatype.
    pub fn datatype_size(datatype: u8) -> Option<u32> {
        match datatype {
            Self::INT8 | Self::UINT8 => Some(1),
            Self::INT16 | Self::UINT16 => Some(2),
            Self::INT32 | Self::UINT32 | Self::FLOAT32 => Some(4),
            Self::FLOAT64 => Some(8),
            _ => None,
        }
    }
}

ros_message! {
    /// A point cloud: `height` rows of `width` points, each `point_step` bytes laid out as
    /// `fields` say; rows are `row_step` bytes apart in `data`.
    "sensor_msgs"::PointCloud2;
    manual_impl;
    {
        header: Header, height: u32, width: u32, fields: Vec<PointField>, is_bigendian: bool,
        point_step: u32, row_step: u32, data: Vec<u8>, is_dense: bool,
    }
}

impl RosMessage for PointCloud2 {
    const DESCRIPTOR: &'static MsgDescriptor = ros_message!(@descriptor "sensor_msgs"::PointCloud2;
        [Header, PointField];
        "std_msgs/Header header\nuint32 height\nuint32 width\nsensor_msgs/PointField[] fields\nbool    is_bigendian\nuint32  point_step\nuint32  row_step\nuint8[] data\nbool is_dense\n");

    fn encoded_size_hint(&self) -> usize {
        self.data.len() + 64 + self.header.frame_id.len() + self.fields.len() * 32
    }

    fn validate_message(&self) -> Result<(), String> {
        self.validate().map_err(|e| e.to_string())
    }
}

ros_message! {
    "sensor_msgs"::LaserScan;
    deps [Header];
    text "std_msgs/Header header\nfloat32 angle_min\nfloat32 angle_max\nfloat32 angle_increment\nfloat32 time_increment\nfloat32 scan_time\nfloat32 range_min\nfloat32 range_max\nfloat32[] ranges\nfloat32[] intensities\n";
    {
        header: Header, angle_min: f32, angle_max: f32, angle_increment: f32,
        time_increment: f32, scan_time: f32, range_min: f32, range_max: f32,
        ranges: Vec<f32>, intensities: Vec<f32>,
    }
}

ros_message! {
    "sensor_msgs"::Image;
    deps [Header];
    text "std_msgs/Header header\nuint32 height\nuint32 width\nstring encoding\nuint8 is_bigendian\nuint32 step\nuint8[] data\n";
    { header: Header, height: u32, width: u32, encoding: String, is_bigendian: u8, step: u32, data: Vec<u8> }
}

ros_message! {
    "sensor_msgs"::CompressedImage;
    deps [Header];
    text "std_msgs/Header header\nstring format\nuint8[] data\n";
    { header: Header, format: String, data: Vec<u8> }
}

ros_message! {
    "sensor_msgs"::RegionOfInterest;
    deps [];
    text "uint32 x_offset\nuint32 y_offset\nuint32 height\nuint32 width\nbool do_rectify\n";
    { x_offset: u32, y_offset: u32, height: u32, width: u32, do_rectify: bool }
}

ros_message! {
    "sensor_msgs"::CameraInfo;
    deps [Header, RegionOfInterest];
    text "std_msgs/Header header\nuint32 height\nuint32 width\nstring distortion_model\nfloat64[] d\nfloat64[9]  k\nfloat64[9]  r\nfloat64[12] p\nuint32 binning_x\nuint32 binning_y\nsensor_msgs/RegionOfInterest roi\n";
    {
        header: Header, height: u32, width: u32, distortion_model: String, d: Vec<f64>,
        k: [f64; 9], r: [f64; 9], p: [f64; 12], binning_x: u32, binning_y: u32,
        roi: RegionOfInterest,
    }
}

ros_message! {
    "sensor_msgs"::NavSatStatus;
    deps [];
    text "int8 STATUS_UNKNOWN = -2\nint8 STATUS_NO_FIX =  -1\nint8 STATUS_FIX =      0\nint8 STATUS_SBAS_FIX = 1\nint8 STATUS_GBAS_FIX = 2\nint8 status\nuint16 SERVICE_UNKNOWN = 0\nuint16 SERVICE_GPS =     1\nuint16 SERVICE_GLONASS = 2\nuint16 SERVICE_COMPASS = 4\nuint16 SERVICE_GALILEO = 8\nuint16 service\n";
    { status: i8, service: u16 }
}

impl NavSatStatus {
    pub const STATUS_UNKNOWN: i8 = -2;
    pub const STATUS_NO_FIX: i8 = -1;
    pub const STATUS_FIX: i8 = 0;
    pub const STATUS_SBAS_FIX: i8 = 1;
    pub const STATUS_GBAS_FIX: i8 = 2;
    pub const SERVICE_GPS: u16 = 1;
    pub const SERVICE_GLONASS: u16 = 2;
    pub const SERVICE_COMPASS: u16 = 4;
    pub const SERVICE_GALILEO: u16 = 8;
}

ros_message! {
    "sensor_msgs"::NavSatFix;
    deps [Header, NavSatStatus];
    text "uint8 COVARIANCE_TYPE_UNKNOWN = 0\nuint8 COVARIANCE_TYPE_APPROXIMATED = 1\nuint8 COVARIANCE_TYPE_DIAGONAL_KNOWN = 2\nuint8 COVARIANCE_TYPE_KNOWN = 3\nstd_msgs/Header header\nsensor_msgs/NavSatStatus status\nfloat64 latitude\nfloat64 longitude\nfloat64 altitude\nfloat64[9] position_covariance\nuint8 position_covariance_type\n";
    {
        header: Header, status: NavSatStatus, latitude: f64, longitude: f64, altitude: f64,
        position_covariance: [f64; 9], position_covariance_type: u8,
    }
}

impl NavSatFix {
    pub const COVARIANCE_TYPE_UNKNOWN: u8 = 0;
    pub const COVARIANCE_TYPE_APPROXIMATED: u8 = 1;
    pub const COVARIANCE_TYPE_DIAGONAL_KNOWN: u8 = 2;
    pub const COVARIANCE_TYPE_KNOWN: u8 = 3;
}

ros_message! {
    "sensor_msgs"::Imu;
    deps [Header, Quaternion, Vector3];
    text "std_msgs/Header header\ngeometry_msgs/Quaternion orientation\nfloat64[9] orientation_covariance\ngeometry_msgs/Vector3 angular_velocity\nfloat64[9] angular_velocity_covariance\ngeometry_msgs/Vector3 linear_acceleration\nfloat64[9] linear_acceleration_covariance\n";
    {
        header: Header, orientation: Quaternion, orientation_covariance: [f64; 9],
        angular_velocity: Vector3, angular_velocity_covariance: [f64; 9],
        linear_acceleration: Vector3, linear_acceleration_covariance: [f64; 9],
    }
}
