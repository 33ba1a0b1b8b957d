//! Camera geometry: a pinhole camera with plumb-bob lens distortion (the ROS `camera_info`
//! model: K, D = k1 k2 p1 p2 k3), its pose in the robot's base frame, and the table plane,
//! so that a pixel and a depth (or the table) become a point in millimetres in the robot's
//! frame. Pure maths on `nalgebra`; reading and checking calibration files is `data`'s
//! (`data::calibration`), applying this to instances is the engine's.
//!
//! Conventions: pixel centres at integer coordinates (OpenCV's and ROS's); the camera frame
//! is OpenCV's (x right, y down, z forward along the optical axis); a depth is the distance
//! along the optical axis (a 16-bit depth image's millimetres), not the range along the ray.

use nalgebra::{Matrix3, Matrix4, Point3, Vector3, Vector4};

/// A calibration that cannot be used, in one sentence.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("{0}")]
pub struct CameraError(pub String);

fn bad(msg: impl Into<String>) -> CameraError {
    CameraError(msg.into())
}

/// The camera's intrinsics: the image size it was calibrated at, K, and the plumb-bob
/// distortion coefficients.
#[derive(Debug, Clone, PartialEq)]
pub struct Intrinsics {
    pub width: u32,
    pub height: u32,
    /// The camera matrix, row-major: fx, skew, cx / 0, fy, cy / 0, 0, 1.
    pub k: Matrix3<f64>,
    /// k1, k2, p1, p2, k3.
    pub distortion: [f64; 5],
}

/// How far [`Intrinsics::undistort`] may miss when it distorts its answer again, in pixels.
const UNDISTORT_TOLERANCE_PX: f64 = 1e-3;

impl Intrinsics {
    /// Checks K (finite, positive focal lengths, the last row 0 0 1) and the size.
    pub fn new(
        width: u32,
        height: u32,
        k: Matrix3<f64>,
        distortion: [f64; 5],
    ) -> Result<Self, CameraError> {
        if width == 0 || height == 0 {
            return Err(bad("the calibration's image size must not be zero"));
        }
        if k.iter().chain(distortion.iter()).any(|v| !v.is_finite()) {
            return Err(bad(
                "the camera matrix and the distortion must be finite numbers",
            ));
        }
        if k[(1, 0)] != 0.0 || k[(2, 0)] != 0.0 || k[(2, 1)] != 0.0 || k[(2, 2)] != 1.0 {
            return Err(bad(
                "camera_matrix must be fx skew cx / 0 fy cy / 0 0 1 (its lower row is not 0 0 1)",
            ));
        }
        if k[(0, 0)] <= 0.0 || k[(1, 1)] <= 0.0 {
            return Err(bad(
                "camera_matrix's focal lengths (fx, fy) must be positive",
            ));
        }
        Ok(Self {
            width,
            height,
            k,
            distortion,
        })
    }

    /// A camera without distortion, for the synthetic renderer.
    pub fn ideal(width: u32, height: u32, f: f64, cx: f64, cy: f64) -> Result<Self, CameraError> {
        Self::new(
            width,
            height,
            Matrix3::new(f, 0.0, cx, 0.0, f, cy, 0.0, 0.0, 1.0),
            [0.0; 5],
        )
    }

    /// Plumb-bob distortion of a normalised image point (x = X/Z, y = Y/Z).
    pub fn distort(&self, x: f64, y: f64) -> (f64, f64) {
        let [k1, k2, p1, p2, k3] = self.distortion;
        let r2 = x * x + y * y;
        let radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3));
        (
            x * radial + 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x),
            y * radial + p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * x * y,
        )
    }

    /// The pixel of a point in the camera's frame; `None` behind the camera.
    pub fn project(&self, p: &Point3<f64>) -> Option<(f64, f64)> {
        if p.z.is_nan() || p.z <= 0.0 {
            return None;
        }
        let (xd, yd) = self.distort(p.x / p.z, p.y / p.z);
        let q = self.k * Vector3::new(xd, yd, 1.0);
        Some((q.x, q.y))
    }

    /// The normalised, undistorted image point (x = X/Z, y = Y/Z) of a pixel: Newton's
    /// method on the distortion, checked by distorting the answer again. `None` where it
    /// does not converge (far outside the region the lens model was fitted on).
    pub fn undistort(&self, u: f64, v: f64) -> Option<(f64, f64)> {
        let kinv = self.k.try_inverse()?;
        let d = kinv * Vector3::new(u, v, 1.0);
        let (xd, yd) = (d.x, d.y);
        if self.distortion.iter().all(|c| *c == 0.0) {
            return Some((xd, yd));
        }
        let [k1, k2, p1, p2, k3] = self.distortion;
        let (mut x, mut y) = (xd, yd);
        for _ in 0..50 {
            let (fx, fy) = self.distort(x, y);
            let (ex, ey) = (fx - xd, fy - yd);
            if ex.abs() < 1e-14 && ey.abs() < 1e-14 {
                break;
            }
            let r2 = x * x + y * y;
            let radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3));
            // d radial / d(r2), times d(r2)/dx = 2x.
            let dr = k1 + r2 * (2.0 * k2 + 3.0 * k3 * r2);
            let (drx, dry) = (2.0 * x * dr, 2.0 * y * dr);
            let a = radial + x * drx + 2.0 * p1 * y + 6.0 * p2 * x;
            let b = x * dry + 2.0 * p1 * x + 2.0 * p2 * y;
            let c = y * drx + 2.0 * p1 * x + 2.0 * p2 * y;
            let e = radial + y * dry + 6.0 * p1 * y + 2.0 * p2 * x;
            let det = a * e - b * c;
            if !det.is_finite() || det.abs() < 1e-12 {
                return None;
            }
            x -= (e * ex - b * ey) / det;
            y -= (a * ey - c * ex) / det;
            if !x.is_finite() || !y.is_finite() {
                return None;
            }
        }
        // Checked in pixels: the answer must distort back onto the pixel.
        let (fx, fy) = self.distort(x, y);
        let q = self.k * Vector3::new(fx, fy, 1.0);
        ((q.x - u).hypot(q.y - v) < UNDISTORT_TOLERANCE_PX).then_some((x, y))
    }
}

/// A plane `n · p = d` with `n` of unit length.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Plane {
    pub normal: Vector3<f64>,
    pub offset: f64,
}

impl Plane {
    /// From `a x + b y + c z = d`; the normal must not be zero.
    pub fn new(abcd: [f64; 4]) -> Result<Self, CameraError> {
        let n = Vector3::new(abcd[0], abcd[1], abcd[2]);
        let len = n.norm();
        if !len.is_finite() || !abcd[3].is_finite() || len < 1e-12 {
            return Err(bad(
                "table_plane must be a x + b y + c z = d with (a, b, c) not zero",
            ));
        }
        Ok(Self {
            normal: n / len,
            offset: abcd[3] / len,
        })
    }

    /// The robot frame's `z = 0`.
    pub fn z0() -> Self {
        Self {
            normal: Vector3::z(),
            offset: 0.0,
        }
    }

    /// As `[a, b, c, d]`.
    pub fn coefficients(&self) -> [f64; 4] {
        [self.normal.x, self.normal.y, self.normal.z, self.offset]
    }
}

/// A calibrated camera in a robot cell: intrinsics, the camera's pose in the robot's base
/// frame (a rigid 4x4, millimetres) and the table plane in that frame.
#[derive(Debug, Clone, PartialEq)]
pub struct Calibration {
    pub camera: Intrinsics,
    /// Camera frame to robot base frame.
    pub camera_to_robot: Matrix4<f64>,
    robot_to_camera: Matrix4<f64>,
    /// In the robot frame; where a pixel lands when there is no depth.
    pub table: Plane,
}

/// How far the rotation part of a transform may be from a rotation.
const ROTATION_TOLERANCE: f64 = 1e-3;

impl Calibration {
    /// Checks the transform: the last row 0 0 0 1, invertible, and its 3x3 part a rotation
    /// (a scale or a mirror would give the robot points in other units or handedness).
    pub fn new(
        camera: Intrinsics,
        camera_to_robot: Matrix4<f64>,
        table: Plane,
    ) -> Result<Self, CameraError> {
        let t = camera_to_robot;
        if t.iter().any(|v| !v.is_finite()) {
            return Err(bad("camera_to_robot must hold finite numbers"));
        }
        if t.row(3).transpose() != Vector4::new(0.0, 0.0, 0.0, 1.0) {
            return Err(bad("camera_to_robot's last row must be 0 0 0 1"));
        }
        let r: Matrix3<f64> = t.fixed_view::<3, 3>(0, 0).into_owned();
        let det = r.determinant();
        if det.abs() < 1e-9 {
            return Err(bad(
                "camera_to_robot is not invertible (its rotation part has determinant 0)",
            ));
        }
        let off = (r.transpose() * r - Matrix3::identity()).abs().max();
        if off > ROTATION_TOLERANCE || det < 0.0 {
            return Err(bad(format!(
                "camera_to_robot's 3x3 part is not a rotation (determinant {det:.4}, R^T R off identity by {off:.4}): give a rigid transform in millimetres"
            )));
        }
        let robot_to_camera = t
            .try_inverse()
            .ok_or_else(|| bad("camera_to_robot is not invertible"))?;
        Ok(Self {
            camera,
            camera_to_robot: t,
            robot_to_camera,
            table,
        })
    }

    /// A camera looking at a table: the robot frame's origin is where the optical axis
    /// meets the table, its z the table's normal toward the camera, its x the camera's x
    /// laid on the table (so that, looking straight down, x is the image's right and y its
    /// up). `normal` is the table's normal in the camera frame (pointing away from the
    /// camera), `distance` how far along the optical axis the table is. The synthetic
    /// renderers' cameras, and a first guess for a cell without a hand-eye calibration.
    pub fn over_table(
        camera: Intrinsics,
        normal: Vector3<f64>,
        distance: f64,
    ) -> Result<Self, CameraError> {
        let n = normal
            .try_normalize(1e-12)
            .filter(|n| n.z > 1e-6)
            .ok_or_else(|| bad("the table must face the camera"))?;
        if distance.is_nan() || distance <= 0.0 {
            return Err(bad("the table must be in front of the camera"));
        }
        let z = -n;
        let x = (Vector3::x() - z * z.x)
            .try_normalize(1e-9)
            .ok_or_else(|| bad("the camera's x axis is perpendicular to the table"))?;
        let y = z.cross(&x);
        let r = Matrix3::from_rows(&[x.transpose(), y.transpose(), z.transpose()]);
        let origin = Vector3::new(0.0, 0.0, distance);
        let mut t = Matrix4::identity();
        t.fixed_view_mut::<3, 3>(0, 0).copy_from(&r);
        t.fixed_view_mut::<3, 1>(0, 3).copy_from(&(-(r * origin)));
        Self::new(camera, t, Plane::z0())
    }

    /// Whether frames of `width` x `height` are this camera's.
    pub fn check_size(&self, width: u32, height: u32) -> Result<(), CameraError> {
        let (w, h) = (self.camera.width, self.camera.height);
        if (w, h) == (width, height) {
            Ok(())
        } else {
            Err(bad(format!(
                "the calibration is for {w}x{h} images but the camera gives {width}x{height}: calibrate at the camera's size"
            )))
        }
    }

    /// The robot-frame point of a camera-frame point.
    pub fn to_robot(&self, p: &Point3<f64>) -> Point3<f64> {
        Point3::from_homogeneous(self.camera_to_robot * p.to_homogeneous()).unwrap_or(*p)
    }

    /// The camera-frame point of a robot-frame point.
    pub fn to_camera(&self, p: &Point3<f64>) -> Point3<f64> {
        Point3::from_homogeneous(self.robot_to_camera * p.to_homogeneous()).unwrap_or(*p)
    }

    /// The pixel a robot-frame point appears at.
    pub fn pixel_of(&self, p: &Point3<f64>) -> Option<(f64, f64)> {
        self.camera.project(&self.to_camera(p))
    }

    /// The robot-frame point seen at pixel (u, v) at `depth_mm` along the optical axis.
    pub fn point_at_depth(&self, u: f64, v: f64, depth_mm: f64) -> Option<Point3<f64>> {
        if !depth_mm.is_finite() || depth_mm <= 0.0 {
            return None;
        }
        let (x, y) = self.camera.undistort(u, v)?;
        Some(self.to_robot(&Point3::new(x * depth_mm, y * depth_mm, depth_mm)))
    }

    /// Where the ray through pixel (u, v) meets the table plane; `None` when it does not
    /// (parallel, or the plane is behind the camera).
    pub fn point_on_table(&self, u: f64, v: f64) -> Option<Point3<f64>> {
        let (x, y) = self.camera.undistort(u, v)?;
        let origin = self.to_robot(&Point3::origin());
        let dir = self.camera_to_robot.fixed_view::<3, 3>(0, 0) * Vector3::new(x, y, 1.0);
        let n = self.table.normal;
        let denom = n.dot(&dir);
        if denom.abs() < 1e-12 {
            return None;
        }
        let t = (self.table.offset - n.dot(&origin.coords)) / denom;
        (t > 0.0 && t.is_finite()).then(|| origin + dir * t)
    }
}

/// The median of the non-zero readings (a depth sensor's 0 is "no reading"), in the
/// readings' unit; `None` when every reading is 0.
pub fn median_depth(readings: impl IntoIterator<Item = u16>) -> Option<f64> {
    let mut v: Vec<u16> = readings.into_iter().filter(|d| *d > 0).collect();
    if v.is_empty() {
        return None;
    }
    let mid = v.len() / 2;
    let (_, m, _) = v.select_nth_unstable(mid);
    let m = *m as f64;
    if v.len() % 2 == 1 {
        return Some(m);
    }
    // Even count: the mean of the two middle readings (the lower one is the largest of
    // the lower half).
    let lower = v[..mid].iter().copied().max().unwrap_or(m as u16) as f64;
    Some((lower + m) / 2.0)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A camera like a 640x480 industrial one with a visibly distorted lens.
    fn lens() -> Intrinsics {
        Intrinsics::new(
            640,
            480,
            Matrix3::new(612.3, 0.0, 318.7, 0.0, 609.8, 243.1, 0.0, 0.0, 1.0),
            [-0.28, 0.09, 0.0012, -0.0008, -0.012],
        )
        .unwrap()
    }

    /// The camera 550 mm above the table, looking down, turned 30° about the vertical and
    /// tilted 8° about its x axis, the robot base off to the side.
    fn mounted() -> Calibration {
        let down = nalgebra::Rotation3::from_axis_angle(&Vector3::x_axis(), std::f64::consts::PI);
        let yaw = nalgebra::Rotation3::from_axis_angle(&Vector3::z_axis(), 30f64.to_radians());
        let tilt = nalgebra::Rotation3::from_axis_angle(&Vector3::x_axis(), 8f64.to_radians());
        let r = yaw * down * tilt;
        let mut t = Matrix4::identity();
        t.fixed_view_mut::<3, 3>(0, 0).copy_from(r.matrix());
        t.fixed_view_mut::<3, 1>(0, 3)
            .copy_from(&Vector3::new(420.0, -135.0, 550.0));
        Calibration::new(lens(), t, Plane::z0()).unwrap()
    }

    /// Points projected with OpenCV's published plumb-bob formula, written out here apart
    /// from `Intrinsics::distort`, come back to the same pixels' undistorted rays.
    #[test]
    fn distorted_projections_undistort_to_their_rays() {
        let cam = lens();
        let [k1, k2, p1, p2, k3] = cam.distortion;
        let (fx, fy, cx, cy) = (612.3, 609.8, 318.7, 243.1);
        let mut worst = 0.0f64;
        let mut n = 0;
        for i in -6..=6 {
            for j in -4..=4 {
                // Normalised points over the frame, out to its corners.
                let (x, y) = (i as f64 * 0.085, j as f64 * 0.085);
                let r2 = x * x + y * y;
                let rad = 1.0 + k1 * r2 + k2 * r2 * r2 + k3 * r2 * r2 * r2;
                let xd = x * rad + 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x);
                let yd = y * rad + p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * x * y;
                let (u, v) = (fx * xd + cx, fy * yd + cy);
                if !(0.0..640.0).contains(&u) || !(0.0..480.0).contains(&v) {
                    continue;
                }
                let (ux, uy) = cam.undistort(u, v).expect("converges inside the frame");
                worst = worst.max((ux - x).abs().max((uy - y).abs()));
                n += 1;
            }
        }
        assert!(n > 80, "{n} points");
        assert!(worst < 1e-9, "worst ray error {worst}");
        // The distortion is not negligible: ignoring it would miss by pixels at the corner.
        let (u, v) = cam.project(&Point3::new(0.5, 0.37, 1.0)).unwrap();
        let k = cam.k;
        let plain = (k[(0, 0)] * 0.5 + k[(0, 2)], k[(1, 1)] * 0.37 + k[(1, 2)]);
        assert!((u - plain.0).hypot(v - plain.1) > 10.0);
    }

    #[test]
    fn pixels_and_depth_give_the_robot_points_they_came_from() {
        let cal = mounted();
        let mut n = 0;
        for (x, y, z) in [
            (420.0, -135.0, 0.0),
            (500.0, -60.0, 12.0),
            (330.0, -250.0, 35.5),
            (610.0, -20.0, 3.0),
        ] {
            let p = Point3::new(x, y, z);
            let Some((u, v)) = cal.pixel_of(&p) else {
                continue;
            };
            let depth = cal.to_camera(&p).z;
            let back = cal.point_at_depth(u, v, depth).unwrap();
            assert!((back - p).norm() < 1e-6, "{p} -> ({u}, {v}) -> {back}");
            n += 1;
        }
        assert_eq!(n, 4);
        // Without depth, a point on the table is found on the table.
        let p = Point3::new(505.0, -90.0, 0.0);
        let (u, v) = cal.pixel_of(&p).unwrap();
        let t = cal.point_on_table(u, v).unwrap();
        assert!((t - p).norm() < 1e-6, "{t}");
        // A raised point seen without depth lands on the table along its ray.
        let q = Point3::new(505.0, -90.0, 30.0);
        let (u, v) = cal.pixel_of(&q).unwrap();
        let t = cal.point_on_table(u, v).unwrap();
        assert!(t.z.abs() < 1e-6 && (t - q).norm() > 30.0);
    }

    #[test]
    fn a_camera_over_a_tilted_table_puts_the_table_at_z_0() {
        let cam = Intrinsics::ideal(320, 240, 310.0, 160.0, 120.0).unwrap();
        let n = Vector3::new(0.05, -0.08, 1.0);
        let cal = Calibration::over_table(cam, n, 480.0).unwrap();
        // The optical axis meets the table at the origin.
        let o = cal.point_on_table(160.0, 120.0).unwrap();
        assert!(o.coords.norm() < 1e-9, "{o}");
        // Every pixel's table point has z = 0, and the camera is above the table.
        for (u, v) in [(0.0, 0.0), (319.0, 5.0), (40.0, 230.0)] {
            let p = cal.point_on_table(u, v).unwrap();
            assert!(p.z.abs() < 1e-9);
            let d = cal.to_camera(&p).z;
            assert!((cal.point_at_depth(u, v, d).unwrap() - p).norm() < 1e-9);
        }
        assert!(cal.to_robot(&Point3::origin()).z > 470.0);
        // Straight down: x is the image's right, y its up.
        let flat = Calibration::over_table(cam_320(), Vector3::z(), 500.0).unwrap();
        let right = flat.point_on_table(200.0, 120.0).unwrap();
        let up = flat.point_on_table(160.0, 80.0).unwrap();
        assert!(right.x > 0.0 && right.y.abs() < 1e-9 && up.y > 0.0 && up.x.abs() < 1e-9);
        assert!(flat.check_size(320, 240).is_ok());
        let e = flat.check_size(640, 480).unwrap_err();
        assert!(
            e.0.contains("for 320x240 images but the camera gives 640x480"),
            "{e}"
        );
    }

    fn cam_320() -> Intrinsics {
        Intrinsics::ideal(320, 240, 310.0, 160.0, 120.0).unwrap()
    }

    #[test]
    fn bad_transforms_are_refused_in_one_sentence() {
        let mut singular = Matrix4::identity();
        singular[(2, 2)] = 0.0;
        let e = Calibration::new(lens(), singular, Plane::z0()).unwrap_err();
        assert!(e.0.contains("not invertible"), "{e}");
        let mut scaled = Matrix4::identity();
        scaled[(0, 0)] = 1000.0;
        let e = Calibration::new(lens(), scaled, Plane::z0()).unwrap_err();
        assert!(e.0.contains("not a rotation"), "{e}");
        let mut mirrored = Matrix4::identity();
        mirrored[(1, 1)] = -1.0;
        assert!(Calibration::new(lens(), mirrored, Plane::z0()).is_err());
        let mut projective = Matrix4::identity();
        projective[(3, 0)] = 0.1;
        let e = Calibration::new(lens(), projective, Plane::z0()).unwrap_err();
        assert!(e.0.contains("0 0 0 1"), "{e}");
        assert!(Plane::new([0.0, 0.0, 0.0, 1.0]).is_err());
        let bad_k = Matrix3::new(600.0, 0.0, 320.0, 0.0, -600.0, 240.0, 0.0, 0.0, 1.0);
        assert!(Intrinsics::new(640, 480, bad_k, [0.0; 5]).is_err());
    }

    #[test]
    fn median_depth_ignores_missing_readings() {
        assert_eq!(median_depth([0, 0, 0]), None);
        assert_eq!(median_depth([0, 500, 0, 502, 900]), Some(502.0));
        assert_eq!(median_depth([0, 500, 504, 0]), Some(502.0));
        assert_eq!(median_depth([7]), Some(7.0));
    }
}
