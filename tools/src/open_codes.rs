//! The open codebook: identity codes for object kinds the prototypes do not know.
//!
//! A model with prototypes codes each slot by the nearest of its C prototypes (cosine of the
//! slot's pooled slot input, [`crate::gold::prototype_codes`]), so an object of a kind no
//! training scene had takes the code of the nearest known class. The open codebook keeps
//! the C prototypes and adds codes as it meets new kinds: the object-like slots of a scene
//! that are below the model's calibrated cosine ([`TargetStats::novelty`]) to every code are
//! clustered, and a cluster whose centre is far from every prototype opens code C + n (or
//! joins the opened code of the same kind met in an earlier scene); each slot then takes
//! the nearest code, prototypes and opened codes alike ([`OpenCodebook::meet_scene`]).
//! Every opened code gets an identity row of its own, orthogonal to the model's rows and to
//! the codes opened before it, so the fit renders it apart from every other code.
//!
//! One codebook serves every scene labelled with it (a batch's split, a `--cross-scene`
//! run), in the order they are labelled, so the same new kind takes the same code in all of
//! them. It is stored as JSON beside what it labelled (`open_codebook.json`) and read back
//! when labelling goes on.

use std::path::{Path, PathBuf};

use crate::gold::{Inference, SlotPoint};
use crate::gold_train::TargetStats;

type Res<T> = Result<T, String>;

/// The file a labelled folder's open codebook is stored in.
pub const OPEN_CODEBOOK_FILE: &str = "open_codebook.json";

/// File format version of [`OpenCodebook`]'s JSON.
const VERSION: u32 = 1;

/// One opened code.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct OpenedCode {
    /// Σ of its members' pooled inputs (unit each); the centre is this made unit length.
    pub sum: Vec<f64>,
    /// Slots (one per view) that joined it.
    pub members: u64,
    /// Its identity row [D].
    pub row: Vec<f32>,
}

/// The model's C prototypes and the codes opened beyond them.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct OpenCodebook {
    pub version: u32,
    /// The model it was made with (a codebook of another model is refused).
    pub model_id: String,
    /// Cosine below which an object-like slot is far from a code ([`TargetStats::novelty`]).
    pub threshold: f32,
    /// The model's prototypes [C][width] (unit rows) and identity codebook [C][D].
    pub prototypes: Vec<f32>,
    pub base_rows: Vec<f32>,
    /// C and D.
    pub base: usize,
    pub dim: usize,
    /// The pooled input's width.
    pub width: usize,
    pub opened: Vec<OpenedCode>,
    /// Object-like slots that were far from every code when no code could be opened (the
    /// identity width D holds at most D codes).
    #[serde(default)]
    pub refused: u64,
    /// Where it is stored ([`Self::load_or`]); labelling writes it back after each scene
    /// it labels ([`crate::gold::label_scene`]). None: kept in memory only (`eval`).
    #[serde(skip)]
    pub path: Option<PathBuf>,
}

/// Unit-length copy of `v` (zero stays zero).
fn unit(v: &[f64]) -> Vec<f32> {
    let n = v.iter().map(|a| a * a).sum::<f64>().sqrt();
    if n <= 1e-12 {
        return vec![0.0; v.len()];
    }
    v.iter().map(|a| (a / n) as f32).collect()
}

fn dot(a: &[f32], b: &[f32]) -> f32 {
    a.iter().zip(b).map(|(x, y)| x * y).sum()
}

/// Far slots a cluster needs to be a new kind ([`OpenCodebook::meet_scene`]).
pub const OPEN_MIN_SLOTS: usize = 3;

/// The mean cosine at which far slots are clustered together. With the bundled model's
/// pooled block-8 features, two slots of one object kind lie at a median cosine of 0.66
/// (other scenes; 0.70 the same scene) and of two kinds at 0.46, known and novel kinds
/// alike; 0.5 and 0.55 were measured (`tools/models/README.md`, "New kinds of objects").
pub const OPEN_PAIR_COS: f32 = 0.5;

/// The cosine at which a new kind's centre joins an opened code instead of opening one:
/// the same kind met in two scenes. 0.6 merged kinds, 0.7 kept them apart best on the
/// tuning views (`tools/models/README.md`, "New kinds of objects").
pub const OPEN_MERGE_COS: f32 = 0.7;

/// Average-linkage clusters of the unit vectors `points` (cosine similarity), merged while
/// the mean similarity between two clusters reaches `threshold`: each cluster's point
/// indices, ascending, the clusters in the order of their first point.
fn average_linkage(points: &[&[f32]], threshold: f32) -> Vec<Vec<usize>> {
    let n = points.len();
    let mut sim: Vec<Vec<f64>> = (0..n)
        .map(|i| (0..n).map(|j| dot(points[i], points[j]) as f64).collect())
        .collect();
    let mut clusters: Vec<Option<Vec<usize>>> = (0..n).map(|i| Some(vec![i])).collect();
    loop {
        let mut best: Option<(usize, usize, f64)> = None;
        for i in 0..n {
            if clusters[i].is_none() {
                continue;
            }
            for j in i + 1..n {
                if clusters[j].is_some() && best.is_none_or(|b| sim[i][j] > b.2) {
                    best = Some((i, j, sim[i][j]));
                }
            }
        }
        let Some((i, j, _)) = best.filter(|b| b.2 >= threshold as f64) else {
            break;
        };
        let (ni, nj) = (
            clusters[i].as_ref().map_or(0, |c| c.len()) as f64,
            clusters[j].as_ref().map_or(0, |c| c.len()) as f64,
        );
        // Lance–Williams: the merged cluster's mean similarity to every other.
        for k in 0..n {
            if k != i && k != j && clusters[k].is_some() {
                let v = (ni * sim[i][k] + nj * sim[j][k]) / (ni + nj);
                sim[i][k] = v;
                sim[k][i] = v;
            }
        }
        let moved = clusters[j].take().unwrap_or_default();
        if let Some(ci) = clusters[i].as_mut() {
            ci.extend(moved);
            ci.sort_unstable();
        }
    }
    let mut out: Vec<Vec<usize>> = clusters.into_iter().flatten().collect();
    out.sort_by_key(|c| c[0]);
    out
}

impl OpenCodebook {
    /// An empty open codebook for the model `model_id` whose statistics `stats` hold its
    /// prototypes and calibrated threshold, with identity codebook `rows` ([C][D]). None when
    /// the model has no prototypes or no threshold (codes are argmax γ or the prototypes').
    pub fn new(model_id: &str, stats: &TargetStats, rows: &[f32]) -> Option<OpenCodebook> {
        let width = stats.width();
        if stats.prototypes.is_empty() || width == 0 || stats.novelty <= 0.0 {
            return None;
        }
        let base = stats.prototypes.len() / width;
        let dim = rows.len().checked_div(base).unwrap_or(0);
        if dim == 0 || dim * base != rows.len() {
            return None;
        }
        Some(OpenCodebook {
            version: VERSION,
            model_id: model_id.to_string(),
            threshold: stats.novelty,
            prototypes: stats.prototypes.clone(),
            base_rows: rows.to_vec(),
            base,
            dim,
            width,
            opened: vec![],
            refused: 0,
            path: None,
        })
    }

    /// The codebook stored at `path` if there is one (checked against a fresh one for the
    /// same model: `fresh`), else `fresh`; either is stored at `path` from then on.
    pub fn load_or(path: &Path, fresh: OpenCodebook) -> Res<OpenCodebook> {
        let text = match std::fs::read_to_string(path) {
            Ok(t) => t,
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => {
                return Ok(OpenCodebook {
                    path: Some(path.to_path_buf()),
                    ..fresh
                })
            }
            Err(e) => return Err(format!("{}: read: {e}", path.display())),
        };
        let what = path.display();
        let mut cb: OpenCodebook = serde_json::from_str(&text)
            .map_err(|e| format!("{what}: not an open codebook: {e}"))?;
        let field = |name: &str, got: String, want: String| {
            format!(
                "{what}: `{name}` is {got}, but this model's is {want}: the codebook belongs to another model or threshold (remove it, or label with the model that made it)"
            )
        };
        if cb.version != VERSION {
            return Err(format!(
                "{what}: `version` {} (this build reads {VERSION})",
                cb.version
            ));
        }
        if cb.model_id != fresh.model_id {
            return Err(field("model_id", cb.model_id, fresh.model_id));
        }
        if cb.threshold != fresh.threshold {
            return Err(field(
                "threshold",
                cb.threshold.to_string(),
                fresh.threshold.to_string(),
            ));
        }
        if (cb.base, cb.dim, cb.width) != (fresh.base, fresh.dim, fresh.width)
            || cb.base_rows != fresh.base_rows
            || cb.prototypes != fresh.prototypes
        {
            return Err(field(
                "base codes",
                format!("{} × {} (width {})", cb.base, cb.dim, cb.width),
                format!("{} × {} (width {})", fresh.base, fresh.dim, fresh.width),
            ));
        }
        for (i, c) in cb.opened.iter().enumerate() {
            if c.sum.len() != cb.width || c.row.len() != cb.dim {
                return Err(format!(
                    "{what}: `opened[{i}]`: expected a sum of {} values and a row of {}, got {} and {}",
                    cb.width,
                    cb.dim,
                    c.sum.len(),
                    c.row.len()
                ));
            }
        }
        cb.path = Some(path.to_path_buf());
        Ok(cb)
    }

    /// Writes it to `path` atomically (its folder made when missing).
    pub fn save(&self, path: &Path) -> Res<()> {
        if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
            std::fs::create_dir_all(dir).map_err(|e| format!("{}: {e}", dir.display()))?;
        }
        let text = serde_json::to_string(self).map_err(|e| e.to_string())?;
        crate::write_atomic(path, text.as_bytes()).map_err(|e| format!("{}: {e}", path.display()))
    }

    /// Writes it where it is stored, if anywhere.
    pub fn store(&self) -> Res<()> {
        match &self.path {
            Some(p) => self.save(p),
            None => Ok(()),
        }
    }

    /// Every code: C + the opened ones.
    pub fn codes(&self) -> usize {
        self.base + self.opened.len()
    }

    /// The identity rows of every code [codes][D].
    pub fn rows(&self) -> Vec<f32> {
        let mut r = self.base_rows.clone();
        for c in &self.opened {
            r.extend_from_slice(&c.row);
        }
        r
    }

    /// The opened codes' centres (their sums made unit length).
    fn centres(&self) -> Vec<Vec<f32>> {
        self.opened.iter().map(|o| unit(&o.sum)).collect()
    }

    /// Cosines of a slot's pooled input `x` to every code: the prototypes' (its logits
    /// `base_cos`, already computed) then the opened codes' `centres`.
    fn cosines(base_cos: &[f32], centres: &[Vec<f32>], x: &[f32]) -> Vec<f32> {
        let mut c = base_cos.to_vec();
        c.extend(centres.iter().map(|o| dot(o, x)));
        c
    }

    /// Identity row for the next code: a fixed pseudo-random direction (seeded by the code's
    /// index) made orthogonal to every row before it (Gram–Schmidt), at the base rows' RMS
    /// length. None when the D-wide space holds no more.
    fn next_row(&self) -> Option<Vec<f32>> {
        let d = self.dim;
        let rows = self.rows();
        let norm = (rows[..self.base * d]
            .iter()
            .map(|&a| a as f64 * a as f64)
            .sum::<f64>()
            / self.base.max(1) as f64)
            .sqrt();
        let mut rng = sago_datasets::rng::Rng::derive(0x6f70_656e, self.codes() as u64);
        let mut v: Vec<f64> = (0..d).map(|_| rng.normal()).collect();
        // Orthogonal to the span of the rows before it.
        let basis = crate::fit::span_basis(&rows, self.codes(), d);
        for q in &basis {
            let p: f64 = v.iter().zip(q).map(|(a, c)| a * c).sum();
            v.iter_mut().zip(q).for_each(|(a, c)| *a -= p * c);
        }
        let n = v.iter().map(|a| a * a).sum::<f64>().sqrt();
        if n < 1e-3 || norm <= 0.0 {
            return None;
        }
        Some(v.iter().map(|a| (a / n * norm) as f32).collect())
    }

    /// Meets one scene's object slots (every view's). The object-like slots below the
    /// threshold's cosine to every code are clustered among themselves (average linkage,
    /// merged while the mean cosine between two clusters reaches [`OPEN_PAIR_COS`]); a
    /// cluster of at least [`OPEN_MIN_SLOTS`] slots whose centre is also below the threshold
    /// to every prototype is a new kind: it joins the nearest opened code if their centres
    /// reach [`OPEN_MERGE_COS`] (the same kind met in an earlier scene) and opens a code
    /// otherwise. A lone far slot is a mixture of objects or a stray more often than a new
    /// kind, and a cluster near a prototype is a known kind seen oddly. The views' codes are
    /// set afterwards by [`Self::code_views`].
    pub fn meet_scene(&mut self, views: &[Inference]) {
        let c = self.base;
        let centres = self.centres();
        let mut far: Vec<&[f32]> = Vec::new();
        for r in views {
            for p in &r.points {
                if !p.object || p.features.len() != self.width {
                    continue;
                }
                let Some(base_cos) = r.logits.get(p.slot * c..(p.slot + 1) * c) else {
                    continue;
                };
                let cos = Self::cosines(base_cos, &centres, &p.features);
                if cos.iter().all(|&v| v < self.threshold) {
                    far.push(&p.features);
                }
            }
        }
        for members in average_linkage(&far, OPEN_PAIR_COS) {
            if members.len() < OPEN_MIN_SLOTS {
                continue;
            }
            let mut sum = vec![0f64; self.width];
            for &m in &members {
                sum.iter_mut()
                    .zip(far[m])
                    .for_each(|(s, &a)| *s += a as f64);
            }
            let centre = unit(&sum);
            if crate::gold::prototype_cosines(&self.prototypes, self.width, &centre)
                .iter()
                .any(|&v| v >= self.threshold)
            {
                continue;
            }
            let nearest = self
                .centres()
                .iter()
                .map(|o| dot(o, &centre))
                .enumerate()
                .max_by(|a, b| a.1.total_cmp(&b.1));
            match nearest {
                Some((j, cos)) if cos >= OPEN_MERGE_COS => {
                    let o = &mut self.opened[j];
                    o.sum.iter_mut().zip(&sum).for_each(|(a, b)| *a += b);
                    o.members += members.len() as u64;
                }
                _ => match self.next_row() {
                    Some(row) => self.opened.push(OpenedCode {
                        sum,
                        members: members.len() as u64,
                        row,
                    }),
                    None => self.refused += members.len() as u64,
                },
            }
        }
    }

    /// Codes a scene's views by the codebook as it stands: each object-like slot takes the
    /// nearest of every code, any other slot the nearest prototype (opened codes are objects'),
    /// and the logits become [K−1][codes] (the cosines; a slot without pixels keeps its own
    /// logits, the opened codes below them).
    pub fn code_views(&self, views: &mut [Inference]) {
        let (c, n) = (self.base, self.codes());
        let centres = self.centres();
        for r in views.iter_mut() {
            let slots = r.logits.len() / c.max(1);
            let mut logits = Vec::with_capacity(slots * n);
            for s in 0..slots {
                let own = &r.logits[s * c..(s + 1) * c];
                // Opened codes below every prototype: never the argmax.
                let below = own.iter().copied().fold(f32::INFINITY, f32::min) - 1.0;
                let point: Option<&SlotPoint> = r.points.iter().find(|p| p.slot == s);
                match point.filter(|p| p.features.len() == self.width) {
                    Some(p) => {
                        let mut cos = Self::cosines(own, &centres, &p.features);
                        if !p.object {
                            cos[c..].iter_mut().for_each(|v| *v = below);
                        }
                        if let Some(code) = r.codes.get_mut(s) {
                            *code = crate::gold::argmax(&cos) as u32;
                        }
                        logits.extend(cos);
                    }
                    None => {
                        logits.extend_from_slice(own);
                        logits.extend(std::iter::repeat_n(below, n - c));
                    }
                }
            }
            r.logits = logits;
        }
    }

    /// Whether a scene labelled with `codes` codes whose identity rows are `rows` agrees with
    /// this codebook (its codes are a prefix of these), so that it need not be labelled again.
    pub fn holds(&self, codes: usize, rows: &[f32]) -> bool {
        let all = self.rows();
        codes >= self.base && codes <= self.codes() && rows == &all[..codes * self.dim]
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn stats(protos: Vec<f32>, novelty: f32) -> TargetStats {
        TargetStats {
            mean: vec![0.0; 3],
            std: vec![1.0; 3],
            tokens: 1,
            prototypes: protos,
            novelty,
            ..TargetStats::default()
        }
    }

    /// One view of 6 object slots: `points` (slot, pooled input, object-like); logits the
    /// cosines to `protos` for them, 0.5 for the others.
    fn view(points: &[(usize, [f32; 3], bool)], protos: &[f32]) -> Inference {
        let slots = 6;
        let mut logits = vec![0.5f32; slots * 2];
        let mut out = Vec::new();
        for &(slot, f, object) in points {
            let features = unit(&f.map(|a| a as f64));
            for (c, row) in protos.chunks(3).enumerate() {
                logits[slot * 2 + c] = dot(row, &features);
            }
            out.push(SlotPoint {
                slot,
                features,
                object,
            });
        }
        Inference {
            masks: vec![],
            codes: vec![0; slots],
            logits,
            points: out,
        }
    }

    const PROTOS: [f32; 6] = [1.0, 0.0, 0.0, 0.0, 1.0, 0.0];
    /// Identity rows of the two prototypes in D = 4.
    const ROWS: [f32; 8] = [1.0, 0.0, 0.0, 0.0, 0.0, 2.0, 0.0, 0.0];

    #[test]
    fn clusters_of_far_object_slots_open_codes_that_later_scenes_share() {
        // Two prototypes, +x and +y; threshold 0.8.
        let st = stats(PROTOS.to_vec(), 0.8);
        let mut cb = OpenCodebook::new("m", &st, &ROWS).unwrap();
        assert_eq!((cb.base, cb.dim, cb.width, cb.codes()), (2, 4, 3, 2));
        // Scene 1, three views: slot 0 near +x (known); slot 1 near +z, far from both
        // prototypes (a new kind); slot 2 a lone stray along −y in one view (one slot: no
        // code); slot 3 along +z but not object-like; slot 4 round +x at 0.79, far from
        // both prototypes but a cluster whose centre is near +x (a known kind seen oddly).
        let odd = [[0.79, 0.613, 0.0], [0.79, 0.0, 0.613], [0.79, 0.433, 0.433]];
        let mut scene1: Vec<Inference> = (0..3)
            .map(|v| {
                let t = v as f32 * 0.05;
                let mut pts = vec![
                    (0, [0.95, 0.1 + t, 0.0], true),
                    (1, [t, 0.05, 1.0], true),
                    (3, [0.0, 0.0, 1.0], false),
                    (4, odd[v], true),
                ];
                if v == 0 {
                    pts.push((2, [0.1, -1.0, 0.0], true));
                }
                view(&pts, &PROTOS)
            })
            .collect();
        cb.meet_scene(&scene1);
        assert_eq!((cb.codes(), cb.opened[0].members), (3, 3));
        cb.code_views(&mut scene1);
        for (v, r) in scene1.iter().enumerate() {
            assert_eq!(r.codes[..5], [0, 2, 0, 0, 0], "view {v}");
            assert_eq!(r.logits.len(), 6 * 3);
            // Slot 5 took no pixel: its logits stay, the opened code below them.
            assert_eq!(r.logits[15..17], [0.5, 0.5]);
            assert!(r.logits[17] < 0.5);
            // The non-object slot along +z is kept off the opened code.
            assert!(r.logits[3 * 3 + 2] < r.logits[3 * 3]);
        }
        // Scene 2: the same kind, seen a little differently (near code 2 itself: no new
        // code), and a second new kind along (0, −0.6, −0.8).
        let mut scene2: Vec<Inference> = (0..3)
            .map(|v| {
                let t = v as f32 * 0.05;
                view(
                    &[(0, [0.3, 0.0, 1.0], true), (1, [t, -0.6, -0.8], true)],
                    &PROTOS,
                )
            })
            .collect();
        cb.meet_scene(&scene2);
        assert_eq!(cb.codes(), 4);
        cb.code_views(&mut scene2);
        assert!(scene2.iter().all(|r| r.codes[..2] == [2, 3]));
        // Scene 3: a kind whose centre is at cos 0.75 to code 2's (below the threshold,
        // above OPEN_MERGE_COS): the same kind as code 2, which it joins.
        let before = cb.opened[0].members;
        let scene3 = vec![view(&[(0, [0.0, 0.66, 0.75], true)], &PROTOS); 3];
        cb.meet_scene(&scene3);
        assert_eq!((cb.codes(), cb.opened[0].members), (4, before + 3));
        // Opened rows: orthogonal to every row before them, at the base rows' RMS length.
        let all = cb.rows();
        let rms = ((1.0 + 4.0) / 2.0f32).sqrt();
        for i in 2..4 {
            let r = &all[i * 4..(i + 1) * 4];
            assert!((dot(r, r).sqrt() - rms).abs() < 1e-4);
            for j in 0..i {
                assert!(dot(r, &all[j * 4..(j + 1) * 4]).abs() < 1e-4, "{i} · {j}");
            }
        }
        // D = 4 holds four codes: a third new kind is refused, not opened.
        let mut scene4 = vec![view(&[(0, [-1.0, -0.1, 0.0], true)], &PROTOS); 3];
        cb.meet_scene(&scene4);
        assert_eq!((cb.codes(), cb.refused), (4, 3));
        cb.code_views(&mut scene4);
        assert!(scene4.iter().all(|r| r.codes[0] < 4));
        assert!(cb.holds(3, &all[..12]) && cb.holds(4, &all) && !cb.holds(1, &all[..4]));
        assert!(!cb.holds(3, &[0.0; 12]));
    }

    #[test]
    fn average_linkage_merges_while_the_mean_cosine_reaches_the_threshold() {
        let z = 1.0 / 2f32.sqrt();
        let pts: Vec<[f32; 3]> = vec![
            [1.0, 0.0, 0.0],
            [0.0, 0.0, 1.0],
            [z, z, 0.0],
            [0.0, 1.0, 0.0],
        ];
        let refs: Vec<&[f32]> = pts.iter().map(|p| p.as_slice()).collect();
        // 0 and 2 (0.71) first, then 3 joins them at the mean (0 + 0.71) / 2 = 0.35.
        assert_eq!(average_linkage(&refs, 0.7), [vec![0, 2], vec![1], vec![3]]);
        assert_eq!(average_linkage(&refs, 0.3), [vec![0, 2, 3], vec![1]]);
        assert_eq!(average_linkage(&refs, 1.1).len(), 4);
        assert!(average_linkage(&[], 0.5).is_empty());
    }

    #[test]
    fn stored_codebooks_round_trip_and_other_models_are_refused() {
        let protos = vec![1.0, 0.0, 0.0, 0.0, 1.0, 0.0];
        let rows = vec![1.0, 0.0, 0.0, 0.0, 0.0, 2.0, 0.0, 0.0];
        let st = stats(protos.clone(), 0.8);
        let dir = std::env::temp_dir().join(format!("sago_open_codes_{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join(OPEN_CODEBOOK_FILE);
        let _ = std::fs::remove_file(&path);
        let fresh = OpenCodebook::new("m", &st, &rows).unwrap();
        // Nothing stored: the fresh one.
        let mut cb = OpenCodebook::load_or(&path, fresh.clone()).unwrap();
        cb.meet_scene(&vec![view(&[(0, [0.0, 0.0, 1.0], true)], &PROTOS); 3]);
        assert_eq!(cb.codes(), 3);
        cb.save(&path).unwrap();
        assert_eq!(OpenCodebook::load_or(&path, fresh.clone()).unwrap(), cb);
        let other = OpenCodebook::new("other", &st, &rows).unwrap();
        let e = OpenCodebook::load_or(&path, other).unwrap_err();
        assert!(
            e.contains("model_id") && e.contains(OPEN_CODEBOOK_FILE),
            "{e}"
        );
        let stricter = OpenCodebook::new("m", &stats(protos.clone(), 0.9), &rows).unwrap();
        assert!(OpenCodebook::load_or(&path, stricter)
            .unwrap_err()
            .contains("threshold"));
        std::fs::write(&path, "{").unwrap();
        assert!(OpenCodebook::load_or(&path, fresh)
            .unwrap_err()
            .contains("not an open codebook"));
        // No threshold or no prototypes: no open codebook.
        assert!(OpenCodebook::new("m", &stats(protos, 0.0), &rows).is_none());
        assert!(OpenCodebook::new("m", &stats(vec![], 0.8), &rows).is_none());
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
