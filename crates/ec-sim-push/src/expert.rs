//! Scripted experts for PushCube and PushT.
//!
//! The original demonstrations come from a trained TD3+HER agent that is not published
//! (push-envs-spec §11); these experts replace it. They read the ground-truth state and push
//! the objects one by one, **in a random order drawn per episode**, so the demonstrations are
//! multi-modal like the paper's. Each step:
//! 1. pick the current object (the first in the episode's order that is not at its goal, or,
//!    with [`ObjectOrder::Nearest`] or [`ObjectOrder::NearestFresh`], the cube nearest to the
//!    end effector; objects knocked away later are revisited);
//! 2. choose a contact: behind the cube on the line to its goal, or, for a T-block, one of
//!    three contacts that turn it the right way (stem side, bar back, bar front), preferring the
//!    one whose push moves the block towards the table centre;
//! 3. if the fingers sit at that contact, push a distance proportional to the remaining error;
//!    otherwise move to a staging point behind the contact along a collision-free path (a
//!    visibility graph around every object, inflated by the finger footprint).
//!
//! Motion is planned in the plane: the end effector's height is confined to a 1.5 cm band.

use crate::config::Task;
use crate::env::{ObjectPose, PushEnv};
use crate::geometry::{CUBE_SIZE, EE_LIMITS_HI, EE_LIMITS_LO, T_BOXES};
use ec_data::metrics::angle_distance;
use glam::DVec2;
use rand::SeedableRng;
use rand::seq::SliceRandom;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

/// Tunable parameters of the experts (metres and radians).
#[derive(Debug, Clone)]
pub struct ExpertParams {
    /// A cube closer than this to its goal is done.
    pub cube_done: f64,
    /// A done cube farther than this from its goal is pushed again.
    pub cube_redo: f64,
    /// A T-block whose yaw error is below this is done.
    pub t_done: f64,
    /// A done T-block whose yaw error exceeds this is turned again.
    pub t_redo: f64,
    /// Largest push per step.
    pub max_push: f64,
    /// Clearance kept between the fingers and objects while travelling.
    pub clearance: f64,
    /// Distance of the staging point behind the contact.
    pub staging: f64,
    /// Lateral tolerance for being "at the contact".
    pub lateral_tol: f64,
    /// Target height of the end effector (inside the 1.045–1.060 band).
    pub height: f64,
    /// How the next object is chosen (PushCube).
    pub order: ObjectOrder,
}

/// How a PushCube expert chooses the next cube once its current one is done.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ObjectOrder {
    /// The next in an order drawn at random per episode (a hidden variable: two episodes
    /// through the same state may go for different cubes).
    #[default]
    Random,
    /// The cube whose staging point is nearest to the end effector, among those whose way to
    /// their goal is clear: a function of the state, as the original's TD3 agent's choice is
    /// (not in the original's data collection, which used that agent). The chosen cube is kept
    /// until it is done.
    Nearest,
    /// As `Nearest`, but chosen afresh at every step unless the fingers are at the current
    /// cube's contact (pushing it), so that the choice does not depend on an earlier state.
    NearestFresh,
}

impl Default for ExpertParams {
    fn default() -> Self {
        Self {
            cube_done: 0.018,
            cube_redo: 0.03,
            t_done: 0.05,
            t_redo: 0.25,
            max_push: 0.05,
            clearance: 0.008,
            staging: 0.035,
            lateral_tol: 0.015,
            height: 1.0525,
            order: ObjectOrder::Random,
        }
    }
}

/// An oriented rectangle in the plane: an obstacle or part of one.
#[derive(Debug, Clone, Copy)]
struct Rect {
    center: DVec2,
    /// unit x axis of the rectangle
    axis: DVec2,
    half: DVec2,
}

impl Rect {
    fn to_local(self, p: DVec2) -> DVec2 {
        let d = p - self.center;
        DVec2::new(d.dot(self.axis), d.dot(self.axis.perp()))
    }

    fn to_world(self, l: DVec2) -> DVec2 {
        self.center + self.axis * l.x + self.axis.perp() * l.y
    }

    /// Unit direction leaving the rectangle from `p`: from its nearest point, or through the
    /// nearest face when `p` is inside.
    fn away_from(self, p: DVec2) -> DVec2 {
        let l = self.to_local(p);
        let q = l.abs() - self.half;
        let local = if q.x > 0.0 || q.y > 0.0 {
            l - l.clamp(-self.half, self.half)
        } else if q.x > q.y {
            DVec2::new(l.x.signum(), 0.0)
        } else {
            DVec2::new(0.0, l.y.signum())
        };
        (self.axis * local.x + self.axis.perp() * local.y).normalize_or_zero()
    }

    /// Distance from a point to the rectangle (0 inside).
    fn dist_point(&self, p: DVec2) -> f64 {
        let l = self.to_local(p);
        let q = (l.abs() - self.half).max(DVec2::ZERO);
        q.length()
    }

    /// Distance from segment ab to the rectangle (0 if they intersect).
    fn dist_segment(&self, a: DVec2, b: DVec2) -> f64 {
        let la = self.to_local(a);
        let lb = self.to_local(b);
        if segment_hits_box(la, lb, self.half) {
            return 0.0;
        }
        let mut d = self.dist_point(a).min(self.dist_point(b));
        for sx in [-1.0, 1.0] {
            for sy in [-1.0, 1.0] {
                let c = DVec2::new(sx * self.half.x, sy * self.half.y);
                d = d.min(point_segment_dist(c, la, lb));
            }
        }
        d
    }
}

fn point_segment_dist(p: DVec2, a: DVec2, b: DVec2) -> f64 {
    let ab = b - a;
    let len2 = ab.length_squared();
    let t = if len2 > 0.0 { ((p - a).dot(ab) / len2).clamp(0.0, 1.0) } else { 0.0 };
    (a + ab * t - p).length()
}

/// Liang–Barsky: does segment ab (box-local) meet the axis-aligned box [−half, half]?
fn segment_hits_box(a: DVec2, b: DVec2, half: DVec2) -> bool {
    let d = b - a;
    let (mut t0, mut t1) = (0.0f64, 1.0f64);
    for (p, q) in
        [(-d.x, a.x + half.x), (d.x, half.x - a.x), (-d.y, a.y + half.y), (d.y, half.y - a.y)]
    {
        if p == 0.0 {
            if q < 0.0 {
                return false;
            }
        } else {
            let r = q / p;
            if p < 0.0 {
                t0 = t0.max(r);
            } else {
                t1 = t1.min(r);
            }
            if t0 > t1 {
                return false;
            }
        }
    }
    true
}

fn xy(p: &ObjectPose) -> DVec2 {
    DVec2::new(p.pos[0], p.pos[1])
}

fn wrap(a: f64) -> f64 {
    let t = std::f64::consts::TAU;
    let r = (a + std::f64::consts::PI).rem_euclid(t) - std::f64::consts::PI;
    if r <= -std::f64::consts::PI { r + t } else { r }
}

/// Steps in which no object moves that count as a livelock of the planner.
const LIVELOCK_STEPS: usize = 8;

/// Distance of the stem tip from the T-block origin (metres).
const STEM_TIP: f64 = 0.075;
/// How much of the stem the fingers overlap when turning a T-block (metres).
const TIP_OVERLAP: f64 = 0.012;

/// The centre of mass of a T-block (1.38 cm along the stem from the bar centre).
fn t_com(t: &ObjectPose) -> DVec2 {
    xy(t) + DVec2::new(t.yaw.cos(), t.yaw.sin()) * 0.0138
}

/// The rectangles that make up object `pose` of `task`.
fn object_rects(task: Task, pose: &ObjectPose) -> Vec<Rect> {
    let c = xy(pose);
    let axis = DVec2::new(pose.yaw.cos(), pose.yaw.sin());
    match task {
        Task::PushCube => {
            vec![Rect { center: c, axis, half: DVec2::splat(CUBE_SIZE as f64 / 2.0) }]
        }
        Task::PushT => {
            // Bar (three cubes) and stem (two boxes) as two rectangles.
            let bar = Rect { center: c, axis, half: DVec2::new(0.015, 0.045) };
            let stem_c = DVec2::new((T_BOXES[3].0[0] + T_BOXES[4].0[0]) as f64 / 2.0, 0.0);
            let stem = Rect { center: c, axis, half: DVec2::new(0.03, 0.01) };
            let stem = Rect { center: stem.to_world(stem_c), ..stem };
            vec![bar, stem]
        }
    }
}

/// The scripted expert of one environment.
pub struct Expert {
    params: ExpertParams,
    order: Vec<usize>,
    done: Vec<bool>,
    current: Option<usize>,
    /// Which T contact is in use (index into the candidates), kept while it stays valid.
    t_contact: Option<usize>,
    /// A T-block near the table edge is first pushed back towards the centre.
    recentering: bool,
    /// Object poses at the last step where any object moved, and how many steps ago that was:
    /// a planner that moves nothing for long is in a livelock (e.g. wedged between objects).
    last_poses: Vec<ObjectPose>,
    idle_steps: usize,
    /// [`ObjectOrder::Nearest`] and [`ObjectOrder::NearestFresh`]: the cube given up in a
    /// livelock, passed over until some cube is done.
    deferred: Option<usize>,
    /// Finger footprint half extents in world xy (axis-aligned, the orientation is held).
    pusher_half: DVec2,
}

/// One way to push an object: where the finger centre sits and the push direction (world).
#[derive(Debug, Clone, Copy)]
struct Contact {
    at: DVec2,
    dir: DVec2,
}

impl Expert {
    /// A new expert for the episode currently loaded in `env`; `seed` draws the object order.
    pub fn new(env: &PushEnv, seed: u64, params: ExpertParams) -> Self {
        let n = env.config().num_objects;
        let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0x4558_5045_5254);
        let mut order: Vec<usize> = (0..n).collect();
        order.shuffle(&mut rng);
        let f = env.pusher_footprint();
        Self {
            params,
            order,
            done: vec![false; n],
            current: None,
            t_contact: None,
            recentering: false,
            last_poses: env.object_poses(),
            idle_steps: 0,
            deferred: None,
            pusher_half: DVec2::new(f[0], f[1]),
        }
    }

    /// The object being pushed now, if any.
    pub fn current(&self) -> Option<usize> {
        self.current
    }

    /// The order in which this episode's objects are pushed.
    pub fn order(&self) -> &[usize] {
        &self.order
    }

    /// The pusher's extent from its centre along unit direction `d` (support of the footprint).
    fn support(&self, d: DVec2) -> f64 {
        d.x.abs() * self.pusher_half.x + d.y.abs() * self.pusher_half.y
    }

    fn inflation(&self) -> f64 {
        self.pusher_half.length() + self.params.clearance
    }

    /// The action for the current state of `env`.
    pub fn act(&mut self, env: &PushEnv) -> [f32; 3] {
        let task = env.config().task;
        let poses = env.object_poses();
        let err: Vec<f64> = (0..poses.len())
            .map(|j| {
                let g = env.goal_pose(j);
                match task {
                    Task::PushCube => (xy(&poses[j]) - xy(&g)).length(),
                    Task::PushT => angle_distance(poses[j].yaw, g.yaw),
                }
            })
            .collect();
        let moved = poses
            .iter()
            .zip(&self.last_poses)
            .any(|(a, b)| (xy(a) - xy(b)).length() > 0.003 || angle_distance(a.yaw, b.yaw) > 0.02);
        if moved {
            self.last_poses = poses.clone();
            self.idle_steps = 0;
        } else {
            self.idle_steps += 1;
        }
        if self.idle_steps > LIVELOCK_STEPS
            && let Some(c) = self.current
        {
            // Nothing has moved for a while: give up on this object for now (it goes to the
            // back of the order) and try the next one.
            self.order.retain(|&j| j != c);
            self.order.push(c);
            self.deferred = Some(c);
            self.current = None;
            self.t_contact = None;
            self.recentering = false;
            self.idle_steps = 0;
        }
        let (done_tol, redo_tol) = match task {
            Task::PushCube => (self.params.cube_done, self.params.cube_redo),
            Task::PushT => (self.params.t_done, self.params.t_redo),
        };
        for (j, &e) in err.iter().enumerate() {
            if e < done_tol {
                if !self.done[j] {
                    self.deferred = None;
                }
                self.done[j] = true;
            } else if e > redo_tol {
                self.done[j] = false;
            }
        }
        if let Some(c) = self.current
            && self.done[c]
        {
            self.current = None;
            self.t_contact = None;
            self.recentering = false;
        }
        let ee3 = env.ee_pos();
        let ee = DVec2::new(ee3.x, ee3.y);
        // `NearestFresh` keeps its cube only while pushing it. The contact that tells is the
        // one the push below starts from, so it is kept for it.
        let mut kept_contact = None;
        if self.params.order == ObjectOrder::NearestFresh
            && task == Task::PushCube
            && let Some(c) = self.current
        {
            let contact = self.cube_push_contact(env, &poses, c);
            if self.at_contact(ee, contact) {
                kept_contact = Some(contact);
            } else {
                self.current = None;
            }
        }
        if self.current.is_none() && task == Task::PushCube {
            let pending: Vec<usize> =
                self.order.iter().copied().filter(|&j| !self.done[j]).collect();
            self.current = match self.params.order {
                // The first object in the episode's order whose way to its goal is clear; if
                // none is, the first one (it will be pushed around the blocker).
                ObjectOrder::Random => pending
                    .iter()
                    .copied()
                    .find(|&j| self.cube_blocker(env, &poses, j).is_none())
                    .or(pending.first().copied()),
                ObjectOrder::Nearest | ObjectOrder::NearestFresh => {
                    self.nearest_cube(env, &poses, &pending, ee)
                }
            };
        } else if self.current.is_none() {
            self.current = self.order.iter().copied().find(|&j| !self.done[j]);
        }
        let Some(j) = self.current else {
            return self.action_towards(ee3, ee);
        };
        let goal = env.goal_pose(j);
        let obstacles: Vec<Rect> = poses.iter().flat_map(|p| object_rects(task, p)).collect();
        let contacts = match task {
            Task::PushCube => {
                vec![kept_contact.unwrap_or_else(|| self.cube_push_contact(env, &poses, j))]
            }
            Task::PushT => {
                let com = t_com(&poses[j]);
                let out = (com.x.abs() / 0.13).max(com.y.abs() / 0.17);
                let back_in = (com.x.abs() / 0.11).max(com.y.abs() / 0.15);
                if out > 1.0 {
                    self.recentering = true;
                } else if back_in < 1.0 {
                    self.recentering = false;
                }
                if self.recentering {
                    vec![self.t_recenter_contact(&poses[j])]
                } else {
                    self.t_contacts(&poses[j], &goal)
                }
            }
        };
        let pick = match task {
            Task::PushT if !self.recentering => {
                self.pick_t_contact(&contacts, &poses[j], ee, &obstacles)
            }
            _ => 0,
        };
        let c = contacts[pick];
        let push_len = match task {
            Task::PushCube => (err[j] + 0.005).min(self.params.max_push),
            Task::PushT if self.recentering => 0.04,
            Task::PushT => {
                // Roughly the arc length at the lever arm, at least a small nudge.
                (err[j] * 0.06).clamp(0.008, self.params.max_push)
            }
        };
        let rel = ee - c.at;
        let along = rel.dot(c.dir);
        let target = if self.at_contact(ee, c) {
            // Push from where the fingers are (the contact estimate is conservative), while
            // steering back onto the line through the contact.
            let lateral_offset = rel - c.dir * along;
            ee + c.dir * push_len - lateral_offset
        } else {
            self.next_waypoint(ee, self.staging_point(c), &obstacles)
        };
        self.action_towards(ee3, target)
    }

    fn action_towards(&self, ee: glam::DVec3, target: DVec2) -> [f32; 3] {
        let lo = DVec2::new(EE_LIMITS_LO[0], EE_LIMITS_LO[1]);
        let hi = DVec2::new(EE_LIMITS_HI[0], EE_LIMITS_HI[1]);
        let t = target.clamp(lo, hi);
        let s = 0.125;
        let a = [(t.x - ee.x) / s, (t.y - ee.y) / s, (self.params.height - ee.z) / s];
        a.map(|v| v.clamp(-1.0, 1.0) as f32)
    }

    /// The contact from which cube `j` is pushed now: behind it on the line to its goal, or,
    /// when another object blocks that corridor, on the line to a point beside the blocker.
    fn cube_push_contact(&self, env: &PushEnv, poses: &[ObjectPose], j: usize) -> Contact {
        let goal = env.goal_pose(j);
        // Around a blocking object: push to a point beside it first.
        let via = self.cube_blocker(env, poses, j).map(|k| {
            let p = xy(&poses[j]);
            let dir = (xy(&goal) - p).normalize_or_zero();
            let o = xy(&poses[k]);
            // Pass the blocker on the side the straight line already passes it.
            let side = if (o - p).dot(dir.perp()) > 0.0 { -1.0 } else { 1.0 };
            let v = o + dir.perp() * side * 0.065;
            let lo = DVec2::new(-0.2, -0.25);
            v.clamp(lo, -lo)
        });
        let mut target = goal;
        if let Some(v) = via {
            target.pos[0] = v.x;
            target.pos[1] = v.y;
        }
        self.cube_contact(&poses[j], &target)
    }

    /// Whether fingers centred at `ee` are at contact `c`: behind it along the push direction,
    /// laterally aligned. The footprint is the fingers' bounding box over their whole height; at
    /// object height the tilted fingers reach less far, so the true contact lies up to ~1.5 cm
    /// further in.
    fn at_contact(&self, ee: DVec2, c: Contact) -> bool {
        let rel = ee - c.at;
        let along = rel.dot(c.dir);
        let lateral = rel.perp_dot(c.dir).abs();
        along > -self.params.staging - 0.01 && along < 0.03 && lateral < self.params.lateral_tol
    }

    /// Where the fingers wait before a push from contact `c`: `staging` behind it.
    fn staging_point(&self, c: Contact) -> DVec2 {
        c.at - c.dir * self.params.staging
    }

    /// [`ObjectOrder::Nearest`] and [`ObjectOrder::NearestFresh`]: among `pending`, the cube
    /// whose staging point is nearest to the end effector `ee`, preferring cubes with a clear
    /// way to their goal and passing over the deferred one while another is pending; ties go to
    /// the lower index.
    fn nearest_cube(
        &self,
        env: &PushEnv,
        poses: &[ObjectPose],
        pending: &[usize],
        ee: DVec2,
    ) -> Option<usize> {
        let mut cands: Vec<usize> = pending.to_vec();
        cands.sort_unstable();
        if cands.len() > 1 {
            cands.retain(|&j| Some(j) != self.deferred);
        }
        let dist = |j: usize| {
            let c = self.cube_contact(&poses[j], &env.goal_pose(j));
            (self.staging_point(c) - ee).length()
        };
        let nearest = |js: &mut dyn Iterator<Item = usize>| {
            js.map(|j| (dist(j), j)).min_by(|a, b| a.0.total_cmp(&b.0)).map(|(_, j)| j)
        };
        nearest(&mut cands.iter().copied().filter(|&j| self.cube_blocker(env, poses, j).is_none()))
            .or_else(|| nearest(&mut cands.iter().copied()))
    }

    /// The nearest other object lying in the corridor that cube `j` sweeps on its way to its goal.
    fn cube_blocker(&self, env: &PushEnv, poses: &[ObjectPose], j: usize) -> Option<usize> {
        let p = xy(&poses[j]);
        let g = xy(&env.goal_pose(j));
        // Clearance between the swept cube's centre line and the other cube's surface.
        let width = CUBE_SIZE as f64 * std::f64::consts::FRAC_1_SQRT_2 + 0.006;
        (0..poses.len())
            .filter(|&k| k != j)
            .filter_map(|k| {
                let r = object_rects(Task::PushCube, &poses[k])[0];
                let d = r.dist_segment(p, g);
                (d < width).then(|| (k, (xy(&poses[k]) - p).length()))
            })
            .min_by(|a, b| a.1.total_cmp(&b.1))
            .map(|(k, _)| k)
    }

    fn cube_contact(&self, cube: &ObjectPose, goal: &ObjectPose) -> Contact {
        let p = xy(cube);
        let d = xy(goal) - p;
        let dir = d.try_normalize().unwrap_or(DVec2::X);
        // Distance from the cube centre to its surface along -dir (the cube may have turned).
        let axis = DVec2::new(cube.yaw.cos(), cube.yaw.sin());
        let h = CUBE_SIZE as f64 / 2.0;
        let surf = h * (dir.dot(axis).abs() + dir.perp_dot(axis).abs());
        Contact { at: p - dir * (surf + self.support(dir) + 0.002), dir }
    }

    /// The three contacts that turn T-block `t` towards `goal`'s yaw (see the module doc).
    fn t_contacts(&self, t: &ObjectPose, goal: &ObjectPose) -> Vec<Contact> {
        let e = wrap(goal.yaw - t.yaw);
        let s = if e >= 0.0 { 1.0 } else { -1.0 };
        let c = xy(t);
        let u = DVec2::new(t.yaw.cos(), t.yaw.sin());
        let n = u.perp();
        let world = |bx: f64, by: f64| c + u * bx + n * by;
        let wdir = |dx: f64, dy: f64| (u * dx + n * dy).normalize();
        // (surface point, push direction) in the body frame, for a counter-clockwise turn; the
        // clockwise ones are mirrored across the stem axis.
        let body = [
            ((0.062, -0.010 * s), (0.0, s)), // stem side, pushed sideways (moved below)
            ((-0.015, -0.035 * s), (1.0, 0.0)), // bar back, pushed forward
            ((0.015, 0.035 * s), (-1.0, 0.0)), // bar front, pushed back
        ];
        let mut cs: Vec<Contact> = body
            .iter()
            .map(|&((px, py), (dx, dy))| {
                let dir = wdir(dx, dy);
                Contact { at: world(px, py) - dir * (self.support(dir) + 0.002), dir }
            })
            .collect();
        // The fingers' flat face along the stem would make a line contact that resists turning
        // (a stable push); overlap only the last centimetre of the stem, so the contact acts
        // like a point near the tip.
        let along = STEM_TIP - TIP_OVERLAP + self.support(u);
        let side = (cs[0].at - c).dot(n);
        cs[0].at = c + u * along + n * side;
        cs
    }

    /// A push of T-block `t` towards the table centre, on its farthest point from the centre.
    fn t_recenter_contact(&self, t: &ObjectPose) -> Contact {
        let com = t_com(t);
        let dir = (-com).try_normalize().unwrap_or(DVec2::X);
        // The block's extent behind its centre of mass along the push direction.
        let extent = object_rects(Task::PushT, t)
            .iter()
            .flat_map(|r| {
                [(1.0, 1.0), (1.0, -1.0), (-1.0, 1.0), (-1.0, -1.0)]
                    .map(|(sx, sy)| r.to_world(DVec2::new(sx * r.half.x, sy * r.half.y)))
            })
            .map(|p| (p - com).dot(-dir))
            .fold(0.0, f64::max);
        Contact { at: com - dir * (extent + self.support(dir) + 0.002), dir }
    }

    fn pick_t_contact(&mut self, cs: &[Contact], t: &ObjectPose, ee: DVec2, obs: &[Rect]) -> usize {
        let lo = DVec2::new(EE_LIMITS_LO[0], EE_LIMITS_LO[1]);
        let hi = DVec2::new(EE_LIMITS_HI[0], EE_LIMITS_HI[1]);
        let com = t_com(t);
        let infl = self.inflation() - 0.004;
        let cost = |i: usize, c: &Contact| -> f64 {
            let staging = self.staging_point(*c);
            let reachable = staging.clamp(lo, hi).distance(staging) < 1e-9;
            // Is the staging point clear of the *other* parts of the scene?
            let blocked = obs.iter().any(|r| r.dist_point(staging) < infl);
            let mut k = 0.0;
            if !reachable || blocked {
                k += 10.0;
            }
            // Prefer pushes that move the block towards the table centre, more so near edges.
            let edge = (com.x.abs() / 0.15).max(com.y.abs() / 0.2);
            k += c.dir.dot(com.normalize_or_zero()) * 0.3 * edge;
            // The stem side is the only contact that reliably turns the block: the fingers'
            // flat face pressed on the bar makes a stable push that mostly translates it.
            if i != 0 {
                k += 3.0;
            }
            k += ee.distance(staging) * 2.0;
            if self.t_contact == Some(i) {
                k -= 0.3;
            }
            k
        };
        let best =
            (0..cs.len()).min_by(|&a, &b| cost(a, &cs[a]).total_cmp(&cost(b, &cs[b]))).unwrap_or(0);
        self.t_contact = Some(best);
        best
    }

    /// The next point on a collision-free path from `from` to `to` around `obs`.
    fn next_waypoint(&self, from: DVec2, to: DVec2, obs: &[Rect]) -> DVec2 {
        let infl = self.inflation();
        let lo = DVec2::new(EE_LIMITS_LO[0], EE_LIMITS_LO[1]);
        let hi = DVec2::new(EE_LIMITS_HI[0], EE_LIMITS_HI[1]);
        // If the fingers are inside obstacle margins (just after a push), step out first, away
        // from every obstacle whose margin they are in (one at a time would livelock between two).
        let inside: Vec<&Rect> = obs.iter().filter(|r| r.dist_point(from) < infl * 0.9).collect();
        if !inside.is_empty() {
            let mut away = DVec2::ZERO;
            let mut depth: f64 = 0.0;
            for r in &inside {
                let d = r.dist_point(from);
                depth = depth.max(infl - d);
                away += r.away_from(from) * (infl - d);
            }
            let away = away.try_normalize().unwrap_or_else(|| inside[0].away_from(from));
            let toward = (to - from).normalize_or_zero();
            // Leave sideways-towards the target when possible, never back into an obstacle.
            let toward = if toward.dot(away) < -0.3 { DVec2::ZERO } else { toward };
            let dir = (away + toward * 0.5).normalize_or_zero();
            return from + dir * (depth + 0.01).max(0.01);
        }
        let clear = |a: DVec2, b: DVec2| obs.iter().all(|r| r.dist_segment(a, b) >= infl - 0.002);
        if clear(from, to) {
            return to;
        }
        // Visibility graph over points around every rectangle corner and edge.
        let mut nodes = vec![from, to];
        let m = infl + 0.004;
        for r in obs {
            for (lx, ly) in [
                (1.0, 1.0),
                (1.0, -1.0),
                (-1.0, 1.0),
                (-1.0, -1.0),
                (1.0, 0.0),
                (-1.0, 0.0),
                (0.0, 1.0),
                (0.0, -1.0),
            ] {
                let l = DVec2::new(lx * (r.half.x + m), ly * (r.half.y + m));
                let p = r.to_world(l);
                if p.clamp(lo, hi) == p && obs.iter().all(|o| o.dist_point(p) >= infl) {
                    nodes.push(p);
                }
            }
        }
        // Dijkstra with lazily checked edges (node 0 = start, node 1 = goal).
        let k = nodes.len();
        let mut dist = vec![f64::INFINITY; k];
        let mut prev = vec![usize::MAX; k];
        let mut seen = vec![false; k];
        dist[0] = 0.0;
        while let Some(u) = (0..k)
            .filter(|&i| !seen[i] && dist[i].is_finite())
            .min_by(|&a, &b| dist[a].total_cmp(&dist[b]))
        {
            if u == 1 {
                break;
            }
            seen[u] = true;
            for v in 0..k {
                if seen[v] || v == u {
                    continue;
                }
                let d = dist[u] + nodes[u].distance(nodes[v]);
                if d < dist[v] && clear(nodes[u], nodes[v]) {
                    dist[v] = d;
                    prev[v] = u;
                }
            }
        }
        // Without a clear path (the staging point is boxed in), head for the reachable point
        // nearest to it; only if there is none, go straight and accept contact.
        let end = if prev[1] != usize::MAX {
            1
        } else {
            match (2..k)
                .filter(|&i| prev[i] != usize::MAX)
                .min_by(|&a, &b| nodes[a].distance(to).total_cmp(&nodes[b].distance(to)))
            {
                Some(i) if nodes[i].distance(to) < from.distance(to) - 0.01 => i,
                _ => return to,
            }
        };
        // Follow the path: aim at the farthest point along it, within one action's reach, that
        // is still in straight view (so short segments do not slow the arm down).
        let mut path = vec![end];
        while prev[*path.last().unwrap_or(&0)] != 0 {
            let v = *path.last().unwrap_or(&0);
            path.push(prev[v]);
        }
        path.reverse(); // first waypoint .. goal
        let reach = 0.1;
        let mut carrot = nodes[path[0]];
        let mut walked = from.distance(carrot);
        let mut prev_pt = carrot;
        for &v in &path[1..] {
            let seg = nodes[v] - prev_pt;
            let len = seg.length();
            let p = if walked + len > reach {
                prev_pt + seg * ((reach - walked).max(0.0) / len.max(1e-9))
            } else {
                nodes[v]
            };
            if walked >= reach || !clear(from, p) {
                break;
            }
            carrot = p;
            walked += len;
            prev_pt = nodes[v];
        }
        carrot
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn segment_rect_distance_matches_hand_computed_cases() {
        let r = Rect { center: DVec2::ZERO, axis: DVec2::X, half: DVec2::new(0.1, 0.05) };
        // Passing above the box at height 0.15: distance 0.1.
        let d = r.dist_segment(DVec2::new(-1.0, 0.15), DVec2::new(1.0, 0.15));
        assert!((d - 0.1).abs() < 1e-12, "{d}");
        // Crossing it.
        assert_eq!(r.dist_segment(DVec2::new(-1.0, 0.0), DVec2::new(1.0, 0.0)), 0.0);
        // Ending short of a corner: from (0.2, 0.2) to (0.3, 0.3), nearest corner (0.1, 0.05).
        let d = r.dist_segment(DVec2::new(0.2, 0.2), DVec2::new(0.3, 0.3));
        assert!((d - (0.1f64.powi(2) + 0.15f64.powi(2)).sqrt()).abs() < 1e-12, "{d}");
        // Rotated by 90°: the long side is along y now.
        let r = Rect { axis: DVec2::Y, ..r };
        assert!((r.dist_point(DVec2::new(0.0, 0.2)) - 0.1).abs() < 1e-12);
        assert!((r.dist_point(DVec2::new(0.15, 0.0)) - 0.1).abs() < 1e-12);
    }

    fn run_expert(
        task: Task,
        n: usize,
        seed: u64,
    ) -> (ec_data::metrics::EpisodeMetrics, Vec<usize>) {
        let cfg = crate::PushEnvConfig::new(task, n);
        let mut env = PushEnv::new(cfg.clone()).expect("env");
        env.reset(seed).expect("reset");
        let mut ex = Expert::new(&env, seed, ExpertParams::default());
        let order = ex.order().to_vec();
        for _ in 0..cfg.episode_len {
            let a = ex.act(&env);
            assert!(a.iter().all(|v| v.is_finite() && v.abs() <= 1.0), "{a:?}");
            env.step(&a).expect("step");
        }
        (env.metrics(), order)
    }

    #[test]
    fn nearest_order_is_a_function_of_the_state() {
        let cfg = crate::PushEnvConfig::new(Task::PushCube, 3);
        let nearest = ExpertParams { order: ObjectOrder::Nearest, ..ExpertParams::default() };
        let mut random_differs = false;
        for seed in 0..6 {
            let mut env = PushEnv::new(cfg.clone()).expect("env");
            env.reset(seed).expect("reset");
            // The same state, experts whose order draws differ (the seed argument).
            let first = |params: &ExpertParams, order_seed: u64| {
                let mut ex = Expert::new(&env, order_seed, params.clone());
                ex.act(&env);
                ex.current().expect("a cube to push")
            };
            let picks: Vec<usize> = (0..4).map(|k| first(&nearest, 100 + k)).collect();
            assert!(picks.iter().all(|&p| p == picks[0]), "seed {seed}: {picks:?}");
            let ee = env.ee_pos();
            let ex = Expert::new(&env, 0, nearest.clone());
            let poses = env.object_poses();
            let staging_dist = |j: usize| {
                let c = ex.cube_contact(&poses[j], &env.goal_pose(j));
                (ex.staging_point(c) - DVec2::new(ee.x, ee.y)).length()
            };
            let clear: Vec<usize> =
                (0..3).filter(|&j| ex.cube_blocker(&env, &poses, j).is_none()).collect();
            if let Some(&best) =
                clear.iter().min_by(|&&a, &&b| staging_dist(a).total_cmp(&staging_dist(b)))
            {
                assert_eq!(picks[0], best, "seed {seed}");
            }
            let randoms: Vec<usize> =
                (0..4).map(|k| first(&ExpertParams::default(), 100 + k)).collect();
            random_differs |= randoms.iter().any(|&p| p != randoms[0]);
        }
        assert!(random_differs, "the random order should pick different first cubes");
    }

    #[test]
    fn nearest_order_expert_solves_three_cube_episodes() {
        let cfg = crate::PushEnvConfig::new(Task::PushCube, 3);
        let params = ExpertParams { order: ObjectOrder::Nearest, ..ExpertParams::default() };
        let mut solved = 0;
        for seed in 0..4 {
            let mut env = PushEnv::new(cfg.clone()).expect("env");
            env.reset(seed).expect("reset");
            let mut ex = Expert::new(&env, seed, params.clone());
            for _ in 0..cfg.episode_len {
                let a = ex.act(&env);
                env.step(&a).expect("step");
            }
            solved += usize::from(env.metrics().success);
        }
        assert!(solved >= 3, "solved {solved} of 4");
    }

    /// Runs `seeds` 3-cube episodes of an expert with `order` and counts, over the steps that
    /// start away from the current cube's contact (and with no cube deferred), those whose
    /// choice differs from that of a fresh expert given the same state and done flags; also
    /// the steps at a contact that keep their cube, and the episodes solved.
    fn choices_against_fresh_experts(order: ObjectOrder, seeds: u64) -> [usize; 4] {
        let cfg = crate::PushEnvConfig::new(Task::PushCube, 3);
        let params = ExpertParams { order, ..ExpertParams::default() };
        let [mut differ, mut travel, mut kept, mut solved] = [0; 4];
        for seed in 0..seeds {
            let mut env = PushEnv::new(cfg.clone()).expect("env");
            env.reset(seed).expect("reset");
            let mut ex = Expert::new(&env, seed, params.clone());
            for _ in 0..cfg.episode_len {
                let before = ex.current();
                let a = ex.act(&env);
                if let Some(c) = before {
                    let ee = env.ee_pos();
                    let contact = ex.cube_push_contact(&env, &env.object_poses(), c);
                    if ex.at_contact(DVec2::new(ee.x, ee.y), contact) {
                        kept += usize::from(ex.current() == Some(c));
                    } else if ex.deferred.is_none() {
                        let mut new = Expert::new(&env, seed + 99, params.clone());
                        new.done.clone_from(&ex.done);
                        new.act(&env);
                        travel += 1;
                        differ += usize::from(ex.current() != new.current());
                    }
                }
                env.step(&a).expect("step");
            }
            solved += usize::from(env.metrics().success);
        }
        [differ, travel, kept, solved]
    }

    #[test]
    fn fresh_nearest_order_keeps_a_cube_only_while_pushing_it() {
        let [differ, travel, kept, solved] =
            choices_against_fresh_experts(ObjectOrder::NearestFresh, 24);
        assert!(travel > 100 && kept > 100, "travel {travel}, kept {kept}");
        assert_eq!(differ, 0, "{differ} of {travel} travelling steps chose another cube");
        assert!(solved >= 22, "solved {solved} of 24");
        // The plain nearest order keeps its cube on the way, so some of its choices differ.
        let [differ, travel, ..] = choices_against_fresh_experts(ObjectOrder::Nearest, 24);
        eprintln!(
            "kept nearest order: {differ} of {travel} travelling steps differ from a fresh choice"
        );
        assert!(differ > 0, "0 of {travel} travelling steps differ for the kept choice");
    }

    #[test]
    fn expert_solves_single_cube_episodes() {
        for seed in 0..4 {
            let (m, _) = run_expert(Task::PushCube, 1, seed);
            assert!(m.success, "seed {seed}: {m:?}");
        }
    }

    #[test]
    fn expert_turns_a_t_block_to_its_goal() {
        let (m, _) = run_expert(Task::PushT, 1, 1);
        assert!(m.avg_ori_dist.expect("T") < 0.3, "{m:?}");
    }

    #[test]
    fn object_order_is_random_per_episode() {
        let orders: std::collections::HashSet<Vec<usize>> = (0..12)
            .map(|seed| {
                let env = PushEnv::new(crate::PushEnvConfig::new(Task::PushCube, 3)).expect("env");
                Expert::new(&env, seed, ExpertParams::default()).order().to_vec()
            })
            .collect();
        assert!(orders.len() >= 4, "orders {orders:?}");
    }

    #[test]
    fn wrap_stays_in_range() {
        for a in [-10.0, -3.2, -1.0, 0.0, 3.2, 7.0] {
            let w = wrap(a);
            assert!(w > -std::f64::consts::PI - 1e-12 && w <= std::f64::consts::PI + 1e-12);
            assert!(
                ((w - a) / std::f64::consts::TAU).fract().abs() < 1e-9
                    || ((w - a) / std::f64::consts::TAU).fract().abs() > 1.0 - 1e-9
            );
        }
    }
}
