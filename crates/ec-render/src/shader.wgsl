// Lit, unshadowed boxes: one unit cube mesh drawn instanced, one instance per scene box.
//
// Shading follows IsaacGym's camera renderer as the push-envs spec (§7, §14) describes it:
// 4 directional lights of intensity 0.4, each with ambient 0.3 (summed: 1.2), so
//   colour = albedo * (1.2 + sum_i 0.4 * max(0, n . l_i)), clamped to [0, 1].

struct View {
    view_proj: mat4x4<f32>,
};

// One entry per camera, selected per atlas tile with a dynamic offset.
@group(0) @binding(0) var<uniform> view: View;

struct VertexIn {
    // Unit cube corner in [-1, 1]^3 and its face's outward normal.
    @location(0) position: vec3<f32>,
    @location(1) normal: vec3<f32>,
    // Per instance.
    @location(2) center: vec3<f32>,
    @location(3) rotation: vec4<f32>, // unit quaternion (x, y, z, w)
    @location(4) half_extents: vec3<f32>,
    @location(5) albedo: vec3<f32>,
};

struct VertexOut {
    @builtin(position) clip: vec4<f32>,
    @location(0) @interpolate(flat, either) color: vec3<f32>,
};

fn rotate(q: vec4<f32>, v: vec3<f32>) -> vec3<f32> {
    let t = 2.0 * cross(q.xyz, v);
    return v + q.w * t + cross(q.xyz, t);
}

// Directions towards the lights, normalised: (+-0.5, +-0.5, 0.55) / |.|.
const LIGHT_XY: f32 = 0.5581563; // 0.5 / sqrt(0.8025)
const LIGHT_Z: f32 = 0.6139719; // 0.55 / sqrt(0.8025)
const LIGHT_INTENSITY: f32 = 0.4;
const AMBIENT_TOTAL: f32 = 1.2; // 4 lights x 0.3

@vertex
fn vs_main(in: VertexIn) -> VertexOut {
    let world = in.center + rotate(in.rotation, in.position * in.half_extents);
    // A non-uniformly scaled box keeps its faces perpendicular to its own axes, so the face
    // normal only needs the rotation.
    let n = rotate(in.rotation, in.normal);
    var diffuse = 0.0;
    diffuse += max(0.0, dot(n, vec3<f32>(LIGHT_XY, LIGHT_XY, LIGHT_Z)));
    diffuse += max(0.0, dot(n, vec3<f32>(LIGHT_XY, -LIGHT_XY, LIGHT_Z)));
    diffuse += max(0.0, dot(n, vec3<f32>(-LIGHT_XY, LIGHT_XY, LIGHT_Z)));
    diffuse += max(0.0, dot(n, vec3<f32>(-LIGHT_XY, -LIGHT_XY, LIGHT_Z)));
    var out: VertexOut;
    out.clip = view.view_proj * vec4<f32>(world, 1.0);
    // Flat faces: the lighting is constant over a face, so it is computed per vertex and the
    // fragment stage only writes it.
    out.color = clamp(in.albedo * (AMBIENT_TOTAL + LIGHT_INTENSITY * diffuse), vec3<f32>(0.0), vec3<f32>(1.0));
    return out;
}

@fragment
fn fs_main(in: VertexOut) -> @location(0) vec4<f32> {
    return vec4<f32>(in.color, 1.0);
}
