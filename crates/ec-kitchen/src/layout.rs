//! The kitchen's geometry: every fixed box, every articulated object's joint and its boxes,
//! the kettle, the burners, and the colours. Metres, world frame (z up, floor at z = 0).
//!
//! The robot stands at the origin facing **+x** (the counter runs along y in front of it; +y is
//! the robot's left). The original's kitchen has the robot facing +y; our layout is the same
//! scene turned by −90° about z (see the deviations table in `docs/ARCHITECTURE.md`).
//!
//! | object | where (centre / hinge) | joint | range | original |
//! |---|---|---|---|---|
//! | counter | x ∈ [0.30, 1.00], y ∈ [−0.80, 0.90], top at 0.90 | fixed | | |
//! | 4 burner knobs | (0.35, −0.40 / −0.31 / −0.22 / −0.13), top of the counter | revolute about +z | [−1.57, 0] | `knob_Joint_1..4` |
//! | light switch | lever on a panel, hinge (0.553, −0.40, 1.03) | revolute about +x | [−0.7, 0] | `lightswitch` |
//! | slide cabinet | door in front of the upper-right cabinet | prismatic along +y | [0, 0.44] | `slidedoor_joint` |
//! | hinge cabinet | two doors of the upper-left cabinet, hinges at y = 0.815 / 0.125 | revolute about +z | [−1.57, 0] / [0, 1.57] | `leftdoorhinge` / `rightdoorhinge` |
//! | microwave | door hinged at its left edge (0.507, 0.82) | revolute about +z | [−2.094, 0] | `micro0joint` |
//! | kettle | free body, on the front-left burner | free | | `kettle` |
//!
//! Every collider is a box (the renderer draws boxes), and every box the renderer draws is a
//! collider, except the purely visual ones (burner flames, the lamp), which collide with nothing.

use glam::Vec3;

/// Linear RGB albedo.
pub type Rgb = [f32; 3];

/// Robot base (link0) position; the base is not rotated, so the robot faces +x.
pub const ROBOT_BASE: Vec3 = Vec3::new(0.0, 0.0, 0.80);
/// Robot pedestal (the robot stands on it): centre and half extents.
pub const PEDESTAL: ([f32; 3], [f32; 3]) = ([-0.02, 0.0, 0.40], [0.14, 0.14, 0.40]);

/// Height of the counter top.
pub const COUNTER_TOP: f32 = 0.90;
/// Counter: centre and half extents.
pub const COUNTER: ([f32; 3], [f32; 3]) = ([0.65, 0.05, 0.45], [0.35, 0.85, 0.45]);
/// Back wall behind the counter.
pub const WALL: ([f32; 3], [f32; 3]) = ([1.02, 0.05, 1.45], [0.02, 0.85, 0.55]);
/// Floor slab, top at z = 0.
pub const FLOOR: ([f32; 3], [f32; 3]) = ([0.3, 0.0, -0.05], [2.0, 2.0, 0.05]);
/// The cooktop plate on the counter.
pub const COOKTOP: ([f32; 3], [f32; 3]) = ([0.63, -0.10, 0.9025], [0.21, 0.30, 0.0025]);

/// Burner grates (x, y); order: bottom-right, bottom-left, top-right, top-left (the original's
/// knob order 1..4). "Bottom" is the front row (near the robot), "top" the back row.
pub const BURNERS: [[f32; 2]; 4] = [[0.52, -0.24], [0.52, 0.04], [0.74, -0.24], [0.74, 0.04]];
/// Burner grate half extents; grates stand on the cooktop.
pub const BURNER_HALF: [f32; 3] = [0.07, 0.07, 0.006];
/// Height of the grate tops (where the kettle rests).
pub const BURNER_TOP: f32 = 0.917;

/// Knob joint positions (x, y); the joint axis is +z through this point, at the counter top.
pub const KNOBS: [[f32; 2]; 4] = [[0.35, -0.40], [0.35, -0.31], [0.35, -0.22], [0.35, -0.13]];
/// The knob's disc: centre height above the counter and half extents.
pub const KNOB_DISC: (f32, [f32; 3]) = (0.006, [0.018, 0.018, 0.006]);
/// The knob's bar (the part the fingers grip): centre height above the counter, half extents;
/// its long side is along x at angle 0.
pub const KNOB_BAR: (f32, [f32; 3]) = (0.024, [0.024, 0.007, 0.012]);
/// Fixed ring around each knob (shows the knob's zero mark): half extents, on the counter.
pub const KNOB_RING_HALF: [f32; 3] = [0.028, 0.028, 0.0015];

/// Light-switch panel (fixed).
pub const SWITCH_PANEL: ([f32; 3], [f32; 3]) = ([0.60, -0.40, 1.015], [0.03, 0.06, 0.115]);
/// Light-switch hinge (axis +x through this point).
pub const SWITCH_HINGE: Vec3 = Vec3::new(0.553, -0.40, 1.03);
/// The lever in the hinge frame: centre and half extents (it points up at angle 0).
pub const SWITCH_LEVER: ([f32; 3], [f32; 3]) = ([0.0, 0.0, 0.045], [0.015, 0.007, 0.045]);
/// The lamp on the wall above the switch (visual only): lit when the switch is on.
pub const LAMP: ([f32; 3], [f32; 3]) = ([0.985, -0.40, 1.18], [0.012, 0.10, 0.03]);

/// Upper-right cabinet carcass (behind the sliding door).
pub const SLIDE_CABINET: ([f32; 3], [f32; 3]) = ([0.85, -0.40, 1.45], [0.15, 0.33, 0.20]);
/// Sliding door centre at joint position 0 and half extents; it slides along +y.
pub const SLIDE_DOOR: ([f32; 3], [f32; 3]) = ([0.682, -0.56, 1.45], [0.01, 0.15, 0.19]);
/// The sliding door's handle in the door frame (a vertical bar standing off the door).
pub const SLIDE_HANDLE: ([f32; 3], [f32; 3]) = ([-0.042, 0.12, -0.08], [0.008, 0.008, 0.07]);

/// Upper-left cabinet carcass (behind the two hinged doors).
pub const HINGE_CABINET: ([f32; 3], [f32; 3]) = ([0.85, 0.47, 1.45], [0.15, 0.35, 0.20]);
/// Hinge positions (x, y) of the left door (outer edge, y = 0.815) and the right door
/// (y = 0.125); axes +z.
pub const HINGE_LEFT: [f32; 2] = [0.687, 0.815];
pub const HINGE_RIGHT: [f32; 2] = [0.687, 0.125];
/// Door width (hinge to free edge), half thickness, half height, centre height.
pub const HINGE_DOOR: (f32, f32, f32, f32) = (0.34, 0.01, 0.19, 1.45);
/// Handle of a hinged door, in the door frame: distance from the hinge along the door,
/// standoff in front of the door (−x at angle 0), centre height offset, half extents.
pub const HINGE_HANDLE: (f32, f32, f32, [f32; 3]) = (0.30, 0.042, -0.08, [0.008, 0.008, 0.07]);

/// Microwave carcass on the counter.
pub const MICROWAVE: ([f32; 3], [f32; 3]) = ([0.72, 0.57, 1.06], [0.20, 0.25, 0.16]);
/// Microwave door hinge (x, y), axis +z; the door extends along −y from it.
pub const MICRO_HINGE: [f32; 2] = [0.507, 0.82];
/// Microwave door width, half thickness, half height, centre height.
pub const MICRO_DOOR: (f32, f32, f32, f32) = (0.48, 0.01, 0.15, 1.06);
/// Microwave handle in the door frame: distance along the door, standoff, height offset, half
/// extents.
pub const MICRO_HANDLE: (f32, f32, f32, [f32; 3]) = (0.44, 0.042, 0.0, [0.008, 0.008, 0.07]);

/// Kettle boxes in the kettle frame (origin at the centre of its bottom face, spout along +x):
/// body, lid, spout, two handle posts, handle bar (the bar runs along y).
pub const KETTLE_BOXES: [([f32; 3], [f32; 3]); 6] = [
    ([0.0, 0.0, 0.065], [0.075, 0.075, 0.065]),
    ([0.0, 0.0, 0.137], [0.045, 0.045, 0.007]),
    ([0.095, 0.0, 0.085], [0.03, 0.012, 0.012]),
    ([0.0, 0.055, 0.165], [0.011, 0.011, 0.025]),
    ([0.0, -0.055, 0.165], [0.011, 0.011, 0.025]),
    ([0.0, 0.0, 0.198], [0.012, 0.066, 0.010]),
];
/// Height of the handle bar centre above the kettle's bottom.
pub const KETTLE_HANDLE_Z: f32 = 0.198;
/// Kettle mass, kg (an empty 1.7 l kettle).
pub const KETTLE_MASS: f32 = 1.0;

/// Colours (albedos; the renderer's four lights and ambient brighten an upward face about
/// 2.2×, so albedos stay below 0.45 to keep from saturating).
pub mod colors {
    use super::Rgb;
    pub const FLOOR: Rgb = [0.135, 0.126, 0.117];
    pub const COUNTER: Rgb = [0.36, 0.351, 0.324];
    pub const WALL: Rgb = [0.279, 0.297, 0.315];
    pub const PEDESTAL: Rgb = [0.135, 0.135, 0.144];
    pub const COOKTOP: Rgb = [0.054, 0.054, 0.059];
    pub const BURNER_OFF: Rgb = [0.126, 0.126, 0.135];
    pub const BURNER_ON: Rgb = [0.427, 0.09, 0.023];
    pub const KNOB: Rgb = [0.383, 0.383, 0.396];
    pub const KNOB_RING: Rgb = [0.203, 0.203, 0.225];
    pub const SWITCH_PANEL: Rgb = [0.414, 0.414, 0.405];
    pub const SWITCH_LEVER: Rgb = [0.068, 0.158, 0.383];
    pub const LAMP_OFF: Rgb = [0.158, 0.158, 0.135];
    pub const LAMP_ON: Rgb = [0.45, 0.427, 0.203];
    pub const CABINET: Rgb = [0.248, 0.18, 0.113];
    pub const SLIDE_DOOR: Rgb = [0.09, 0.248, 0.158];
    pub const HINGE_DOOR: Rgb = [0.315, 0.234, 0.144];
    pub const HANDLE: Rgb = [0.338, 0.338, 0.351];
    pub const MICROWAVE: Rgb = [0.405, 0.405, 0.414];
    pub const MICRO_DOOR: Rgb = [0.045, 0.045, 0.054];
    pub const KETTLE: Rgb = [0.383, 0.113, 0.09];
    pub const ARM: Rgb = [0.414, 0.414, 0.423];
    pub const HAND: Rgb = [0.113, 0.113, 0.122];
}
