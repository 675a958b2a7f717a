//! A physics-independent scene description: what the renderer draws.
//!
//! Environments fill a [`Scene`] every step; `ec-render` turns a batch of scenes into images.
//! Everything is a box (an oriented cuboid with a colour): cubes, T-blocks (five boxes), the
//! table and ground, the Panda's links and closed gripper, and other primitive objects (stars as
//! crossed boxes, elongated boxes) for the unseen-object tests of the paper.

use serde::{Deserialize, Serialize};

/// Linear RGB in [0, 1].
pub type Rgb = [f32; 3];

/// One oriented box.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct SceneBox {
    /// Centre, metres (world frame, z up).
    pub center: [f32; 3],
    /// Orientation quaternion (x, y, z, w).
    pub rotation: [f32; 4],
    /// Half extents along the box's own axes, metres.
    pub half_extents: [f32; 3],
    /// Albedo.
    pub color: Rgb,
}

/// Everything visible in one environment at one instant.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct Scene {
    pub boxes: Vec<SceneBox>,
}

impl SceneBox {
    /// A box standing on a surface at height `floor`, turned by `yaw` about +z.
    pub fn standing(
        xy: [f32; 2],
        floor: f32,
        yaw: f32,
        half_extents: [f32; 3],
        color: Rgb,
    ) -> Self {
        let (s, c) = (yaw / 2.0).sin_cos();
        Self {
            center: [xy[0], xy[1], floor + half_extents[2]],
            rotation: [0.0, 0.0, s, c],
            half_extents,
            color,
        }
    }
}

/// An elongated box (a bar `length` long, `width` wide and `height` tall) lying on a surface at
/// height `floor`: one of the paper's unseen-object shapes.
pub fn elongated_box(
    xy: [f32; 2],
    floor: f32,
    yaw: f32,
    [length, width, height]: [f32; 3],
    color: Rgb,
) -> Vec<SceneBox> {
    vec![SceneBox::standing(xy, floor, yaw, [length / 2.0, width / 2.0, height / 2.0], color)]
}

/// A star with `points` arms (≥ 2) of tip-to-tip span `span`, made of `points / 2` crossed bars
/// (rounded up), lying on a surface at height `floor`: the paper's other unseen-object shape.
pub fn star(
    xy: [f32; 2],
    floor: f32,
    yaw: f32,
    points: usize,
    [span, width, height]: [f32; 3],
    color: Rgb,
) -> Vec<SceneBox> {
    let bars = points.max(2).div_ceil(2);
    (0..bars)
        .map(|k| {
            let a = yaw + std::f32::consts::PI * k as f32 / bars as f32;
            SceneBox::standing(xy, floor, a, [span / 2.0, width / 2.0, height / 2.0], color)
        })
        .collect()
}

/// Renders batches of scenes into images; implemented by `ec-render`.
pub trait SceneRenderer {
    /// Number of camera views per scene.
    fn num_views(&self) -> usize;
    /// Image side in pixels (images are square).
    fn resolution(&self) -> u32;
    /// Names of the views, in order (e.g. "front", "side").
    fn view_names(&self) -> Vec<String> {
        (0..self.num_views()).map(|i| format!("view{i}")).collect()
    }
    /// Renders every scene from every view: `[scenes, views, 3, R, R]` u8, row-major (the
    /// original's `image_buf` layout), views in camera order.
    fn render(&mut self, scenes: &[Scene]) -> Result<Vec<u8>, String>;
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn standing_boxes_rest_on_the_floor_and_turn_about_z() {
        let b = SceneBox::standing(
            [0.1, 0.2],
            1.0,
            std::f32::consts::FRAC_PI_2,
            [0.05, 0.01, 0.02],
            [1.0; 3],
        );
        assert!((b.center[2] - 1.02).abs() < 1e-6);
        let [x, y, z, w] = b.rotation;
        assert!(x == 0.0 && y == 0.0 && (z - w).abs() < 1e-6, "90° about z: {:?}", b.rotation);
    }

    #[test]
    fn stars_are_crossed_bars() {
        let s = star([0.0, 0.0], 1.0, 0.0, 6, [0.06, 0.015, 0.03], [1.0, 0.0, 0.0]);
        assert_eq!(s.len(), 3);
        // Bars at 0°, 60°, 120°: the quaternions' z components are sin(a/2).
        let zs: Vec<f32> = s.iter().map(|b| b.rotation[2]).collect();
        for (z, a) in zs.iter().zip([0.0f32, 60.0, 120.0]) {
            assert!((z - (a.to_radians() / 2.0).sin()).abs() < 1e-6);
        }
        assert_eq!(
            elongated_box([0.0, 0.0], 1.0, 0.0, [0.1, 0.02, 0.03], [0.0; 3])[0].half_extents,
            [0.05, 0.01, 0.015]
        );
    }
}
