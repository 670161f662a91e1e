//! CPU twin of `project.comp`, in f64: EWA projection, culling, radius, tile rectangle and
//! SH colour of one Gaussian at a time.

use crate::raster::{Camera, GaussiansHost, TILE};

pub const ALPHA_MAX: f64 = 0.99;
pub const ALPHA_MIN: f64 = 1.0 / 255.0;
pub const T_MIN: f64 = 1e-4;
pub const EPS2D: f64 = 0.3;

const SH_C0: f64 = 0.282_094_791_773_878_14;
const SH_C1: f64 = 0.488_602_511_902_919_9;
const SH_C2: [f64; 5] = [
    1.092_548_430_592_079_2,
    -1.092_548_430_592_079_2,
    0.315_391_565_252_520_05,
    -1.092_548_430_592_079_2,
    0.546_274_215_296_039_6,
];
const SH_C3: [f64; 7] = [
    -0.590_043_589_926_643_5,
    2.890_611_442_640_554,
    -0.457_045_799_464_465_8,
    0.373_176_332_590_115_4,
    -0.457_045_799_464_465_8,
    1.445_305_721_320_277,
    -0.590_043_589_926_643_5,
];

/// One projected Gaussian; `radius == 0` means culled.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct Projected {
    pub xy: [f64; 2],
    pub conic: [f64; 3],
    pub rgb: [f64; 3],
    pub opacity: f64,
    pub depth: f64,
    pub radius: u32,
    /// Tiles x0, y0, x1, y1 (half-open).
    pub rect: [u32; 4],
}

impl Projected {
    pub fn tile_count(&self) -> u32 {
        (self.rect[2] - self.rect[0]) * (self.rect[3] - self.rect[1])
    }
}

type M3 = [[f64; 3]; 3];

fn mul(a: &M3, b: &M3) -> M3 {
    let mut r = [[0.0; 3]; 3];
    for i in 0..3 {
        for j in 0..3 {
            r[i][j] = (0..3).map(|k| a[i][k] * b[k][j]).sum();
        }
    }
    r
}

fn transpose(a: &M3) -> M3 {
    let mut r = [[0.0; 3]; 3];
    for i in 0..3 {
        for j in 0..3 {
            r[i][j] = a[j][i];
        }
    }
    r
}

/// Row-major rotation of the unit quaternion (w, x, y, z).
pub fn quat_to_rot(q: [f64; 4]) -> M3 {
    let [w, x, y, z] = q;
    [
        [
            1.0 - 2.0 * (y * y + z * z),
            2.0 * (x * y - w * z),
            2.0 * (x * z + w * y),
        ],
        [
            2.0 * (x * y + w * z),
            1.0 - 2.0 * (x * x + z * z),
            2.0 * (y * z - w * x),
        ],
        [
            2.0 * (x * z - w * y),
            2.0 * (y * z + w * x),
            1.0 - 2.0 * (x * x + y * y),
        ],
    ]
}

/// Colour from SH coefficients `sh` ([K][3]) in direction `d` (unit), degree ≤ 3.
pub fn sh_colour(sh: &[f64], degree: u32, d: [f64; 3]) -> [f64; 3] {
    let c = |k: usize, ch: usize| sh[3 * k + ch];
    let [x, y, z] = d;
    let mut out = [0.0; 3];
    for (ch, o) in out.iter_mut().enumerate() {
        let mut v = SH_C0 * c(0, ch);
        if degree >= 1 {
            v += SH_C1 * (-y * c(1, ch) + z * c(2, ch) - x * c(3, ch));
        }
        if degree >= 2 {
            let (xx, yy, zz, xy, yz, xz) = (x * x, y * y, z * z, x * y, y * z, x * z);
            v += SH_C2[0] * xy * c(4, ch)
                + SH_C2[1] * yz * c(5, ch)
                + SH_C2[2] * (2.0 * zz - xx - yy) * c(6, ch)
                + SH_C2[3] * xz * c(7, ch)
                + SH_C2[4] * (xx - yy) * c(8, ch);
            if degree >= 3 {
                v += SH_C3[0] * y * (3.0 * xx - yy) * c(9, ch)
                    + SH_C3[1] * xy * z * c(10, ch)
                    + SH_C3[2] * y * (4.0 * zz - xx - yy) * c(11, ch)
                    + SH_C3[3] * z * (2.0 * zz - 3.0 * xx - 3.0 * yy) * c(12, ch)
                    + SH_C3[4] * x * (4.0 * zz - xx - yy) * c(13, ch)
                    + SH_C3[5] * z * (xx - yy) * c(14, ch)
                    + SH_C3[6] * x * (xx - 3.0 * yy) * c(15, ch);
            }
        }
        *o = (v + 0.5).max(0.0);
    }
    out
}

fn finite(v: &[f64]) -> bool {
    v.iter().all(|x| x.is_finite())
}

/// Projects Gaussian `i` of `g` with the active SH degree `sh_degree`.
pub fn project_one(g: &GaussiansHost, i: usize, cam: &Camera, sh_degree: u32) -> Projected {
    let culled = Projected::default();
    let f = |v: f32| v as f64;
    let p = g.means[i].map(f);
    let ls = g.log_scales[i].map(f);
    let q = g.quats[i].map(f);
    let ol = f(g.opacity_logits[i]);
    let v = cam.viewmat.map(|r| r.map(f));
    let w: M3 = [
        [v[0][0], v[0][1], v[0][2]],
        [v[1][0], v[1][1], v[1][2]],
        [v[2][0], v[2][1], v[2][2]],
    ];
    let t = [v[0][3], v[1][3], v[2][3]];
    let pv: [f64; 3] =
        std::array::from_fn(|r| w[r][0] * p[0] + w[r][1] * p[1] + w[r][2] * p[2] + t[r]);
    let qn: f64 = q.iter().map(|x| x * x).sum();
    if !finite(&p)
        || !finite(&ls)
        || !finite(&q)
        || ol.is_nan()
        || pv[2].is_nan()
        || pv[2] < f(cam.near)
        || qn.is_nan()
        || qn <= 1e-20
    {
        return culled;
    }
    let s = ls.map(|x| x.clamp(-30.0, 30.0).exp());
    let r = quat_to_rot(q.map(|x| x / qn.sqrt()));
    let m: M3 = std::array::from_fn(|a| std::array::from_fn(|b| r[a][b] * s[b]));
    let cov = mul(&mul(&w, &mul(&m, &transpose(&m))), &transpose(&w));
    let (fx, fy, cx, cy) = (f(cam.fx), f(cam.fy), f(cam.cx), f(cam.cy));
    let (wd, ht) = (cam.width as f64, cam.height as f64);
    let (tan_fx, tan_fy) = (0.5 * wd / fx, 0.5 * ht / fy);
    let lim_xp = (wd - cx) / fx + 0.3 * tan_fx;
    let lim_xn = cx / fx + 0.3 * tan_fx;
    let lim_yp = (ht - cy) / fy + 0.3 * tan_fy;
    let lim_yn = cy / fy + 0.3 * tan_fy;
    let z = pv[2];
    let rz = 1.0 / z;
    let tx = z * (pv[0] * rz).max(-lim_xn).min(lim_xp);
    let ty = z * (pv[1] * rz).max(-lim_yn).min(lim_yp);
    let j = [
        [fx * rz, 0.0, -fx * tx * rz * rz],
        [0.0, fy * rz, -fy * ty * rz * rz],
    ];
    let jc: [[f64; 3]; 2] =
        std::array::from_fn(|a| std::array::from_fn(|b| (0..3).map(|k| j[a][k] * cov[k][b]).sum()));
    let c2 = |a: usize, b: usize| -> f64 { (0..3).map(|k| jc[a][k] * j[b][k]).sum() };
    let (a, b, c) = (c2(0, 0) + EPS2D, c2(0, 1), c2(1, 1) + EPS2D);
    let det = a * c - b * b;
    if det.is_nan() || det <= 0.0 {
        return culled;
    }
    let mid = 0.5 * (a + c);
    let lambda = mid + (mid * mid - det).max(0.01).sqrt();
    let rad = (3.0 * lambda.sqrt()).ceil();
    let mx = fx * pv[0] * rz + cx;
    let my = fy * pv[1] * rz + cy;
    if rad.is_nan()
        || rad <= 0.0
        || !rad.is_finite()
        || mx + rad <= 0.0
        || mx - rad >= wd
        || my + rad <= 0.0
        || my - rad >= ht
    {
        return culled;
    }
    let ts = TILE as f64;
    let (tiles_x, tiles_y) = (cam.tiles_x() as f64, cam.tiles_y() as f64);
    let rect = [
        ((mx - rad) / ts).floor().clamp(0.0, tiles_x) as u32,
        ((my - rad) / ts).floor().clamp(0.0, tiles_y) as u32,
        ((mx + rad) / ts).ceil().clamp(0.0, tiles_x) as u32,
        ((my + rad) / ts).ceil().clamp(0.0, tiles_y) as u32,
    ];
    if (rect[2] - rect[0]) * (rect[3] - rect[1]) == 0 {
        return culled;
    }
    // Camera centre = -Wᵀ t.
    let cam_pos: [f64; 3] =
        std::array::from_fn(|k| -(w[0][k] * t[0] + w[1][k] * t[1] + w[2][k] * t[2]));
    let d = [p[0] - cam_pos[0], p[1] - cam_pos[1], p[2] - cam_pos[2]];
    let dl = (d[0] * d[0] + d[1] * d[1] + d[2] * d[2]).sqrt();
    let dir = if dl > 0.0 {
        d.map(|x| x / dl)
    } else {
        [0.0, 0.0, 1.0]
    };
    let k = g.sh_coeffs();
    let sh: Vec<f64> = g.sh[i * k * 3..(i + 1) * k * 3]
        .iter()
        .map(|&x| x as f64)
        .collect();
    let rgb = sh_colour(&sh, sh_degree.min(g.sh_degree), dir);
    if !finite(&rgb) {
        return culled;
    }
    Projected {
        xy: [mx, my],
        conic: [c / det, -b / det, a / det],
        rgb,
        opacity: 1.0 / (1.0 + (-ol.clamp(-80.0, 80.0)).exp()),
        depth: z,
        radius: rad as u32,
        rect,
    }
}

pub fn project(g: &GaussiansHost, cam: &Camera, sh_degree: u32) -> Vec<Projected> {
    (0..g.len())
        .map(|i| project_one(g, i, cam, sh_degree))
        .collect()
}
