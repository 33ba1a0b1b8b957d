//! Calibration files: a camera's intrinsics in ROS `camera_info`'s YAML layout (what
//! `camera_calibration` and most vendors' tools write: `image_width`, `image_height`,
//! `camera_matrix`, `distortion_model`, `distortion_coefficients`), plus needle's two keys:
//! `camera_to_robot` (a 4x4 rigid transform, millimetres) and the optional `table_plane`.
//! The same layout is each synthetic scene's `calibration` in `dataset.json`. Reads and
//! checks; the geometry itself is `domain::camera`'s.

use std::path::Path;

use nalgebra::{Matrix3, Matrix4};
use serde::{Deserialize, Serialize};

use super::DataError;
use crate::domain::camera::{Calibration, Intrinsics, Plane};

/// The name a home keeps its calibration under.
pub const HOME_FILE: &str = "calibration.yaml";

/// A matrix as ROS writes one: `rows`, `cols` and the values row by row.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct MatrixData {
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub rows: Option<u32>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub cols: Option<u32>,
    pub data: Vec<f64>,
}

impl MatrixData {
    fn new(rows: u32, cols: u32, data: Vec<f64>) -> Self {
        Self {
            rows: Some(rows),
            cols: Some(cols),
            data,
        }
    }

    /// The values, checked to be `n` and to agree with `rows` x `cols` where given.
    fn values(&self, key: &str, n: usize) -> Result<&[f64], String> {
        if let (Some(r), Some(c)) = (self.rows, self.cols) {
            if (r as usize) * (c as usize) != self.data.len() {
                return Err(format!(
                    "{key} says {r}x{c} but holds {} values",
                    self.data.len()
                ));
            }
        }
        if self.data.len() != n {
            return Err(format!(
                "{key} must hold {n} values, it holds {}",
                self.data.len()
            ));
        }
        Ok(&self.data)
    }
}

/// The file's layout. Other keys of a `camera_info` file (`rectification_matrix`,
/// `projection_matrix`) are allowed and ignored: needle works on the raw image.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CalibrationFile {
    pub image_width: u32,
    pub image_height: u32,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub camera_name: Option<String>,
    /// K, 3x3: fx 0 cx / 0 fy cy / 0 0 1.
    pub camera_matrix: MatrixData,
    /// `plumb_bob` (the default; also `rational_polynomial` whose extra terms are 0).
    #[serde(default = "plumb_bob")]
    pub distortion_model: String,
    /// k1 k2 p1 p2 [k3]; absent: no distortion.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub distortion_coefficients: Option<MatrixData>,
    /// 4x4, camera frame (OpenCV: x right, y down, z forward) to the robot's base frame,
    /// in millimetres.
    pub camera_to_robot: MatrixData,
    /// `[a, b, c, d]`: the table is `a x + b y + c z = d` in the robot frame (mm); absent:
    /// `z = 0`. Where pixels land when the frame has no depth.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub table_plane: Option<MatrixData>,
}

fn plumb_bob() -> String {
    "plumb_bob".into()
}

impl CalibrationFile {
    /// The checked geometry; the error is one sentence without the file's name.
    pub fn to_calibration(&self) -> Result<Calibration, String> {
        let k = self.camera_matrix.values("camera_matrix", 9)?;
        let k = Matrix3::from_row_slice(k);
        let mut dist = [0.0f64; 5];
        if let Some(d) = &self.distortion_coefficients {
            let v = &d.data;
            match self.distortion_model.as_str() {
                "plumb_bob" if (4..=5).contains(&v.len()) || v.is_empty() => {}
                "plumb_bob" => {
                    return Err(format!(
                        "distortion_coefficients of plumb_bob must be 4 or 5 values (k1 k2 p1 p2 [k3]), not {}",
                        v.len()
                    ))
                }
                // k4..k6 (and the thin-prism terms) are not modelled: only all-zero ones.
                "rational_polynomial" if v.len() >= 5 && v[5..].iter().all(|c| *c == 0.0) => {}
                other => {
                    return Err(format!(
                        "distortion_model {other:?} is not supported: use plumb_bob (k1 k2 p1 p2 k3)"
                    ))
                }
            }
            for (o, c) in dist.iter_mut().zip(v) {
                *o = *c;
            }
        } else if self.distortion_model != "plumb_bob" {
            return Err(format!(
                "distortion_model {:?} is not supported: use plumb_bob (k1 k2 p1 p2 k3)",
                self.distortion_model
            ));
        }
        let camera = Intrinsics::new(self.image_width, self.image_height, k, dist)
            .map_err(|e| e.to_string())?;
        let t = self.camera_to_robot.values("camera_to_robot", 16)?;
        let t = Matrix4::from_row_slice(t);
        let table = match &self.table_plane {
            Some(p) => {
                let v = p.values("table_plane", 4)?;
                Plane::new([v[0], v[1], v[2], v[3]]).map_err(|e| e.to_string())?
            }
            None => Plane::z0(),
        };
        Calibration::new(camera, t, table).map_err(|e| e.to_string())
    }

    /// The file of a calibration (values rounded to what the file needs).
    pub fn from_calibration(c: &Calibration, name: Option<&str>) -> Self {
        let round = |v: f64| (v * 1e6).round() / 1e6;
        let k: Vec<f64> = (0..3)
            .flat_map(|r| (0..3).map(move |col| (r, col)))
            .map(|(r, col)| round(c.camera.k[(r, col)]))
            .collect();
        let t: Vec<f64> = (0..4)
            .flat_map(|r| (0..4).map(move |col| (r, col)))
            .map(|(r, col)| round(c.camera_to_robot[(r, col)]))
            .collect();
        let plane = c.table.coefficients();
        Self {
            image_width: c.camera.width,
            image_height: c.camera.height,
            camera_name: name.map(str::to_string),
            camera_matrix: MatrixData::new(3, 3, k),
            distortion_model: plumb_bob(),
            distortion_coefficients: Some(MatrixData::new(
                1,
                5,
                c.camera.distortion.iter().map(|v| round(*v)).collect(),
            )),
            camera_to_robot: MatrixData::new(4, 4, t),
            table_plane: (plane != Plane::z0().coefficients())
                .then(|| MatrixData::new(1, 4, plane.iter().map(|v| round(*v)).collect())),
        }
    }
}

/// Reads and checks a calibration file; every error names the file in one line.
pub fn read(path: &Path) -> Result<Calibration, DataError> {
    let text = std::fs::read_to_string(path).map_err(|e| {
        DataError::Io(format!(
            "cannot read the calibration file {}: {e}",
            path.display()
        ))
    })?;
    parse(&text).map_err(|e| {
        DataError::Invalid(format!(
            "the calibration file {} is not usable: {e}",
            path.display()
        ))
    })
}

/// Parses and checks a calibration's text (YAML; JSON is YAML too).
pub fn parse(text: &str) -> Result<Calibration, String> {
    let file: CalibrationFile = serde_norway::from_str(text).map_err(|e| {
        // One line: serde_norway's message names the key and the place.
        e.to_string()
            .replace("missing field", "missing key")
            .replace('\n', " ")
    })?;
    file.to_calibration()
}

/// The calibration as the YAML text [`parse`] reads.
pub fn to_yaml(c: &Calibration, name: Option<&str>) -> String {
    let file = CalibrationFile::from_calibration(c, name);
    serde_norway::to_string(&file).unwrap_or_default()
}

#[cfg(test)]
mod tests {
    use super::*;

    const ROS: &str = "\
image_width: 640
image_height: 480
camera_name: cell_1
camera_matrix:
  rows: 3
  cols: 3
  data: [612.3, 0, 318.7, 0, 609.8, 243.1, 0, 0, 1]
distortion_model: plumb_bob
distortion_coefficients:
  rows: 1
  cols: 5
  data: [-0.28, 0.09, 0.0012, -0.0008, -0.012]
rectification_matrix:
  rows: 3
  cols: 3
  data: [1, 0, 0, 0, 1, 0, 0, 0, 1]
projection_matrix:
  rows: 3
  cols: 4
  data: [520.1, 0, 320.2, 0, 0, 560.4, 240.3, 0, 0, 0, 1, 0]
camera_to_robot:
  rows: 4
  cols: 4
  data: [1, 0, 0, 400,  0, -1, 0, -120,  0, 0, -1, 550,  0, 0, 0, 1]
";

    #[test]
    fn a_ros_camera_info_file_with_the_robot_transform_reads() {
        let c = parse(ROS).unwrap();
        assert_eq!((c.camera.width, c.camera.height), (640, 480));
        assert_eq!(c.camera.k[(0, 2)], 318.7);
        assert_eq!(c.camera.distortion[4], -0.012);
        assert_eq!(c.table, Plane::z0());
        // The camera's centre is 550 mm above the robot's origin plane.
        let o = c.to_robot(&nalgebra::Point3::origin());
        assert_eq!((o.x, o.y, o.z), (400.0, -120.0, 550.0));
        // Written and read again, the same geometry.
        let again = parse(&to_yaml(&c, Some("cell_1"))).unwrap();
        assert_eq!(again, c);
    }

    #[test]
    fn bad_files_get_one_clear_line_each() {
        let cases: &[(String, &str)] = &[
            (
                ROS.replace("camera_matrix:", "camera_matrx:"),
                "missing key `camera_matrix`",
            ),
            (
                ROS.replace("0, 0, -1, 550", "0, 0, 0, 550"),
                "camera_to_robot is not invertible",
            ),
            (
                ROS.replace("data: [1, 0, 0, 400", "data: [2, 0, 0, 400"),
                "not a rotation",
            ),
            (
                ROS.replace("0, 0, -1, 550,  0, 0, 0, 1]", "0, 0, -1, 550]"),
                "camera_to_robot says 4x4 but holds 12 values",
            ),
            (
                ROS.replace("plumb_bob", "equidistant"),
                "distortion_model \"equidistant\" is not supported",
            ),
            (ROS.replace("612.3", "-612.3"), "focal lengths"),
            ("image_width: [".to_string(), ""),
        ];
        for (text, says) in cases {
            let e = parse(text).unwrap_err();
            assert!(e.contains(says), "{e:?} should say {says:?}");
            assert!(!e.contains('\n'), "{e:?}");
        }
    }
}
