//! Scene geometry, colours and workspace of the ECRL PushCube / PushT environments
//! (push-envs-spec §1, §2, §4.1, §6). Positions are env-local metres, z up, table centre at (0, 0).

/// Half extents of the table box (metres): 0.5 × 0.6 × 0.05.
pub const TABLE_HALF_EXTENTS: [f32; 3] = [0.25, 0.30, 0.025];
/// Centre of the table box (metres).
pub const TABLE_CENTER: [f32; 3] = [0.0, 0.0, 1.0];
/// Height of the table's top surface (metres).
pub const TABLE_TOP: f32 = 1.025;
/// Half extents of the robot pedestal (metres).
pub const STAND_HALF_EXTENTS: [f32; 3] = [0.1, 0.1, 0.025];
/// Centre of the robot pedestal (metres).
pub const STAND_CENTER: [f32; 3] = [-0.51, 0.0, 0.92];

/// Cube edge length (metres).
pub const CUBE_SIZE: f32 = 0.035;
/// Initial height of every object's origin: table top + cube half size (metres).
pub const OBJECT_SPAWN_Z: f32 = TABLE_TOP + CUBE_SIZE / 2.0;
/// Density of every object (kg/m³), IsaacGym's default: a cube weighs ≈ 0.0429 kg, a T ≈ 0.117 kg.
pub const OBJECT_DENSITY: f32 = 1000.0;

/// T-block height (metres).
pub const T_HEIGHT: f32 = 0.03;
/// The five boxes of the T-block (`t_block.urdf`): (centre in the body frame, half extents).
/// The body origin is the bar centre; at yaw 0 the stem points along +x.
pub const T_BOXES: [([f32; 3], [f32; 3]); 5] = [
    ([0.0, 0.0, 0.0], [0.015, 0.015, 0.015]),
    ([0.0, 0.03, 0.0], [0.015, 0.015, 0.015]),
    ([0.0, -0.03, 0.0], [0.015, 0.015, 0.015]),
    ([0.03, 0.0, 0.0], [0.015, 0.01, 0.015]),
    ([0.06, 0.0, 0.0], [0.015, 0.01, 0.015]),
];

/// Object sampling region: x ∈ [−0.15, 0.15], y ∈ [−0.20, 0.20] (table half sizes minus 0.1).
pub const SAMPLE_X: [f64; 2] = [-0.15, 0.15];
pub const SAMPLE_Y: [f64; 2] = [-0.20, 0.20];
/// Minimum xy distance between sampled cubes, and between a cube and the default EE: 2·size·√2/2.
pub const CUBE_MIN_SEPARATION: f64 = 2.0 * 0.035 * std::f64::consts::SQRT_2 / 2.0;
/// Minimum xy distance for T-blocks (EC-Diffuser's factor 4): 4·size·√2/2.
pub const T_MIN_SEPARATION: f64 = 4.0 * 0.035 * std::f64::consts::SQRT_2 / 2.0;
/// Rejection-sampling rounds per object before giving up.
pub const SAMPLE_ROUNDS: usize = 10_000;

/// Lower corner of the box the end-effector target is clamped to (`pos_limits`).
pub const EE_LIMITS_LO: [f64; 3] = [-0.2675, -0.3175, 1.045];
/// Upper corner of the box the end-effector target is clamped to.
pub const EE_LIMITS_HI: [f64; 3] = [0.2675, 0.3175, 1.060];

/// The object colour palette (`object_colors`), RGB in [0, 1]. Object j gets `PALETTE[j % num_colors]`.
pub const PALETTE: [[f32; 3]; 9] = [
    [0.6, 0.1, 0.0],    // red
    [0.0, 0.6, 0.1],    // green
    [0.0, 0.1, 0.8],    // blue
    [0.7, 0.7, 0.0],    // yellow
    [0.5, 0.0, 0.5],    // purple
    [0.0, 0.9, 0.9],    // cyan
    [1.0, 0.4, 0.7],    // pink
    [0.55, 0.27, 0.07], // brown
    [1.0, 0.55, 0.0],   // orange
];
/// Names of the palette colours.
pub const PALETTE_NAMES: [&str; 9] =
    ["red", "green", "blue", "yellow", "purple", "cyan", "pink", "brown", "orange"];
/// The random-colour mode draws from the first 6 colours.
pub const RAND_COLOR_POOL: usize = 6;

/// Per-object success threshold for cubes (metres, xy).
pub const CUBE_SUCCESS_DIST: f64 = 0.04;
/// Per-object success threshold for T-blocks (radians).
pub const T_SUCCESS_ORI: f64 = 0.3;

/// A goal layout is redrawn if pulling the arm back moved an object farther than this (metres).
pub const GOAL_SETTLE_TOLERANCE: f64 = 0.005;
