//! [`Cloud`] ↔ `sensor_msgs/PointCloud2`.
//!
//! To a message: `x y z` as float64 (or float32 with [`XyzType::F32`]), `intensity`
//! float32, `rgb` as PCL's packed float32 (`0x00RRGGBB`, what RViz and
//! [`tjy_msgs::PointCloud2View::rgb`] read), `label` uint8, `normal_x normal_y normal_z`
//! float32, and each extra in its own type (64-bit integers as float64: PointField has
//! no 64-bit integer type). An organised cloud keeps its `width × height`.
//!
//! From a message: the same names back (plus `rgba`, `nx ny nz`, and `intensity` of any
//! numeric type); a non-uint8 `label` and every other field with count 1 become extras;
//! fields with count > 1 are skipped.

use crate::cloud::{Cloud, Organised, Scalar};
use crate::io::columns::WriteColumn;
use tjy_msgs::{CloudLayout, Header, PointCloud2, PointCloudError, PointField};

/// Float type of the position fields written to a message.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum XyzType {
    #[default]
    F64,
    F32,
}

fn datatype_of(s: Scalar) -> u8 {
    match s {
        Scalar::I8 => PointField::INT8,
        Scalar::U8 => PointField::UINT8,
        Scalar::I16 => PointField::INT16,
        Scalar::U16 => PointField::UINT16,
        Scalar::I32 => PointField::INT32,
        Scalar::U32 => PointField::UINT32,
        Scalar::F32 => PointField::FLOAT32,
        Scalar::F64 | Scalar::I64 | Scalar::U64 => PointField::FLOAT64,
    }
}

fn scalar_of(datatype: u8) -> Scalar {
    match datatype {
        PointField::INT8 => Scalar::I8,
        PointField::UINT8 => Scalar::U8,
        PointField::INT16 => Scalar::I16,
        PointField::UINT16 => Scalar::U16,
        PointField::INT32 => Scalar::I32,
        PointField::UINT32 => Scalar::U32,
        PointField::FLOAT32 => Scalar::F32,
        _ => Scalar::F64,
    }
}

/// Build a PointCloud2 of `cloud` with `header`.
pub fn to_pointcloud2(cloud: &Cloud, header: Header, xyz: XyzType) -> PointCloud2 {
    let xt = match xyz {
        XyzType::F64 => Scalar::F64,
        XyzType::F32 => Scalar::F32,
    };
    // (name, stored type, value of point i); packed rgb is handled as its bit pattern.
    let mut cols: Vec<WriteColumn<'_>> = Vec::new();
    for (k, n) in ["x", "y", "z"].into_iter().enumerate() {
        cols.push((n.into(), xt, Box::new(move |i| cloud.xyz[i][k])));
    }
    if let Some(v) = &cloud.intensity {
        cols.push(("intensity".into(), Scalar::F32, Box::new(move |i| f64::from(v[i]))));
    }
    let rgb_at = cols.len();
    if let Some(v) = &cloud.rgb {
        cols.push((
            "rgb".into(),
            Scalar::U32,
            Box::new(move |i| f64::from(u32::from_be_bytes([0, v[i][0], v[i][1], v[i][2]]))),
        ));
    }
    if let Some(v) = &cloud.label {
        cols.push(("label".into(), Scalar::U8, Box::new(move |i| f64::from(v[i]))));
    }
    if let Some(v) = &cloud.normals {
        for (k, n) in ["normal_x", "normal_y", "normal_z"].into_iter().enumerate() {
            cols.push((n.into(), Scalar::F32, Box::new(move |i| f64::from(v[i][k]))));
        }
    }
    for e in &cloud.extra {
        let t = if matches!(e.datatype, Scalar::I64 | Scalar::U64) { Scalar::F64 } else { e.datatype };
        cols.push((e.name.clone(), t, Box::new(move |i| e.values[i])));
    }
    let mut layout = CloudLayout::new();
    for (k, (name, t, _)) in cols.iter().enumerate() {
        let dt = if k == rgb_at && cloud.rgb.is_some() { PointField::FLOAT32 } else { datatype_of(*t) };
        layout = layout.with(name, dt, 1);
    }
    let n = cloud.len();
    let step = layout.point_step as usize;
    let mut msg = layout.zeroed_cloud(header, n);
    if let Some(o) = cloud.organised {
        msg.width = o.width;
        msg.height = o.height;
        msg.row_step = layout.point_step * o.width;
    }
    msg.is_dense = cloud.xyz.iter().all(|p| p.iter().all(|v| v.is_finite()));
    let mut buf = Vec::with_capacity(8);
    for (f, (_, t, value)) in layout.fields.iter().zip(&cols) {
        let off = f.offset as usize;
        for i in 0..n {
            buf.clear();
            t.encode_le(value(i), &mut buf);
            let at = i * step + off;
            msg.data[at..at + buf.len()].copy_from_slice(&buf);
        }
    }
    msg
}

/// Read a PointCloud2 into a cloud.
///
/// # Errors
/// [`PointCloudError`] when the message is inconsistent or has no `x y z`.
pub fn from_pointcloud2(msg: &PointCloud2) -> Result<Cloud, PointCloudError> {
    let v = msg.view()?;
    let mut cloud = Cloud::from_xyz(v.xyz_f64()?.collect());
    let mut used = vec!["x", "y", "z"];
    if v.field("intensity").is_some() {
        cloud.intensity = Some(v.iter_f64("intensity")?.map(|x| x as f32).collect());
        used.push("intensity");
    }
    if v.field("rgb").is_some() || v.field("rgba").is_some() {
        cloud.rgb = Some(v.rgb()?.collect());
        used.extend(["rgb", "rgba"]);
    }
    if v.field("label").is_some_and(|f| f.datatype == PointField::UINT8) {
        cloud.label = Some(v.labels()?.collect());
        used.push("label");
    }
    if v.field("normal_x").is_some() || v.field("nx").is_some() {
        if let Ok(n) = v.normals() {
            cloud.normals = Some(n.collect());
            used.extend(["normal_x", "normal_y", "normal_z", "nx", "ny", "nz"]);
        }
    }
    for f in &msg.fields {
        if used.contains(&f.name.as_str()) || f.count != 1 {
            continue;
        }
        cloud.set_extra(&f.name, scalar_of(f.datatype), v.iter_f64(&f.name)?.collect());
    }
    if msg.height > 1 {
        cloud.organised = Some(Organised { width: msg.width, height: msg.height });
    }
    Ok(cloud)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn round_trip_through_pointcloud2() {
        let mut c = Cloud::from_xyz(vec![[1.0, 2.0, 3.0], [4.5, 5.5, 6.5]]);
        c.intensity = Some(vec![1.0, 2.0]);
        c.rgb = Some(vec![[1, 2, 3], [4, 5, 6]]);
        c.label = Some(vec![0, 6]);
        c.normals = Some(vec![[0.0, 0.0, 1.0], [0.0, 1.0, 0.0]]);
        c.set_extra("t", Scalar::F64, vec![0.5, 0.75]);
        c.set_extra("scanner", Scalar::U8, vec![0.0, 2.0]);
        let m = to_pointcloud2(&c, Header::new(1, "map"), XyzType::F64);
        m.validate().unwrap();
        let v = m.view().unwrap();
        assert_eq!(v.labels().unwrap().collect::<Vec<_>>(), vec![0, 6]);
        assert_eq!(v.rgb().unwrap().nth(1), Some([4, 5, 6]));
        assert_eq!(from_pointcloud2(&m).unwrap(), c);
        let m32 = to_pointcloud2(&c, Header::default(), XyzType::F32);
        assert_eq!(m32.view().unwrap().xyz().unwrap().nth(1), Some([4.5, 5.5, 6.5]));
    }
}
