//! Named pinhole cameras: the original environment's front and side views (push-envs spec §7).
//!
//! A [`Camera`] is a right-handed look-at camera with a vertical field of view. Its
//! [`Camera::view_proj`] matrix maps world points to wgpu clip space (depth range 0..1, near
//! plane [`NEAR`], far plane [`FAR`]); [`Camera::project`] maps a world point to continuous
//! pixel coordinates of a square image, the same convention as the rendered images: column 0
//! on the left, row 0 at the top, the centre of pixel `(c, r)` at `(c + 0.5, r + 0.5)`.
//!
//! | view | eye | look-at | image right |
//! |---|---|---|---|
//! | front (0) | (0.8, 0, 1.8) | (0.12, 0, 1.025) | +y (robot at the top) |
//! | side (1) | (0, −0.8, 1.65) | (0, −0.12, 1.025) | +x (robot on the left) |
//!
//! Both use up = +z and a 35° field of view (square images, so horizontal = vertical).

use glam::{Mat4, Vec3, Vec4Swizzles};
use serde::{Deserialize, Serialize};

/// Near clip plane, metres. IsaacGym's default is not in the source; 1 cm is far in front of
/// anything the cameras see (the closest table point is ~0.7 m away).
pub const NEAR: f32 = 0.01;
/// Far clip plane, metres.
pub const FAR: f32 = 10.0;
/// Vertical field of view of the paper's cameras, degrees.
pub const PAPER_FOV_Y_DEG: f32 = 35.0;

/// A look-at pinhole camera.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Camera {
    /// Short name used in file names and logs (`front`, `side`).
    pub name: String,
    /// Camera position, metres, world frame.
    pub eye: Vec3,
    /// Point the optical axis passes through, metres, world frame.
    pub target: Vec3,
    /// Up direction (need not be orthogonal to the optical axis, must not be parallel to it).
    pub up: Vec3,
    /// Vertical field of view, degrees.
    pub fov_y_deg: f32,
}

impl Camera {
    /// The original's view 0: in front of the table, looking back at the robot.
    pub fn front() -> Self {
        Self {
            name: "front".to_owned(),
            eye: Vec3::new(0.8, 0.0, 1.8),
            target: Vec3::new(0.12, 0.0, 1.025),
            up: Vec3::Z,
            fov_y_deg: PAPER_FOV_Y_DEG,
        }
    }

    /// The original's view 1: beside the table (−y), the robot on the left.
    pub fn side() -> Self {
        Self {
            name: "side".to_owned(),
            eye: Vec3::new(0.0, -0.8, 1.65),
            target: Vec3::new(0.0, -0.12, 1.025),
            up: Vec3::Z,
            fov_y_deg: PAPER_FOV_Y_DEG,
        }
    }

    /// The paper's views in the original's order: `[front, side]`.
    pub fn paper_views() -> Vec<Camera> {
        vec![Self::front(), Self::side()]
    }

    /// World → camera (right-handed look-at; the camera looks down its −z).
    pub fn view(&self) -> Mat4 {
        glam::camera::rh::view::look_at_mat4(self.eye, self.target, self.up.normalize())
    }

    /// World → wgpu clip space for an image of the given width / height ratio
    /// (depth 0 at [`NEAR`], 1 at [`FAR`]).
    pub fn view_proj(&self, aspect: f32) -> Mat4 {
        // wgpu's NDC is DirectX's: y up, depth 0..1.
        glam::camera::rh::proj::directx::perspective(self.fov_y_deg.to_radians(), aspect, NEAR, FAR)
            * self.view()
    }

    /// Pixel coordinates `(col, row)` of a world point in a square `resolution`² image, or
    /// `None` when the point is not in the view frustum (behind the camera, outside the image,
    /// nearer than [`NEAR`] or beyond [`FAR`]).
    pub fn project(&self, p: Vec3, resolution: u32) -> Option<(f32, f32)> {
        let clip = self.view_proj(1.0) * p.extend(1.0);
        if clip.w <= 0.0 {
            return None;
        }
        let ndc = clip.xyz() / clip.w;
        let inside = ndc.x.abs() <= 1.0 && ndc.y.abs() <= 1.0 && (0.0..=1.0).contains(&ndc.z);
        if !inside {
            return None;
        }
        let r = resolution as f32;
        Some(((ndc.x + 1.0) * 0.5 * r, (1.0 - ndc.y) * 0.5 * r))
    }

    /// Checks the camera is usable: finite fields, eye ≠ target, up not parallel to the view
    /// direction, field of view in (0°, 180°).
    pub fn validate(&self) -> Result<(), String> {
        let finite = self.eye.is_finite()
            && self.target.is_finite()
            && self.up.is_finite()
            && self.fov_y_deg.is_finite();
        if !finite {
            return Err(format!("camera `{}` has a non-finite field: {self:?}", self.name));
        }
        let forward = self.target - self.eye;
        if forward.length() < 1e-6 {
            return Err(format!("camera `{}`: eye and target coincide at {}", self.name, self.eye));
        }
        if forward.normalize().cross(self.up.normalize_or_zero()).length() < 1e-6 {
            return Err(format!(
                "camera `{}`: up {} is zero or parallel to the view direction {forward}",
                self.name, self.up
            ));
        }
        if !(self.fov_y_deg > 0.0 && self.fov_y_deg < 180.0) {
            return Err(format!(
                "camera `{}`: fov_y_deg must be in (0, 180), got {}",
                self.name, self.fov_y_deg
            ));
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const R: u32 = 128;

    fn px(cam: &Camera, p: Vec3) -> (f32, f32) {
        cam.project(p, R).unwrap_or_else(|| panic!("{p} not visible from {}", cam.name))
    }

    #[test]
    fn target_projects_to_the_image_centre() {
        for cam in Camera::paper_views() {
            let (c, r) = px(&cam, cam.target);
            assert!((c - 64.0).abs() < 1e-3 && (r - 64.0).abs() < 1e-3, "{}: ({c}, {r})", cam.name);
        }
    }

    #[test]
    fn front_view_robot_at_top_and_plus_y_right() {
        let cam = Camera::front();
        // The robot base (−0.46, 0, 0.945) is beyond the table: above the table centre in the image.
        let (_, robot_row) = px(&cam, Vec3::new(-0.25, 0.0, 1.025));
        let (_, near_row) = px(&cam, Vec3::new(0.2, 0.0, 1.025));
        assert!(
            robot_row < near_row - 10.0,
            "robot side row {robot_row}, near side row {near_row}"
        );
        let (left, _) = px(&cam, Vec3::new(0.0, -0.2, 1.025));
        let (right, _) = px(&cam, Vec3::new(0.0, 0.2, 1.025));
        assert!(right > left + 10.0, "+y col {right}, −y col {left}");
        // Symmetric about the image's vertical centre line (the camera sits in the y = 0 plane).
        assert!(((left + right) * 0.5 - 64.0).abs() < 1e-3);
    }

    #[test]
    fn side_view_robot_left_and_plus_x_right() {
        let cam = Camera::side();
        let (robot_col, _) = px(&cam, Vec3::new(-0.25, 0.0, 1.025));
        let (far_col, _) = px(&cam, Vec3::new(0.25, 0.0, 1.025));
        assert!(robot_col < 64.0 && far_col > 64.0, "robot col {robot_col}, +x col {far_col}");
        // Far side of the table (+y) is higher up in the image than the near side (−y).
        let (_, far_row) = px(&cam, Vec3::new(0.0, 0.25, 1.025));
        let (_, near_row) = px(&cam, Vec3::new(0.0, -0.25, 1.025));
        assert!(far_row < near_row, "far row {far_row}, near row {near_row}");
    }

    #[test]
    fn focal_length_matches_the_spec_intrinsics() {
        // fx = 64 / tan(17.5°) = 202.98 px: a point 1 m off-axis at 1 m depth lands fx px away.
        let cam = Camera::front();
        let forward = (cam.target - cam.eye).normalize();
        let right = forward.cross(Vec3::Z).normalize();
        let p = cam.eye + forward * 2.0 + right * 0.2;
        let (c, r) = px(&cam, p);
        let fx = 64.0 / 17.5f32.to_radians().tan();
        assert!((c - (64.0 + fx * 0.1)).abs() < 1e-2, "col {c}");
        assert!((r - 64.0).abs() < 1e-2, "row {r}");
    }

    #[test]
    fn points_behind_or_outside_are_not_projected() {
        let cam = Camera::front();
        assert_eq!(cam.project(cam.eye + (cam.eye - cam.target), R), None);
        assert_eq!(cam.project(Vec3::new(0.0, 5.0, 1.025), R), None);
    }

    #[test]
    fn validate_rejects_degenerate_cameras() {
        assert!(Camera::front().validate().is_ok());
        let mut c = Camera::front();
        c.up = (c.target - c.eye).normalize();
        assert!(c.validate().is_err());
        let mut c = Camera::side();
        c.fov_y_deg = f32::NAN;
        assert!(c.validate().is_err());
        let mut c = Camera::side();
        c.target = c.eye;
        assert!(c.validate().is_err());
    }
}
