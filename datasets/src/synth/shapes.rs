//! Analytic primitives (local object frame, z up, resting on z = 0), the 11 object prototypes
//! of the standard dataset, 5 novel ones that no standard scene holds (for measuring what a
//! model does with object kinds it never saw), and their procedural materials.

use super::math::V;
use crate::rng::hash3;

/// Smallest accepted ray parameter (avoids self-intersection of secondary rays).
pub const T_EPS: f32 = 1e-4;

/// A surface hit in the local frame: ray parameter, outward normal (not normalised), part id.
#[derive(Clone, Copy, Debug)]
pub struct Hit {
    pub t: f32,
    pub n: V,
    pub part: u8,
}

#[derive(Clone, Copy, Debug)]
pub enum Prim {
    Sphere {
        c: V,
        r: f32,
    },
    Ellipsoid {
        c: V,
        r: V,
    },
    Box {
        lo: V,
        hi: V,
    },
    /// Cylinder along z through (0, 0), from z0 to z1.
    CylZ {
        r: f32,
        z0: f32,
        z1: f32,
    },
    /// Cylinder along x at height zc (y = 0), from x0 to x1.
    CylX {
        r: f32,
        zc: f32,
        x0: f32,
        x1: f32,
    },
    /// Cone with base radius r at z0 and apex at z0 + h.
    Cone {
        r: f32,
        z0: f32,
        h: f32,
    },
    /// Torus around the z axis, tube centre at height zc.
    Torus {
        big: f32,
        small: f32,
        zc: f32,
    },
    /// Square pyramid, base half-size a at z = 0, apex at height h.
    Pyramid {
        a: f32,
        h: f32,
    },
    /// Upper half of a sphere centred at c, closed by a disk underneath.
    Dome {
        c: V,
        r: f32,
    },
}

fn pick(t0: f32, t1: f32) -> Option<f32> {
    if t0 > T_EPS {
        Some(t0)
    } else if t1 > T_EPS {
        Some(t1)
    } else {
        None
    }
}

fn quadratic(a: f32, b_half: f32, c: f32) -> Option<(f32, f32)> {
    if a.abs() < 1e-12 {
        return None;
    }
    let disc = b_half * b_half - a * c;
    if disc < 0.0 {
        return None;
    }
    let sq = disc.sqrt();
    let (t0, t1) = ((-b_half - sq) / a, (-b_half + sq) / a);
    Some(if t0 < t1 { (t0, t1) } else { (t1, t0) })
}

fn closer(best: &mut Option<Hit>, h: Hit) {
    if best.is_none_or(|b| h.t < b.t) {
        *best = Some(h);
    }
}

fn sphere(o: V, d: V, c: V, r: f32) -> Option<(f32, f32)> {
    let oc = o - c;
    quadratic(d.dot(d), oc.dot(d), oc.dot(oc) - r * r)
}

fn disk_z(o: V, d: V, z: f32, r2: f32, n: V, part: u8, best: &mut Option<Hit>) {
    if d.2.abs() < 1e-12 {
        return;
    }
    let t = (z - o.2) / d.2;
    if t > T_EPS {
        let p = o + d * t;
        if p.0 * p.0 + p.1 * p.1 <= r2 {
            closer(best, Hit { t, n, part });
        }
    }
}

impl Prim {
    /// Nearest hit of the ray o + t·d (t > T_EPS), with `part` as the hit's part id.
    pub fn intersect(&self, o: V, d: V, part: u8) -> Option<Hit> {
        match *self {
            Prim::Sphere { c, r } => {
                let (t0, t1) = sphere(o, d, c, r)?;
                let t = pick(t0, t1)?;
                Some(Hit {
                    t,
                    n: o + d * t - c,
                    part,
                })
            }
            Prim::Ellipsoid { c, r } => {
                let inv = V(1.0 / r.0, 1.0 / r.1, 1.0 / r.2);
                let (os, ds) = ((o - c).mul(inv), d.mul(inv));
                let (t0, t1) = quadratic(ds.dot(ds), os.dot(ds), os.dot(os) - 1.0)?;
                let t = pick(t0, t1)?;
                let p = (o + d * t - c).mul(inv).mul(inv);
                Some(Hit { t, n: p, part })
            }
            Prim::Box { lo, hi } => {
                let (mut tn, mut tf) = (f32::NEG_INFINITY, f32::INFINITY);
                let mut axis = 0usize;
                let mut sign = 1.0f32;
                for k in 0..3 {
                    let (ok, dk, l, h) = match k {
                        0 => (o.0, d.0, lo.0, hi.0),
                        1 => (o.1, d.1, lo.1, hi.1),
                        _ => (o.2, d.2, lo.2, hi.2),
                    };
                    if dk.abs() < 1e-12 {
                        if ok < l || ok > h {
                            return None;
                        }
                        continue;
                    }
                    let (mut a, mut b) = ((l - ok) / dk, (h - ok) / dk);
                    let mut s = -1.0;
                    if a > b {
                        std::mem::swap(&mut a, &mut b);
                        s = 1.0;
                    }
                    if a > tn {
                        tn = a;
                        axis = k;
                        sign = s;
                    }
                    tf = tf.min(b);
                }
                if tn > tf || tn <= T_EPS {
                    return None;
                }
                let n = match axis {
                    0 => V(sign, 0.0, 0.0),
                    1 => V(0.0, sign, 0.0),
                    _ => V(0.0, 0.0, sign),
                };
                Some(Hit { t: tn, n, part })
            }
            Prim::CylZ { r, z0, z1 } => {
                let mut best = None;
                if let Some((t0, t1)) = quadratic(
                    d.0 * d.0 + d.1 * d.1,
                    o.0 * d.0 + o.1 * d.1,
                    o.0 * o.0 + o.1 * o.1 - r * r,
                ) {
                    for t in [t0, t1] {
                        let z = o.2 + d.2 * t;
                        if t > T_EPS && z >= z0 && z <= z1 {
                            let p = o + d * t;
                            closer(
                                &mut best,
                                Hit {
                                    t,
                                    n: V(p.0, p.1, 0.0),
                                    part,
                                },
                            );
                            break;
                        }
                    }
                }
                disk_z(o, d, z1, r * r, V(0.0, 0.0, 1.0), part, &mut best);
                disk_z(o, d, z0, r * r, V(0.0, 0.0, -1.0), part, &mut best);
                best
            }
            Prim::CylX { r, zc, x0, x1 } => {
                // Swap x and z, reuse the z cylinder.
                let (os, ds) = (V(o.2 - zc, o.1, o.0), V(d.2, d.1, d.0));
                let h = Prim::CylZ { r, z0: x0, z1: x1 }.intersect(os, ds, part)?;
                Some(Hit {
                    t: h.t,
                    n: V(h.n.2, h.n.1, h.n.0),
                    part,
                })
            }
            Prim::Cone { r, z0, h } => {
                let k2 = (r / h) * (r / h);
                let za = z0 + h;
                let qa = za - o.2;
                let mut best = None;
                if let Some((t0, t1)) = quadratic(
                    d.0 * d.0 + d.1 * d.1 - k2 * d.2 * d.2,
                    o.0 * d.0 + o.1 * d.1 + k2 * qa * d.2,
                    o.0 * o.0 + o.1 * o.1 - k2 * qa * qa,
                ) {
                    for t in [t0, t1] {
                        let p = o + d * t;
                        if t > T_EPS && p.2 >= z0 && p.2 <= za {
                            closer(
                                &mut best,
                                Hit {
                                    t,
                                    n: V(p.0, p.1, k2 * (za - p.2)),
                                    part,
                                },
                            );
                            break;
                        }
                    }
                }
                disk_z(o, d, z0, r * r, V(0.0, 0.0, -1.0), part, &mut best);
                best
            }
            Prim::Torus { big, small, zc } => {
                // Sphere tracing inside the bounding sphere (the SDF is exact for a torus).
                let c = V(0.0, 0.0, zc);
                let (t0, t1) = sphere(o, d, c, big + small + 1e-3)?;
                if t1 <= T_EPS {
                    return None;
                }
                let dl = d.len();
                let dn = d * (1.0 / dl);
                let mut s = t0.max(0.0) * dl;
                let s_end = t1 * dl;
                let sdf = |p: V| {
                    let q = (p.0 * p.0 + p.1 * p.1).sqrt() - big;
                    (q * q + (p.2 - zc) * (p.2 - zc)).sqrt() - small
                };
                for _ in 0..64 {
                    let p = o + dn * s;
                    let dist = sdf(p);
                    if dist < 2e-4 {
                        let rho = (p.0 * p.0 + p.1 * p.1).sqrt().max(1e-6);
                        let f = 1.0 - big / rho;
                        let t = s / dl;
                        if t <= T_EPS {
                            return None;
                        }
                        return Some(Hit {
                            t,
                            n: V(p.0 * f, p.1 * f, p.2 - zc),
                            part,
                        });
                    }
                    s += dist;
                    if s > s_end {
                        return None;
                    }
                }
                None
            }
            Prim::Pyramid { a, h } => {
                let planes = [
                    (V(0.0, 0.0, -1.0), 0.0),
                    (V(h, 0.0, a), h * a),
                    (V(-h, 0.0, a), h * a),
                    (V(0.0, h, a), h * a),
                    (V(0.0, -h, a), h * a),
                ];
                let (mut tn, mut tf) = (f32::NEG_INFINITY, f32::INFINITY);
                let mut n_in = V(0.0, 0.0, 1.0);
                for (n, e) in planes {
                    let nd = n.dot(d);
                    let num = e - n.dot(o);
                    if nd.abs() < 1e-12 {
                        if num < 0.0 {
                            return None;
                        }
                    } else if nd < 0.0 {
                        let t = num / nd;
                        if t > tn {
                            tn = t;
                            n_in = n;
                        }
                    } else {
                        tf = tf.min(num / nd);
                    }
                }
                if tn > tf || tn <= T_EPS {
                    return None;
                }
                Some(Hit {
                    t: tn,
                    n: n_in,
                    part,
                })
            }
            Prim::Dome { c, r } => {
                let mut best = None;
                if let Some((t0, t1)) = sphere(o, d, c, r) {
                    for t in [t0, t1] {
                        let p = o + d * t;
                        if t > T_EPS && p.2 >= c.2 {
                            closer(&mut best, Hit { t, n: p - c, part });
                            break;
                        }
                    }
                }
                disk_z(o, d, c.2, r * r, V(0.0, 0.0, -1.0), part, &mut best);
                best
            }
        }
    }
}

/// One object prototype: its primitives (with part ids), bounding sphere and footprint.
pub struct Prototype {
    pub name: &'static str,
    pub prims: &'static [(Prim, u8)],
    /// Bounding sphere centre height and radius, local frame.
    pub bound_z: f32,
    pub bound_r: f32,
    /// Radius of the footprint on the table (for non-overlapping placement).
    pub footprint: f32,
}

const fn v(x: f32, y: f32, z: f32) -> V {
    V(x, y, z)
}

/// The 11 object classes of the synthetic dataset, in class-id order.
pub const PROTOTYPES: [Prototype; 11] = [
    Prototype {
        name: "ball",
        prims: &[(
            Prim::Sphere {
                c: v(0.0, 0.0, 0.2),
                r: 0.2,
            },
            0,
        )],
        bound_z: 0.2,
        bound_r: 0.2,
        footprint: 0.2,
    },
    Prototype {
        name: "cube",
        prims: &[(
            Prim::Box {
                lo: v(-0.16, -0.16, 0.0),
                hi: v(0.16, 0.16, 0.32),
            },
            0,
        )],
        bound_z: 0.16,
        bound_r: 0.28,
        footprint: 0.23,
    },
    Prototype {
        name: "can",
        prims: &[(
            Prim::CylZ {
                r: 0.12,
                z0: 0.0,
                z1: 0.4,
            },
            0,
        )],
        bound_z: 0.2,
        bound_r: 0.24,
        footprint: 0.12,
    },
    Prototype {
        name: "cone",
        prims: &[(
            Prim::Cone {
                r: 0.18,
                z0: 0.0,
                h: 0.42,
            },
            0,
        )],
        bound_z: 0.21,
        bound_r: 0.28,
        footprint: 0.18,
    },
    Prototype {
        name: "donut",
        prims: &[(
            Prim::Torus {
                big: 0.16,
                small: 0.07,
                zc: 0.07,
            },
            0,
        )],
        bound_z: 0.07,
        bound_r: 0.24,
        footprint: 0.23,
    },
    Prototype {
        name: "pill",
        prims: &[
            (
                Prim::CylZ {
                    r: 0.1,
                    z0: 0.1,
                    z1: 0.36,
                },
                0,
            ),
            (
                Prim::Sphere {
                    c: v(0.0, 0.0, 0.1),
                    r: 0.1,
                },
                0,
            ),
            (
                Prim::Sphere {
                    c: v(0.0, 0.0, 0.36),
                    r: 0.1,
                },
                0,
            ),
        ],
        bound_z: 0.23,
        bound_r: 0.24,
        footprint: 0.1,
    },
    Prototype {
        name: "book",
        prims: &[(
            Prim::Box {
                lo: v(-0.17, -0.12, 0.0),
                hi: v(0.17, 0.12, 0.08),
            },
            0,
        )],
        bound_z: 0.04,
        bound_r: 0.22,
        footprint: 0.21,
    },
    Prototype {
        name: "pyramid",
        prims: &[(Prim::Pyramid { a: 0.17, h: 0.33 }, 0)],
        bound_z: 0.12,
        bound_r: 0.28,
        footprint: 0.24,
    },
    Prototype {
        name: "egg",
        prims: &[(
            Prim::Ellipsoid {
                c: v(0.0, 0.0, 0.2),
                r: v(0.13, 0.13, 0.2),
            },
            0,
        )],
        bound_z: 0.2,
        bound_r: 0.2,
        footprint: 0.13,
    },
    Prototype {
        name: "dumbbell",
        prims: &[
            (
                Prim::Sphere {
                    c: v(-0.17, 0.0, 0.09),
                    r: 0.09,
                },
                0,
            ),
            (
                Prim::Sphere {
                    c: v(0.17, 0.0, 0.09),
                    r: 0.09,
                },
                0,
            ),
            (
                Prim::CylX {
                    r: 0.035,
                    zc: 0.09,
                    x0: -0.17,
                    x1: 0.17,
                },
                1,
            ),
        ],
        bound_z: 0.09,
        bound_r: 0.27,
        footprint: 0.26,
    },
    Prototype {
        name: "mushroom",
        prims: &[
            (
                Prim::Dome {
                    c: v(0.0, 0.0, 0.17),
                    r: 0.18,
                },
                0,
            ),
            (
                Prim::CylZ {
                    r: 0.055,
                    z0: 0.0,
                    z1: 0.18,
                },
                1,
            ),
        ],
        bound_z: 0.17,
        bound_r: 0.26,
        footprint: 0.18,
    },
];

/// Five object kinds that no standard scene holds (class ids 11 to 15), built from the same
/// primitives but other silhouettes and materials: what `--kinds novel` scenes are made of.
pub const NOVEL_PROTOTYPES: [Prototype; 5] = [
    Prototype {
        name: "lamp",
        prims: &[
            (
                Prim::Cone {
                    r: 0.17,
                    z0: 0.17,
                    h: 0.22,
                },
                0,
            ),
            (
                Prim::CylZ {
                    r: 0.03,
                    z0: 0.0,
                    z1: 0.2,
                },
                1,
            ),
            (
                Prim::CylZ {
                    r: 0.1,
                    z0: 0.0,
                    z1: 0.025,
                },
                1,
            ),
        ],
        bound_z: 0.2,
        bound_r: 0.27,
        footprint: 0.17,
    },
    Prototype {
        name: "snowman",
        prims: &[
            (
                Prim::Sphere {
                    c: v(0.0, 0.0, 0.14),
                    r: 0.14,
                },
                0,
            ),
            (
                Prim::Sphere {
                    c: v(0.0, 0.0, 0.35),
                    r: 0.095,
                },
                1,
            ),
        ],
        bound_z: 0.22,
        bound_r: 0.24,
        footprint: 0.14,
    },
    Prototype {
        name: "barrel",
        prims: &[
            (
                Prim::CylZ {
                    r: 0.14,
                    z0: 0.0,
                    z1: 0.3,
                },
                0,
            ),
            (
                Prim::Torus {
                    big: 0.14,
                    small: 0.02,
                    zc: 0.06,
                },
                1,
            ),
            (
                Prim::Torus {
                    big: 0.14,
                    small: 0.02,
                    zc: 0.24,
                },
                1,
            ),
        ],
        bound_z: 0.15,
        bound_r: 0.24,
        footprint: 0.16,
    },
    Prototype {
        name: "tower",
        prims: &[
            (
                Prim::Box {
                    lo: v(-0.15, -0.15, 0.0),
                    hi: v(0.15, 0.15, 0.12),
                },
                0,
            ),
            (
                Prim::Box {
                    lo: v(-0.1, -0.1, 0.12),
                    hi: v(0.1, 0.1, 0.25),
                },
                0,
            ),
            (
                Prim::Box {
                    lo: v(-0.05, -0.05, 0.25),
                    hi: v(0.05, 0.05, 0.36),
                },
                0,
            ),
        ],
        bound_z: 0.18,
        bound_r: 0.28,
        footprint: 0.22,
    },
    Prototype {
        name: "ufo",
        prims: &[
            (
                Prim::Ellipsoid {
                    c: v(0.0, 0.0, 0.08),
                    r: v(0.21, 0.21, 0.06),
                },
                0,
            ),
            (
                Prim::Dome {
                    c: v(0.0, 0.0, 0.12),
                    r: 0.09,
                },
                1,
            ),
        ],
        bound_z: 0.1,
        bound_r: 0.23,
        footprint: 0.21,
    },
];

/// Every object kind: the standard prototypes, then the novel ones.
pub const ALL_KINDS: usize = PROTOTYPES.len() + NOVEL_PROTOTYPES.len();

/// The prototype of class id `class` (standard ids first, then the novel kinds).
pub fn prototype(class: usize) -> &'static Prototype {
    match class.checked_sub(PROTOTYPES.len()) {
        None => &PROTOTYPES[class],
        Some(i) => &NOVEL_PROTOTYPES[i],
    }
}

fn checker3(p: V, f: f32) -> bool {
    ((p.0 * f).floor() as i32 + (p.1 * f).floor() as i32 + (p.2 * f).floor() as i32) & 1 == 0
}

fn dots(p: V, f: f32, radius: f32) -> bool {
    let q = V(p.0 * f, p.1 * f, p.2 * f);
    let fr = V(
        q.0 - q.0.floor() - 0.5,
        q.1 - q.1.floor() - 0.5,
        q.2 - q.2.floor() - 0.5,
    );
    fr.len() < radius
}

fn lerp3(a: [f32; 3], b: [f32; 3], t: f32) -> [f32; 3] {
    [
        a[0] + (b[0] - a[0]) * t,
        a[1] + (b[1] - a[1]) * t,
        a[2] + (b[2] - a[2]) * t,
    ]
}

/// Linear-RGB albedo of prototype `class` at local point `p` (normal `n`, part `part`).
pub fn albedo(class: usize, part: u8, p: V, n: V) -> [f32; 3] {
    const WHITE: [f32; 3] = [0.85, 0.85, 0.82];
    match class {
        // ball: purple / white 3D checker
        0 => {
            if checker3(p, 9.0) {
                [0.35, 0.06, 0.6]
            } else {
                WHITE
            }
        }
        // cube: diagonal blue / yellow stripes
        1 => {
            if ((p.0 + p.1 + p.2) * 9.0).floor() as i32 & 1 == 0 {
                [0.03, 0.12, 0.65]
            } else {
                [0.9, 0.7, 0.03]
            }
        }
        // can: green / white rings with a white lid
        2 => {
            if n.2 > 0.5 {
                [0.7, 0.7, 0.7]
            } else if (p.2 * 15.0).floor() as i32 & 1 == 0 {
                [0.05, 0.5, 0.1]
            } else {
                WHITE
            }
        }
        // cone: orange with dark dots
        3 => {
            if dots(p, 11.0, 0.28) {
                [0.12, 0.05, 0.02]
            } else {
                [0.95, 0.35, 0.02]
            }
        }
        // donut: pink icing with sprinkles on top, dough below
        4 => {
            if p.2 > 0.085 {
                let (cx, cy, cz) = (
                    (p.0 * 40.0).floor() as i32,
                    (p.1 * 40.0).floor() as i32,
                    (p.2 * 40.0).floor() as i32,
                );
                let h = hash3(cx, cy, cz, 4);
                if h > 0.8 {
                    [[0.9, 0.9, 0.1], [0.1, 0.6, 0.9], [0.95, 0.95, 0.95]][(h * 15.0) as usize % 3]
                } else {
                    [0.95, 0.4, 0.55]
                }
            } else {
                [0.7, 0.42, 0.18]
            }
        }
        // pill: magenta top half, cyan bottom half
        5 => {
            if p.2 > 0.23 {
                [0.7, 0.05, 0.5]
            } else {
                [0.05, 0.65, 0.75]
            }
        }
        // book: dark red cover, cream pages with lines
        6 => {
            if n.2.abs() > 0.5 {
                let border = p.0.abs() > 0.15 || p.1.abs() > 0.1;
                if border {
                    [0.75, 0.6, 0.15]
                } else {
                    [0.35, 0.04, 0.04]
                }
            } else if (p.2 * 180.0).floor() as i32 & 1 == 0 {
                [0.9, 0.87, 0.75]
            } else {
                [0.7, 0.68, 0.6]
            }
        }
        // pyramid: gold with dark horizontal bands
        7 => {
            if (p.2 * 16.0).fract() < 0.25 {
                [0.35, 0.22, 0.05]
            } else {
                [0.85, 0.62, 0.12]
            }
        }
        // egg: cream with brown speckles
        8 => {
            let (cx, cy, cz) = (
                (p.0 * 60.0).floor() as i32,
                (p.1 * 60.0).floor() as i32,
                (p.2 * 60.0).floor() as i32,
            );
            if hash3(cx, cy, cz, 8) > 0.82 {
                [0.35, 0.18, 0.08]
            } else {
                [0.88, 0.8, 0.62]
            }
        }
        // dumbbell: black weights, silver bar
        9 => {
            if part == 1 {
                [0.75, 0.75, 0.8]
            } else {
                let t = (p.2 / 0.18).clamp(0.0, 1.0);
                lerp3([0.04, 0.04, 0.05], [0.15, 0.15, 0.18], t)
            }
        }
        // mushroom: red cap with white spots, beige stem and gills
        10 => {
            if part == 1 || n.2 < -0.5 {
                [0.85, 0.78, 0.62]
            } else if dots(p, 9.0, 0.22) {
                [0.95, 0.95, 0.92]
            } else {
                [0.75, 0.04, 0.03]
            }
        }
        // lamp: teal shade with white vertical stripes, dark grey stem and foot
        11 => {
            if part == 1 {
                [0.12, 0.12, 0.13]
            } else if ((p.1.atan2(p.0) / std::f32::consts::TAU * 16.0).floor() as i32) & 1 == 0 {
                [0.02, 0.45, 0.42]
            } else {
                [0.92, 0.92, 0.9]
            }
        }
        // snowman: sky-blue body with navy zigzag bands, white head
        12 => {
            if part == 1 {
                [0.93, 0.93, 0.95]
            } else {
                let zig = p.2 * 14.0 + 0.4 * (p.1.atan2(p.0) * 6.0).sin();
                if zig.floor() as i32 & 1 == 0 {
                    [0.35, 0.6, 0.9]
                } else {
                    [0.05, 0.08, 0.35]
                }
            }
        }
        // barrel: red and black vertical staves, silver hoops, black lid
        13 => {
            if part == 1 {
                [0.7, 0.72, 0.75]
            } else if n.2 > 0.5 {
                [0.08, 0.06, 0.05]
            } else if ((p.1.atan2(p.0) / std::f32::consts::TAU * 10.0).floor() as i32) & 1 == 0 {
                [0.7, 0.03, 0.06]
            } else {
                [0.06, 0.05, 0.05]
            }
        }
        // tower: lime and charcoal checker
        14 => {
            if checker3(p, 12.0) {
                [0.45, 0.8, 0.05]
            } else {
                [0.1, 0.1, 0.1]
            }
        }
        // ufo: silver saucer with yellow portholes, glassy blue dome
        15 => {
            if part == 1 {
                [0.3, 0.55, 0.75]
            } else if dots(p, 14.0, 0.25) {
                [0.95, 0.85, 0.1]
            } else {
                [0.62, 0.63, 0.66]
            }
        }
        _ => WHITE,
    }
}
