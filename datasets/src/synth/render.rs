//! Scene layout (objects on a table in a room, orbit cameras) and the CPU ray caster.
//!
//! One call of [`render_view`] renders one view: for every pixel, `ss`×`ss` primary rays on a
//! regular sub-pixel grid; each ray is tested against every object's bounding sphere, then the
//! object's analytic primitives, the table (a thin box), the floor, the wall (a cylinder around
//! the scene) and the sky. Shading is Lambert with a directional light, object shadows and a
//! hemispheric ambient term; colours are averaged in linear RGB and gamma-encoded.

use super::math::V;
use super::shapes::{albedo, prototype, Hit, Prim, T_EPS};
use crate::rng::{hash3, Rng};

pub const TABLE_HALF: f32 = 1.3;
pub const TABLE_THICKNESS: f32 = 0.06;
pub const FLOOR_Z: f32 = -0.8;
pub const WALL_R: f32 = 5.0;
pub const WALL_TOP: f32 = 3.0;
/// Objects are placed with their footprint inside this radius.
pub const PLACEMENT_R: f32 = 1.05;

#[derive(Clone, Debug)]
pub struct Object {
    pub class: usize,
    pub pos: V,
    pub cos: f32,
    pub sin: f32,
    pub scale: f32,
    bound_c: V,
    bound_r: f32,
}

impl Object {
    pub fn new(class: usize, x: f32, y: f32, yaw: f32, scale: f32) -> Object {
        let p = prototype(class);
        Object {
            class,
            pos: V(x, y, 0.0),
            cos: yaw.cos(),
            sin: yaw.sin(),
            scale,
            bound_c: V(x, y, p.bound_z * scale),
            bound_r: p.bound_r * scale,
        }
    }

    /// World → local (rotation by −yaw about z, then 1/scale).
    fn to_local(&self, v: V) -> V {
        let s = 1.0 / self.scale;
        V(
            (self.cos * v.0 + self.sin * v.1) * s,
            (-self.sin * v.0 + self.cos * v.1) * s,
            v.2 * s,
        )
    }

    fn rotate_to_world(&self, n: V) -> V {
        V(
            self.cos * n.0 - self.sin * n.1,
            self.sin * n.0 + self.cos * n.1,
            n.2,
        )
    }

    /// Nearest hit closer than `t_max`, in world ray parameter, with the local hit point.
    fn intersect(&self, o: V, d: V, t_max: f32) -> Option<(Hit, V)> {
        let oc = o - self.bound_c;
        let b = oc.dot(d);
        let c = oc.dot(oc) - self.bound_r * self.bound_r;
        if c > 0.0 && b > 0.0 {
            return None;
        }
        let disc = b * b - c;
        if disc < 0.0 || -b - disc.sqrt() > t_max {
            return None;
        }
        let ol = self.to_local(o - self.pos);
        let dl = self.to_local(d);
        let mut best: Option<Hit> = None;
        for (prim, part) in prototype(self.class).prims {
            if let Some(h) = prim.intersect(ol, dl, *part) {
                if h.t < t_max && best.is_none_or(|b| h.t < b.t) {
                    best = Some(h);
                }
            }
        }
        best.map(|h| (h, ol + dl * h.t))
    }
}

/// Everything that defines a scene's pictures.
#[derive(Clone, Debug)]
pub struct Layout {
    pub objects: Vec<Object>,
    pub light: V,
    pub table_tint: [f32; 3],
    pub floor_tint: [f32; 3],
    pub wall_tint: [f32; 3],
    pub salt: u32,
}

/// A pinhole view: camera centre, camera axes in world coordinates (x right, y down, z
/// forward), intrinsics.
#[derive(Clone, Copy, Debug)]
pub struct ViewCam {
    pub eye: V,
    pub axes: [V; 3],
    pub fx: f32,
    pub fy: f32,
    pub cx: f32,
    pub cy: f32,
}

/// What a primary ray saw.
#[derive(Clone, Copy, Debug)]
struct Sample {
    color: [f32; 3],
    inst: u16,
    /// World ray parameter of the hit (∞ for sky).
    t: f32,
}

fn jitter_tint(rng: &mut Rng, base: [f32; 3], amount: f64) -> [f32; 3] {
    let g = 1.0 + rng.range(-amount, amount) as f32;
    [
        (base[0] * g * (1.0 + rng.range(-amount, amount) as f32)).clamp(0.02, 1.0),
        (base[1] * g * (1.0 + rng.range(-amount, amount) as f32)).clamp(0.02, 1.0),
        (base[2] * g * (1.0 + rng.range(-amount, amount) as f32)).clamp(0.02, 1.0),
    ]
}

/// Random layout of `min..=max` objects of distinct classes, drawn from `kinds` (class ids),
/// on the table.
pub fn random_layout(
    rng: &mut Rng,
    min_objects: u32,
    max_objects: u32,
    kinds: std::ops::Range<usize>,
) -> Layout {
    let max_objects = max_objects.clamp(1, kinds.len().max(1) as u32);
    let min_objects = min_objects.clamp(1, max_objects);
    let n = min_objects + rng.below((max_objects - min_objects + 1) as u64) as u32;
    let mut classes: Vec<usize> = kinds.collect();
    for i in (1..classes.len()).rev() {
        let j = rng.below(i as u64 + 1) as usize;
        classes.swap(i, j);
    }
    let mut objects: Vec<Object> = Vec::new();
    for &class in classes.iter().take(n as usize) {
        let scale = rng.range(1.1, 1.4) as f32;
        let yaw = rng.range(0.0, std::f64::consts::TAU) as f32;
        let foot = prototype(class).footprint * scale;
        for _ in 0..200 {
            let r = (PLACEMENT_R - foot) * rng.f64().sqrt() as f32;
            let a = rng.range(0.0, std::f64::consts::TAU) as f32;
            let (x, y) = (r * a.cos(), r * a.sin());
            let free = objects.iter().all(|o| {
                let f = prototype(o.class).footprint * o.scale;
                let (dx, dy) = (o.pos.0 - x, o.pos.1 - y);
                (dx * dx + dy * dy).sqrt() > f + foot + 0.03
            });
            if free {
                objects.push(Object::new(class, x, y, yaw, scale));
                break;
            }
        }
    }
    const WOODS: [[f32; 3]; 4] = [
        [0.5, 0.3, 0.14],
        [0.68, 0.48, 0.28],
        [0.3, 0.18, 0.09],
        [0.55, 0.55, 0.52],
    ];
    let wood = WOODS[rng.below(4) as usize];
    let table_tint = jitter_tint(rng, wood, 0.1);
    let floor_tint = jitter_tint(rng, [0.45, 0.45, 0.5], 0.3);
    let wall_tint = jitter_tint(rng, [0.7, 0.68, 0.6], 0.3);
    let az = rng.range(0.0, std::f64::consts::TAU);
    let el = rng.range(0.8, 1.2);
    let light = V(
        (el.cos() * az.cos()) as f32,
        (el.cos() * az.sin()) as f32,
        el.sin() as f32,
    )
    .norm();
    Layout {
        objects,
        light,
        table_tint,
        floor_tint,
        wall_tint,
        salt: rng.next_u64() as u32,
    }
}

const TABLE: Prim = Prim::Box {
    lo: V(-TABLE_HALF, -TABLE_HALF, -TABLE_THICKNESS),
    hi: V(TABLE_HALF, TABLE_HALF, 0.0),
};

impl Layout {
    /// Is anything (objects, table) between `o` and the light?
    fn occluded(&self, o: V, d: V) -> bool {
        self.objects
            .iter()
            .any(|ob| ob.intersect(o, d, f32::INFINITY).is_some())
            || TABLE.intersect(o, d, 0).is_some()
    }

    fn shade(&self, p: V, n: V, albedo: [f32; 3]) -> [f32; 3] {
        let ndl = n.dot(self.light);
        let lit = if ndl > 0.0 && !self.occluded(p + n * 2e-3, self.light) {
            ndl
        } else {
            0.0
        };
        let k = 0.22 + 0.1 * n.2 + 0.85 * lit;
        [albedo[0] * k, albedo[1] * k, albedo[2] * k]
    }

    fn table_albedo(&self, p: V, n: V) -> [f32; 3] {
        let t = self.table_tint;
        if n.2 < 0.5 {
            return [t[0] * 0.55, t[1] * 0.55, t[2] * 0.55];
        }
        let plank = ((p.1 + 5.0) / 0.26).floor() as i32;
        let tone = 0.75 + 0.4 * hash3(plank, 0, 0, self.salt);
        let grain = 0.85 + 0.15 * (p.0 * 31.0 + 3.0 * (p.1 * 7.0 + plank as f32).sin()).sin();
        let edge = if ((p.1 + 5.0) / 0.26).fract() < 0.04 {
            0.6
        } else {
            1.0
        };
        let k = tone * grain * edge;
        [t[0] * k, t[1] * k, t[2] * k]
    }

    fn floor_albedo(&self, p: V) -> [f32; 3] {
        let t = self.floor_tint;
        let (u, v) = (p.0 / 0.6, p.1 / 0.6);
        let grout = u.fract().abs() < 0.04 || v.fract().abs() < 0.04;
        let k = if grout {
            0.4
        } else if (u.floor() as i32 + v.floor() as i32) & 1 == 0 {
            1.0
        } else {
            0.7
        };
        [t[0] * k, t[1] * k, t[2] * k]
    }

    fn wall_albedo(&self, p: V) -> [f32; 3] {
        let t = self.wall_tint;
        let a = p.1.atan2(p.0);
        let stripe = ((a * 36.0 / std::f32::consts::PI).floor() as i32) & 1 == 0;
        let k = if p.2 < 0.1 {
            0.45
        } else if stripe {
            1.0
        } else {
            0.8
        };
        [t[0] * k, t[1] * k, t[2] * k]
    }

    /// Traces one primary ray (`d` normalised).
    fn trace(&self, o: V, d: V) -> Sample {
        let mut best_t = f32::INFINITY;
        let mut best: Option<(usize, Hit, V)> = None;
        for (i, ob) in self.objects.iter().enumerate() {
            if let Some((h, pl)) = ob.intersect(o, d, best_t) {
                best_t = h.t;
                best = Some((i, h, pl));
            }
        }
        if let Some((i, h, pl)) = best {
            let ob = &self.objects[i];
            let mut n = ob.rotate_to_world(h.n).norm();
            if n.dot(d) > 0.0 {
                n = -n;
            }
            let nl = h.n.norm();
            let a = albedo(ob.class, h.part, pl, nl);
            let p = o + d * h.t;
            return Sample {
                color: self.shade(p, n, a),
                inst: i as u16 + 1,
                t: h.t,
            };
        }
        if let Some(h) = TABLE.intersect(o, d, 0) {
            let p = o + d * h.t;
            let n = h.n;
            return Sample {
                color: self.shade(p, n, self.table_albedo(p, n)),
                inst: 0,
                t: h.t,
            };
        }
        if d.2 < 0.0 {
            let t = (FLOOR_Z - o.2) / d.2;
            let p = o + d * t;
            if t > T_EPS && p.0 * p.0 + p.1 * p.1 < WALL_R * WALL_R {
                let n = V(0.0, 0.0, 1.0);
                return Sample {
                    color: self.shade(p, n, self.floor_albedo(p)),
                    inst: 0,
                    t,
                };
            }
        }
        // Inside the wall cylinder: the far root.
        let a = d.0 * d.0 + d.1 * d.1;
        if a > 1e-9 {
            let b = o.0 * d.0 + o.1 * d.1;
            let c = o.0 * o.0 + o.1 * o.1 - WALL_R * WALL_R;
            let disc = b * b - a * c;
            if disc >= 0.0 {
                let t = (-b + disc.sqrt()) / a;
                let p = o + d * t;
                if t > T_EPS && p.2 <= WALL_TOP && p.2 >= FLOOR_Z {
                    let n = V(-p.0, -p.1, 0.0).norm();
                    let al = self.wall_albedo(p);
                    let k = 0.35 + 0.45 * n.dot(self.light).max(0.0);
                    return Sample {
                        color: [al[0] * k, al[1] * k, al[2] * k],
                        inst: 0,
                        t,
                    };
                }
            }
        }
        let s = d.2.max(0.0);
        Sample {
            color: [0.55 + 0.3 * s, 0.6 + 0.3 * s, 0.7 + 0.25 * s],
            inst: 0,
            t: f32::INFINITY,
        }
    }
}

/// Linear → 8-bit display value (gamma 2.2).
fn encode(x: f32) -> u8 {
    (x.max(0.0).powf(1.0 / 2.2) * 255.0)
        .round()
        .clamp(0.0, 255.0) as u8
}

/// Renders one view into `rgb` [H·W·3], `mask` [H·W] and `depth` [H·W] (z-depth, 0 for sky).
#[allow(clippy::too_many_arguments)]
pub fn render_view(
    layout: &Layout,
    cam: &ViewCam,
    width: u32,
    height: u32,
    ss: u32,
    rgb: &mut [u8],
    mask: &mut [u8],
    depth: &mut [f32],
) {
    let ss = ss.max(1);
    let n = (ss * ss) as usize;
    let mut samples = Vec::with_capacity(n);
    for i in 0..height as usize {
        for j in 0..width as usize {
            samples.clear();
            for sy in 0..ss {
                for sx in 0..ss {
                    let u = j as f32 + (sx as f32 + 0.5) / ss as f32;
                    let v = i as f32 + (sy as f32 + 0.5) / ss as f32;
                    let dc = V((u - cam.cx) / cam.fx, (v - cam.cy) / cam.fy, 1.0);
                    let dw = cam.axes[0] * dc.0 + cam.axes[1] * dc.1 + cam.axes[2] * dc.2;
                    let len = dw.len();
                    let s = layout.trace(cam.eye, dw * (1.0 / len));
                    samples.push((s, len));
                }
            }
            let mut col = [0.0f32; 3];
            for (s, _) in &samples {
                for k in 0..3 {
                    col[k] += s.color[k];
                }
            }
            let px = i * width as usize + j;
            for k in 0..3 {
                rgb[px * 3 + k] = encode(col[k] / n as f32);
            }
            // Majority label over the sub-samples (ties: the first seen), and the mean z-depth
            // of the sub-samples carrying it.
            let mut best = (0u16, 0usize);
            for (a, _) in &samples {
                let c = samples.iter().filter(|(b, _)| b.inst == a.inst).count();
                if c > best.1 {
                    best = (a.inst, c);
                }
            }
            let (mut zs, mut zn) = (0.0f32, 0u32);
            for (s, len) in &samples {
                if s.inst == best.0 && s.t.is_finite() {
                    zs += s.t / len;
                    zn += 1;
                }
            }
            mask[px] = best.0 as u8;
            depth[px] = if zn > 0 { zs / zn as f32 } else { 0.0 };
        }
    }
}
