//! Minimal 3-D geometry for the tray and camera frames: vectors and rigid transforms.

use std::ops::{Add, Mul, Sub};

use serde::{Deserialize, Serialize};

/// A point or direction; in TOML an array `[x, y, z]`.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
#[serde(from = "[f64; 3]", into = "[f64; 3]")]
pub struct Vec3 {
    pub x: f64,
    pub y: f64,
    pub z: f64,
}

impl From<[f64; 3]> for Vec3 {
    fn from([x, y, z]: [f64; 3]) -> Self {
        Self { x, y, z }
    }
}

impl From<Vec3> for [f64; 3] {
    fn from(v: Vec3) -> Self {
        [v.x, v.y, v.z]
    }
}

impl Vec3 {
    pub const fn new(x: f64, y: f64, z: f64) -> Self {
        Self { x, y, z }
    }

    pub fn dot(self, other: Self) -> f64 {
        self.x * other.x + self.y * other.y + self.z * other.z
    }

    pub fn cross(self, o: Self) -> Self {
        Self::new(
            self.y * o.z - self.z * o.y,
            self.z * o.x - self.x * o.z,
            self.x * o.y - self.y * o.x,
        )
    }

    pub fn norm(self) -> f64 {
        self.dot(self).sqrt()
    }

    pub fn normalized(self) -> Self {
        self * (1.0 / self.norm())
    }
}

impl Add for Vec3 {
    type Output = Self;
    fn add(self, o: Self) -> Self {
        Self::new(self.x + o.x, self.y + o.y, self.z + o.z)
    }
}

impl Sub for Vec3 {
    type Output = Self;
    fn sub(self, o: Self) -> Self {
        Self::new(self.x - o.x, self.y - o.y, self.z - o.z)
    }
}

impl Mul<f64> for Vec3 {
    type Output = Self;
    fn mul(self, s: f64) -> Self {
        Self::new(self.x * s, self.y * s, self.z * s)
    }
}

/// A rigid transform `b_from_a`: `point_in_b = b_from_a.transform(point_in_a)`.
///
/// `rotation` is row-major; `translation_cm` is where frame a's origin sits in frame b.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Pose {
    pub rotation: [[f64; 3]; 3],
    pub translation_cm: Vec3,
}

impl Pose {
    pub const IDENTITY: Pose = Pose {
        rotation: [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]],
        translation_cm: Vec3::new(0.0, 0.0, 0.0),
    };

    /// `tray_from_camera` for a camera at `eye` looking at `target` (OpenCV axes: x right,
    /// y down, z forward), with `up` pointing up in the image.
    pub fn look_at(eye: Vec3, target: Vec3, up: Vec3) -> Self {
        let z = (target - eye).normalized();
        let x = z.cross(up).normalized();
        let y = z.cross(x);
        // Columns are the camera axes expressed in the tray frame.
        Self {
            rotation: [[x.x, y.x, z.x], [x.y, y.y, z.y], [x.z, y.z, z.z]],
            translation_cm: eye,
        }
    }

    /// Applies the rotation only.
    pub fn rotate(&self, v: Vec3) -> Vec3 {
        let r = &self.rotation;
        Vec3::new(
            r[0][0] * v.x + r[0][1] * v.y + r[0][2] * v.z,
            r[1][0] * v.x + r[1][1] * v.y + r[1][2] * v.z,
            r[2][0] * v.x + r[2][1] * v.y + r[2][2] * v.z,
        )
    }

    pub fn transform(&self, p: Vec3) -> Vec3 {
        self.rotate(p) + self.translation_cm
    }

    pub fn inverse(&self) -> Self {
        let r = &self.rotation;
        let rotation = [
            [r[0][0], r[1][0], r[2][0]],
            [r[0][1], r[1][1], r[2][1]],
            [r[0][2], r[1][2], r[2][2]],
        ];
        let inverse_rotation_only = Pose {
            rotation,
            translation_cm: Vec3::default(),
        };
        let t = inverse_rotation_only.rotate(self.translation_cm);
        Pose {
            rotation,
            translation_cm: t * -1.0,
        }
    }

    /// Checks that the rotation is a proper rotation matrix and the numbers are finite.
    pub fn validate(&self) -> Result<(), String> {
        let r = &self.rotation;
        if r.iter()
            .flatten()
            .chain([
                &self.translation_cm.x,
                &self.translation_cm.y,
                &self.translation_cm.z,
            ])
            .any(|v| !v.is_finite())
        {
            return Err("contains a non-finite number".into());
        }
        for i in 0..3 {
            for j in 0..3 {
                let dot: f64 = (0..3).map(|k| r[k][i] * r[k][j]).sum();
                let expected = if i == j { 1.0 } else { 0.0 };
                if (dot - expected).abs() > 1e-6 {
                    return Err("rotation is not orthonormal".into());
                }
            }
        }
        let det = r[0][0] * (r[1][1] * r[2][2] - r[1][2] * r[2][1])
            - r[0][1] * (r[1][0] * r[2][2] - r[1][2] * r[2][0])
            + r[0][2] * (r[1][0] * r[2][1] - r[1][1] * r[2][0]);
        if det < 0.0 {
            return Err("rotation is a reflection (determinant -1)".into());
        }
        Ok(())
    }

    /// The rotation as a unit quaternion `[x, y, z, w]` (for Foxglove frame transforms).
    pub fn quaternion_xyzw(&self) -> [f64; 4] {
        let m = &self.rotation;
        let trace = m[0][0] + m[1][1] + m[2][2];
        if trace > 0.0 {
            let s = (trace + 1.0).sqrt() * 2.0;
            [
                (m[2][1] - m[1][2]) / s,
                (m[0][2] - m[2][0]) / s,
                (m[1][0] - m[0][1]) / s,
                0.25 * s,
            ]
        } else if m[0][0] > m[1][1] && m[0][0] > m[2][2] {
            let s = (1.0 + m[0][0] - m[1][1] - m[2][2]).sqrt() * 2.0;
            [
                0.25 * s,
                (m[0][1] + m[1][0]) / s,
                (m[0][2] + m[2][0]) / s,
                (m[2][1] - m[1][2]) / s,
            ]
        } else if m[1][1] > m[2][2] {
            let s = (1.0 + m[1][1] - m[0][0] - m[2][2]).sqrt() * 2.0;
            [
                (m[0][1] + m[1][0]) / s,
                0.25 * s,
                (m[1][2] + m[2][1]) / s,
                (m[0][2] - m[2][0]) / s,
            ]
        } else {
            let s = (1.0 + m[2][2] - m[0][0] - m[1][1]).sqrt() * 2.0;
            [
                (m[0][2] + m[2][0]) / s,
                (m[1][2] + m[2][1]) / s,
                0.25 * s,
                (m[1][0] - m[0][1]) / s,
            ]
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn look_at_points_the_optical_axis_at_the_target() {
        let eye = Vec3::new(20.0, -36.0, 80.0);
        let target = Vec3::new(32.0, 24.0, 0.0);
        let tray_from_camera = Pose::look_at(eye, target, Vec3::new(0.0, 0.0, 1.0));
        tray_from_camera.validate().unwrap();
        let camera_from_tray = tray_from_camera.inverse();
        let t = camera_from_tray.transform(target);
        assert!(t.x.abs() < 1e-9 && t.y.abs() < 1e-9 && t.z > 0.0, "{t:?}");
        // Image y points down: a point above the target is at negative y.
        assert!(
            camera_from_tray
                .transform(target + Vec3::new(0.0, 0.0, 5.0))
                .y
                < 0.0
        );
        let back = tray_from_camera.transform(camera_from_tray.transform(Vec3::new(1.0, 2.0, 3.0)));
        assert!((back - Vec3::new(1.0, 2.0, 3.0)).norm() < 1e-9);
    }

    #[test]
    fn reflection_is_invalid() {
        let mut pose = Pose::IDENTITY;
        pose.rotation[0][0] = -1.0;
        assert!(pose.validate().unwrap_err().contains("reflection"));
    }
}
