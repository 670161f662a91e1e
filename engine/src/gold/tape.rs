//! The training forward's op list. Each op [`GoldModel::record`](super::GoldModel::record)
//! differentiates is one forward/backward pair here: the method records the forward on the
//! graph and, when training, pushes its backward, a closure holding exactly the activations
//! that backward reads. The backward pass is the list run in reverse ([`Tape::backward`]);
//! nothing else describes the model's wiring a second time. Inference records with
//! [`Tape::off`], which keeps nothing.
//!
//! Gradients live in [`Adjoints`], one per buffer: a reshaped view shares its buffer's
//! gradient. An op's backward reads its output's gradient (None: nothing downstream
//! reached the loss, and the op is skipped) and writes or adds its inputs'. Parameters'
//! gradients are the caller's [`GoldGrads`], always added to. A tensor none of whose
//! producers read a parameter (the image, the frozen features, the target) carries no
//! gradient, and the ops reading only such tensors are not pushed.

use std::cell::RefCell;
use std::collections::{HashMap, HashSet};
use std::rc::Rc;

use super::train::{GoldGrads, Param, Product, WideLayer};
use crate::error::{Error, Result};
use crate::nn::backward::{Conv2dGrads, LayerNormGrads, LinearGrads, MixMode, MixShape, Reparam};
use crate::nn::{
    Act, Conv2d, Gather, GemmShape, Graph, Gru, GruOut, LayerNorm, Linear, NormOut, Scatter,
    SoftmaxMode, Tensor,
};

type Back = Box<dyn FnOnce(&mut Graph, &mut Adjoints) -> Result<()>>;

/// What the tape tells tensors apart by: their buffer, or the byte range of a view of one
/// (one image's part of a batch's activations), so reshapes share a gradient and views do
/// not.
type Key = (u64, u64, u64);

fn id(t: &Tensor) -> Key {
    t.buf.key()
}

/// The backward's name for a forward tensor or op: `gold.x` → `gold.d.x`.
fn d_name(name: &str) -> String {
    format!("gold.d.{}", name.strip_prefix("gold.").unwrap_or(name))
}

/// The recorded backward of one forward ([`Tape::off`] for inference).
pub struct Tape {
    /// The parameters' buffers; None when not training.
    params: Option<HashSet<Key>>,
    /// Buffers whose value depends on a parameter.
    needs: HashSet<Key>,
    /// While set, ops are recorded without their backward (bi-level's earlier iterations).
    detached: bool,
    ops: Vec<Back>,
    /// Where linear layers leave their parameters' gradients for the whole batch (None:
    /// each backward forms its own).
    batch: Option<Rc<BatchWeights>>,
    /// Inputs computed outside the tape, and their gradients ([`Self::with_inputs`]).
    inputs: Vec<(Tensor, Tensor)>,
}

impl Tape {
    /// Records nothing: inference.
    pub fn off() -> Self {
        Tape {
            params: None,
            needs: HashSet::new(),
            detached: false,
            ops: vec![],
            batch: None,
            inputs: vec![],
        }
    }

    /// This tape with `inputs` (x, dx) computed outside it (once for a whole batch): each
    /// x carries a gradient, which the backward adds to dx as it does a parameter's.
    pub fn with_inputs(mut self, inputs: &[(&Tensor, &Tensor)]) -> Self {
        for (x, dx) in inputs {
            if let Some(p) = self.params.as_mut() {
                p.insert(id(x));
            }
            self.inputs.push(((*x).clone(), (*dx).clone()));
        }
        self
    }

    /// This tape with its linear layers' parameter gradients left to `batch`, which forms
    /// them once for every image of a step ([`BatchWeights::close`]).
    pub fn batched(mut self, batch: Rc<BatchWeights>) -> Self {
        self.batch = Some(batch);
        self
    }

    /// A training forward's tape over `params`.
    pub fn training(params: &[Param]) -> Self {
        Tape {
            params: Some(params.iter().map(|p| id(&p.tensor)).collect()),
            ..Self::off()
        }
    }

    pub fn is_training(&self) -> bool {
        self.params.is_some()
    }

    /// Whether x carries a gradient (a parameter, or computed from one on the tape).
    pub fn needs(&self, x: &Tensor) -> bool {
        match &self.params {
            Some(p) => p.contains(&id(x)) || self.needs.contains(&id(x)),
            None => false,
        }
    }

    /// Records ops without their backward until [`Self::attach`] (a detached stretch).
    pub fn detach(&mut self) {
        self.detached = true;
    }

    pub fn attach(&mut self) {
        self.detached = false;
    }

    /// Pushes `back` when training and any input carries a gradient, marking the outputs.
    fn push(
        &mut self,
        inputs: &[&Tensor],
        outputs: &[&Tensor],
        back: impl FnOnce(&mut Graph, &mut Adjoints) -> Result<()> + 'static,
    ) {
        if self.detached || !inputs.iter().any(|x| self.needs(x)) {
            return;
        }
        for y in outputs {
            self.needs.insert(id(y));
        }
        self.ops.push(Box::new(back));
    }

    /// Runs every op's backward, last first, from the loss's gradients already seeded in
    /// `adj`.
    pub fn backward(self, g: &mut Graph, adj: &mut Adjoints) -> Result<()> {
        for back in self.ops.into_iter().rev() {
            back(g, adj)?;
        }
        Ok(())
    }

    /// The gradients' store for this tape's backward, over the parameters' `grads`.
    pub fn adjoints(&self, params: &[Param], grads: &GoldGrads) -> Result<Adjoints> {
        let mut p = HashMap::new();
        for prm in params {
            let d = grads.by_name.get(&prm.tensor.name).ok_or_else(|| {
                Error::Invalid(format!(
                    "GOLD gradients: no gradient for `{}`",
                    prm.tensor.name
                ))
            })?;
            p.insert(id(&prm.tensor), d.clone());
        }
        for (x, dx) in &self.inputs {
            p.insert(id(x), dx.clone());
        }
        Ok(Adjoints {
            params: p,
            needs: self.needs.clone(),
            grads: HashMap::new(),
        })
    }
}

/// The gradients of one backward pass: the parameters' (added to) and each activation
/// buffer's (created by its first contribution).
pub struct Adjoints {
    params: HashMap<Key, Tensor>,
    needs: HashSet<Key>,
    grads: HashMap<Key, Tensor>,
}

impl Adjoints {
    /// y's gradient, shaped like y (None: nothing reached it).
    pub fn of(&self, y: &Tensor) -> Result<Option<Tensor>> {
        match self.grads.get(&id(y)) {
            Some(d) if d.shape == y.shape => Ok(Some(d.clone())),
            Some(d) => d.reshape(&y.shape).map(Some),
            None => Ok(None),
        }
    }

    fn param(&self, t: &Tensor) -> Result<Tensor> {
        self.params
            .get(&id(t))
            .cloned()
            .ok_or_else(|| Error::Invalid(format!("GOLD gradients: no gradient for `{}`", t.name)))
    }

    /// Where an op writes the whole of x's gradient: (tensor, accumulate), None when x
    /// carries none. The first contribution creates it and overwrites.
    pub fn dest(&mut self, g: &Graph, x: &Tensor) -> Result<Option<(Tensor, bool)>> {
        if let Some(d) = self.params.get(&id(x)) {
            return Ok(Some((d.clone(), true)));
        }
        if !self.needs.contains(&id(x)) {
            return Ok(None);
        }
        if let Some(d) = self.of(x)? {
            return Ok(Some((d, true)));
        }
        let d = g.tensor(&d_name(&x.name), &x.shape)?;
        self.grads.insert(id(x), d.clone());
        Ok(Some((d, false)))
    }

    /// As [`Self::dest`] for an op that writes only part of x's gradient: a new one starts
    /// at zero, and the op adds.
    pub fn dest_part(&mut self, g: &mut Graph, x: &Tensor) -> Result<Option<Tensor>> {
        Ok(match self.dest(g, x)? {
            Some((d, true)) => Some(d),
            Some((d, false)) => {
                g.rec.fill(&d.buf, 0);
                Some(d)
            }
            None => None,
        })
    }

    /// [`Self::dest`], or [`Self::dest_part`] when `whole` is false.
    fn dest_cover(
        &mut self,
        g: &mut Graph,
        x: &Tensor,
        whole: bool,
    ) -> Result<Option<(Tensor, bool)>> {
        if whole {
            self.dest(g, x)
        } else {
            Ok(self.dest_part(g, x)?.map(|d| (d, true)))
        }
    }

    /// Seeds x's gradient with d (a loss term's), added to any already there.
    pub fn seed(&mut self, g: &mut Graph, label: &str, x: &Tensor, d: Tensor) -> Result<()> {
        let dx = match self.params.get(&id(x)) {
            Some(p) => Some(p.clone()),
            None if !self.needs.contains(&id(x)) => return Ok(()),
            None => self.of(x)?,
        };
        match dx {
            Some(dx) => g.axpy(label, x.numel(), 1.0, &d, 0, &dx, 0),
            None => {
                self.grads.insert(id(x), d.reshape(&x.shape)?);
                Ok(())
            }
        }
    }

    /// dx (+)= alpha · dy over x's elements.
    pub fn add(
        &mut self,
        g: &mut Graph,
        label: &str,
        x: &Tensor,
        dy: &Tensor,
        alpha: f32,
    ) -> Result<()> {
        match self.dest(g, x)? {
            None => Ok(()),
            Some((dx, true)) => g.axpy(label, x.numel(), alpha, dy, 0, &dx, 0),
            Some((dx, false)) => g.eltwise(
                label,
                x.numel(),
                (dy, Gather::identity(), alpha),
                None,
                Act::None,
                &dx,
                0,
            ),
        }
    }

    /// The gradient of a forward copy y[ys(i)] = alpha · x[xs(i)], i < n: dx[xs(i)] +=
    /// alpha · dy[ys(i)].
    #[allow(clippy::too_many_arguments)]
    fn add_copied(
        &mut self,
        g: &mut Graph,
        label: &str,
        (x, xs, alpha): (&Tensor, Gather, f32),
        n: usize,
        dy: &Tensor,
        ys: Scatter,
    ) -> Result<()> {
        let into = scatter_of(xs, n).ok_or_else(|| {
            Error::Invalid(format!(
                "GOLD backward `{label}`: the copy's read {xs:?} is not one-to-one"
            ))
        })?;
        let from = gather_of(ys);
        match self.dest_cover(g, x, n == x.numel())? {
            None => Ok(()),
            Some((dx, false)) => {
                g.eltwise_to(label, n, (dy, from, alpha), None, Act::None, &dx, into)
            }
            Some((dx, true)) => {
                // In place: element i reads and writes the same place of dx.
                let own = (&dx, gather_of(into), 1.0);
                g.eltwise_to(label, n, (dy, from, alpha), Some(own), Act::None, &dx, into)
            }
        }
    }

    pub fn linear(&self, l: &Linear) -> Result<LinearGrads> {
        LinearGrads::of(l, |t| self.param(t))
    }
}

/// The most bytes of x and D together whose parameter gradients a batch forms at once.
/// Larger uses stay per image, formed right after their backward while x and D are still
/// in cache: their dispatches' fixed cost is small beside their work, and on lavapipe
/// (2 cores, 1 MiB L2 each) re-reading 16 images' 256 × 384 activations at the end of the
/// step cost more than the 15 dispatches it saved per layer.
pub(super) const BATCH_MAX_BYTES: usize = 128 << 10;

/// The small layers' parameter gradients over a batch: each image's backward leaves its
/// layer input x and pre-activation gradient D here, and [`Self::close`] adds Dᵀ x and
/// D's column sums over all images at once. While the step's graph stacks its tensors
/// ([`crate::nn::stack`]), one layer's x and D of every image lie back to back, so each
/// layer's weight and bias gradients are one GEMM each over the batch's rows (k = B · m)
/// instead of B each; uses that do not line up are formed one by one.
#[derive(Default)]
pub struct BatchWeights {
    /// Per layer, in first-use order.
    layers: RefCell<Vec<LayerUses>>,
    /// Per product whose B is a parameter (or a tape's given input), in first-use order.
    gemms: RefCell<Vec<(GemmUse, Vec<XD>)>>,
}

/// A product C = op(A) op(B) (+ bias) whose B and bias gradients a batch forms at once:
/// the shape of one image's, B, and where B's gradient and the bias's go.
struct GemmUse {
    label: String,
    s: GemmShape,
    b: Tensor,
    db: Tensor,
    /// The bias and its gradient.
    bias: Option<(Tensor, Tensor)>,
}

impl GemmUse {
    /// Whether two uses can be one product over their stacked rows.
    fn joins(&self, o: &GemmUse) -> bool {
        let (s, t) = (&self.s, &o.s);
        let pair = |b: &Option<(Tensor, Tensor)>| b.as_ref().map(|b| (id(&b.0), id(&b.1)));
        self.label == o.label
            && (s.n, s.k, s.trans_b, s.ldb, s.off_b, s.bias.is_some())
                == (t.n, t.k, t.trans_b, t.ldb, t.off_b, t.bias.is_some())
            && (s.alpha, s.off_bias) == (t.alpha, t.off_bias)
            && (id(&self.b), id(&self.db)) == (id(&o.b), id(&o.db))
            && pair(&self.bias) == pair(&o.bias)
    }
}

/// One layer's uses in a batch: its gradients, and every use's input x and
/// pre-activation gradient D.
struct LayerUses {
    layer: Linear,
    grads: LinearGrads,
    uses: Vec<XD>,
}

/// A use's (x, D).
type XD = (Tensor, Tensor);

impl BatchWeights {
    /// Whether a use of x and D is formed with the batch's.
    fn takes(x: &Tensor, d: &Tensor) -> bool {
        (x.numel() + d.numel()) * 4 <= BATCH_MAX_BYTES
    }

    fn put(&self, l: &Linear, lg: LinearGrads, x: &Tensor, dpre: &Tensor) {
        let mut layers = self.layers.borrow_mut();
        let pair = (x.clone(), dpre.clone());
        // The same weights with and without the bias (the decoder's factorised first
        // layer) are two layers here.
        let blocks = |l: &Linear| -> Vec<Key> { l.chunks.iter().map(|c| id(&c.1)).collect() };
        let same = |u: &Linear| {
            u.bias.as_ref().map(id) == l.bias.as_ref().map(id) && blocks(u) == blocks(l)
        };
        match layers.iter_mut().find(|u| same(&u.layer)) {
            Some(u) => u.uses.push(pair),
            None => layers.push(LayerUses {
                layer: l.clone(),
                grads: lg,
                uses: vec![pair],
            }),
        }
    }

    fn put_gemm(&self, u: GemmUse, a: &Tensor, dc: &Tensor) {
        let mut gemms = self.gemms.borrow_mut();
        let pair = (a.clone(), dc.clone());
        match gemms.iter_mut().find(|(v, _)| v.joins(&u)) {
            Some((_, uses)) => uses.push(pair),
            None => gemms.push((u, vec![pair])),
        }
    }

    /// Records the parameter gradients (added to) of every use put since the last close,
    /// after the backward that put them.
    pub fn close(&self, g: &mut Graph) -> Result<()> {
        for (u, uses) in self.gemms.take() {
            let dbias = u.bias.as_ref().map(|(_, d)| (d, true));
            over_rows(g, uses, (u.s.k, u.s.n), |g, a, dc| {
                // One use's m, or the stacked rows' (a use's A may be a vector).
                let s = GemmShape {
                    m: a.numel() / u.s.k,
                    ..u.s
                };
                g.gemm_backward(&s, a, &u.b, dc, None, Some((&u.db, true)), dbias, &u.label)
            })?;
        }
        for LayerUses {
            layer: l,
            grads: lg,
            uses,
        } in self.layers.take()
        {
            let cols = (l.in_features, l.out_features);
            over_rows(g, uses, cols, |g, x, d| {
                g.linear_backward(x, &l, Act::None, None, d, None, &lg, true)
            })?;
        }
        Ok(())
    }
}

/// Runs `f` on the uses' x and D, `cols` wide: once on each group that reads as one block
/// of rows ([`Graph::stacked`], padded alike so that row r of x is row r of D), else once
/// per use.
fn over_rows(
    g: &mut Graph,
    uses: Vec<XD>,
    (cx, cd): (usize, usize),
    mut f: impl FnMut(&mut Graph, &Tensor, &Tensor) -> Result<()>,
) -> Result<()> {
    for v in by_place(uses) {
        let xs: Vec<&Tensor> = v.iter().map(|(x, _)| x).collect();
        let ds: Vec<&Tensor> = v.iter().map(|(_, d)| d).collect();
        let whole = g
            .stacked(&xs, cx)
            .zip(g.stacked(&ds, cd))
            .filter(|(x, d)| x.rows() == d.rows());
        match whole {
            Some((x, d)) => f(g, &x, &d)?,
            None => {
                for (x, d) in &v {
                    f(g, x, d)?;
                }
            }
        }
    }
    Ok(())
}

/// Uses grouped by the buffers their x and D lie in, each group in the order of x's place.
fn by_place(uses: Vec<XD>) -> Vec<Vec<XD>> {
    let mut groups: Vec<((u64, u64), Vec<XD>)> = vec![];
    for (x, d) in uses {
        let key = (x.buf.key().0, d.buf.key().0);
        match groups.iter_mut().find(|(k, _)| *k == key) {
            Some((_, v)) => v.push((x, d)),
            None => groups.push((key, vec![(x, d)])),
        }
    }
    groups
        .into_iter()
        .map(|(_, mut v)| {
            v.sort_by_key(|(x, _)| x.buf.offset());
            v
        })
        .collect()
}

/// The gather reading what `s` wrote: the same index for every i.
fn gather_of(s: Scatter) -> Gather {
    Gather::columns(s.div, s.stride, s.off)
}

/// The scatter writing where `x` read, for i < n; None when x reads an element twice.
fn scatter_of(x: Gather, n: usize) -> Option<Scatter> {
    if x.div >= n && x.modulo >= n {
        // i · mstride + off.
        return Some(match x.mstride {
            1 => Scatter::contiguous(x.off),
            m if m > 0 => Scatter {
                div: 1,
                stride: m,
                off: x.off,
            },
            _ => return None,
        });
    }
    (x.mstride == 1 && x.modulo == x.div && x.stride >= x.div).then_some(Scatter {
        div: x.div,
        stride: x.stride,
        off: x.off,
    })
}

/// The forward/backward pairs. Each records its forward on `g` and pushes its backward.
impl Tape {
    /// y = act(x Wᵀ + b).
    pub fn linear(
        &mut self,
        g: &mut Graph,
        name: &str,
        x: &Tensor,
        l: &Linear,
        act: Act,
    ) -> Result<Tensor> {
        let y = g.linear(name, x, l, act)?;
        let (x2, l2, y2, batch) = (x.clone(), l.clone(), y.clone(), self.batch.clone());
        self.push(&with_params(x, l), &[&y], move |g, adj| {
            let Some(dy) = adj.of(&y2)? else {
                return Ok(());
            };
            let lg = adj.linear(&l2)?;
            let dx = adj.dest(g, &x2)?;
            let dx = dx.as_ref().map(|(t, a)| (t, *a));
            match batch.filter(|_| BatchWeights::takes(&x2, &y2)) {
                Some(b) => {
                    let dpre =
                        g.linear_backward_inputs(&x2, &l2, act, Some(&y2), &dy, dx, &lg, None)?;
                    b.put(&l2, lg, &x2, &dpre);
                    Ok(())
                }
                None => g.linear_backward(&x2, &l2, act, Some(&y2), &dy, dx, &lg, true),
            }
        });
        Ok(y)
    }

    /// [`Self::linear`] of image `row` through the batch's product `p` (its forward), the
    /// weight gradient gathered by `wide` and, when `wide` has one, the input gradient
    /// from its batched product ([`super::train::WideGrads`]).
    #[allow(clippy::too_many_arguments)]
    pub(super) fn linear_batched(
        &mut self,
        g: &mut Graph,
        name: &str,
        x: &Tensor,
        l: &Linear,
        act: Act,
        (p, wide, row): (&Product, &Rc<WideLayer>, usize),
    ) -> Result<Tensor> {
        let y = p.through(g, row, x, name)?;
        let (x2, l2, y2, wide) = (x.clone(), l.clone(), y.clone(), wide.clone());
        self.push(&with_params(x, l), &[&y], move |g, adj| {
            let Some(dy) = adj.of(&y2)? else {
                return Ok(());
            };
            let lg = adj.linear(&l2)?;
            let dx = adj.dest(g, &x2)?;
            let pre = Some(&y2);
            match (wide.input_grad(), dx) {
                (Some(ip), Some((dx, acc))) => {
                    // dx = dpre W from the batch's product, after every image put its row.
                    let dpre =
                        g.linear_backward_inputs(&x2, &l2, act, pre, &dy, None, &lg, Some(true))?;
                    wide.put(g, row, &x2, &dpre)?;
                    if acc {
                        let t = g.tensor(&format!("{}.dx", l2.name), &x2.shape)?;
                        ip.mark_and_read(g, row, &t)?;
                        g.axpy(&l2.name, x2.numel(), 1.0, &t, 0, &dx, 0)
                    } else {
                        ip.mark_and_read(g, row, &dx)
                    }
                }
                (_, dx) => {
                    let dx = dx.as_ref().map(|(t, a)| (t, *a));
                    let dpre =
                        g.linear_backward_inputs(&x2, &l2, act, pre, &dy, dx, &lg, Some(true))?;
                    wide.put(g, row, &x2, &dpre)
                }
            }
        });
        Ok(y)
    }

    /// C (+)= alpha · op(A) op(B) (+ bias), without a fused activation.
    #[allow(clippy::too_many_arguments)]
    pub fn gemm(
        &mut self,
        g: &mut Graph,
        s: &GemmShape,
        a: &Tensor,
        b: &Tensor,
        bias: Option<&Tensor>,
        c: &Tensor,
        label: &str,
    ) -> Result<()> {
        if s.act != Act::None {
            return Err(Error::Invalid(format!(
                "GOLD forward `{label}`: a GEMM with a fused activation has no backward here"
            )));
        }
        g.gemm(s, a, b, bias, c, label)?;
        let (s2, a2, b2, bias2, c2) = (*s, a.clone(), b.clone(), bias.cloned(), c.clone());
        let label = label.to_string();
        let batch = self.batch.clone();
        let mut inputs = vec![a, b];
        inputs.extend(bias);
        self.push(&inputs, &[c], move |g, adj| {
            let Some(dc) = adj.of(&c2)? else {
                return Ok(());
            };
            let (ea, eb, _) = s2.extents();
            let whole = |t: &Tensor, off: usize, e: usize| off == 0 && e == t.numel();
            let da = adj.dest_cover(g, &a2, whole(&a2, s2.off_a, ea))?;
            let da = da.as_ref().map(|(t, a)| (t, *a));
            let label = d_name(&label);
            // B a parameter (or an input given to the tape) of a plain product: its
            // gradient, and the bias's, over the whole batch's rows at once.
            let given = |t: &Tensor| adj.params.get(&id(t)).cloned();
            let plain = s2.batch == 1
                && s2.k > 0
                && !s2.trans_a
                && (s2.off_a, s2.off_c) == (0, 0)
                && (s2.lda, s2.ldc) == (s2.k, s2.n)
                && a2.numel() == s2.m * s2.k
                && dc.numel() == s2.m * s2.n
                && matches!(s2.bias, None | Some(crate::nn::BiasAxis::Cols))
                && BatchWeights::takes(&a2, &dc);
            let dbias_given = match &bias2 {
                Some(t) => given(t).map(|d| Some((t.clone(), d))),
                None => Some(None),
            };
            if let (Some(b), true, Some(db), Some(bias)) = (&batch, plain, given(&b2), dbias_given)
            {
                g.gemm_backward(&s2, &a2, &b2, &dc, da, None, None, &label)?;
                b.put_gemm(
                    GemmUse {
                        label,
                        s: s2,
                        b: b2.clone(),
                        db,
                        bias,
                    },
                    &a2,
                    &dc,
                );
                return Ok(());
            }
            let db = adj.dest_cover(g, &b2, whole(&b2, s2.off_b, eb))?;
            let dbias = match &bias2 {
                Some(t) => adj.dest_part(g, t)?,
                None => None,
            };
            g.gemm_backward(
                &s2,
                &a2,
                &b2,
                &dc,
                da,
                db.as_ref().map(|(t, a)| (t, *a)),
                dbias.as_ref().map(|t| (t, true)),
                &label,
            )
        });
        Ok(())
    }

    /// A new tensor `shape` filled by a GEMM.
    #[allow(clippy::too_many_arguments)]
    pub fn gemm_new(
        &mut self,
        g: &mut Graph,
        s: &GemmShape,
        a: &Tensor,
        b: &Tensor,
        bias: Option<&Tensor>,
        shape: &[usize],
        name: &str,
    ) -> Result<Tensor> {
        let c = g.tensor(name, shape)?;
        self.gemm(g, s, a, b, bias, &c, name)?;
        Ok(c)
    }

    /// y[ys(i)] = alpha · x[xs(i)], i < n, into part of y.
    #[allow(clippy::too_many_arguments)]
    pub fn copy(
        &mut self,
        g: &mut Graph,
        name: &str,
        (x, xs, alpha): (&Tensor, Gather, f32),
        n: usize,
        y: &Tensor,
        ys: Scatter,
    ) -> Result<()> {
        g.eltwise_to(name, n, (x, xs, alpha), None, Act::None, y, ys)?;
        let (x2, y2, label) = (x.clone(), y.clone(), d_name(name));
        self.push(&[x], &[y], move |g, adj| {
            let Some(dy) = adj.of(&y2)? else {
                return Ok(());
            };
            adj.add_copied(g, &label, (&x2, xs, alpha), n, &dy, ys)
        });
        Ok(())
    }

    /// x's columns [c0, c0 + cols) into a new tensor [rows, cols].
    pub fn columns(
        &mut self,
        g: &mut Graph,
        name: &str,
        x: &Tensor,
        c0: usize,
        cols: usize,
    ) -> Result<Tensor> {
        let y = g.columns(name, x, c0, cols)?;
        let (x2, y2, label) = (x.clone(), y.clone(), d_name(name));
        let xs = Gather::columns(cols, x.cols(), c0);
        self.push(&[x], &[&y], move |g, adj| {
            let Some(dy) = adj.of(&y2)? else {
                return Ok(());
            };
            let n = y2.numel();
            adj.add_copied(g, &label, (&x2, xs, 1.0), n, &dy, Scatter::contiguous(0))
        });
        Ok(y)
    }

    /// alpha · x into a new tensor.
    pub fn scale(&mut self, g: &mut Graph, name: &str, x: &Tensor, alpha: f32) -> Result<Tensor> {
        let y = g.tensor(name, &x.shape)?;
        self.copy(
            g,
            name,
            (x, Gather::identity(), alpha),
            x.numel(),
            &y,
            Scatter::contiguous(0),
        )?;
        Ok(y)
    }

    /// a + b (same shape).
    pub fn add(&mut self, g: &mut Graph, name: &str, a: &Tensor, b: &Tensor) -> Result<Tensor> {
        let y = g.add(name, a, b)?;
        let (a2, b2, y2, label) = (a.clone(), b.clone(), y.clone(), d_name(name));
        self.push(&[a, b], &[&y], move |g, adj| {
            let Some(dy) = adj.of(&y2)? else {
                return Ok(());
            };
            adj.add(g, &label, &a2, &dy.reshape(&a2.shape)?, 1.0)?;
            adj.add(g, &label, &b2, &dy.reshape(&b2.shape)?, 1.0)
        });
        Ok(y)
    }

    /// [R, C] → [C, R].
    pub fn transpose(&mut self, g: &mut Graph, name: &str, x: &Tensor) -> Result<Tensor> {
        let y = g.transpose(name, x)?;
        let (x2, y2, label) = (x.clone(), y.clone(), d_name(name));
        self.push(&[x], &[&y], move |g, adj| {
            let Some(dy) = adj.of(&y2)? else {
                return Ok(());
            };
            let dt = g.transpose(&label, &dy)?;
            adj.add(g, &label, &x2, &dt.reshape(&x2.shape)?, 1.0)
        });
        Ok(y)
    }

    pub fn layer_norm(
        &mut self,
        g: &mut Graph,
        name: &str,
        x: &Tensor,
        ln: &LayerNorm,
    ) -> Result<NormOut> {
        let out = g.layer_norm(name, x, Some(ln), 0.0)?;
        let (x2, ln2, o2, label) = (x.clone(), ln.clone(), out.clone(), d_name(name));
        self.push(&[x, &ln.weight, &ln.bias], &[&out.y], move |g, adj| {
            let Some(dy) = adj.of(&o2.y)? else {
                return Ok(());
            };
            let lg = LayerNormGrads::of(&ln2, |t| adj.param(t))?;
            let dx = adj.dest(g, &x2)?;
            g.layer_norm_backward(
                &label,
                &x2,
                &o2.stats,
                Some(&ln2),
                &dy,
                dx.as_ref().map(|(t, a)| (t, *a)),
                Some((&lg, true)),
            )
        });
        Ok(out)
    }

    /// softmax along `axis` (or its (x + ε)/Σ normalisation).
    pub fn softmax(
        &mut self,
        g: &mut Graph,
        name: &str,
        x: &Tensor,
        axis: usize,
        mode: SoftmaxMode,
    ) -> Result<Tensor> {
        let y = g.softmax(name, x, axis, mode)?;
        let (x2, y2, label) = (x.clone(), y.clone(), d_name(name));
        self.push(&[x], &[&y], move |g, adj| {
            let Some(dy) = adj.of(&y2)? else {
                return Ok(());
            };
            let Some((dx, acc)) = adj.dest(g, &x2)? else {
                return Ok(());
            };
            g.softmax_backward(&label, &x2, &y2, axis, mode, &dy, (&dx, acc))
        });
        Ok(y)
    }

    /// μ + σ ε by `r` (μ and the log-scale may be one tensor's two halves).
    pub fn reparam(
        &mut self,
        g: &mut Graph,
        name: &str,
        mu: &Tensor,
        ls: &Tensor,
        r: Reparam,
    ) -> Result<Tensor> {
        let y = g.reparam(name, mu, ls, r)?;
        let (mu2, ls2, y2, label) = (mu.clone(), ls.clone(), y.clone(), d_name(name));
        self.push(&[mu, ls], &[&y], move |g, adj| {
            let Some(dy) = adj.of(&y2)? else {
                return Ok(());
            };
            if id(&mu2) == id(&ls2) {
                let Some((d, acc)) = adj.dest(g, &mu2)? else {
                    return Ok(());
                };
                return g.reparam_backward(&label, &ls2, r, &dy, &d, &d, acc);
            }
            match (adj.dest_part(g, &mu2)?, adj.dest_part(g, &ls2)?) {
                (Some(dmu), Some(dls)) => {
                    g.reparam_backward(&label, &ls2, r, &dy, &dmu, &dls, true)
                }
                _ => Err(Error::Invalid(format!(
                    "GOLD backward `{label}`: a sample with only one of μ, log σ trained"
                ))),
            }
        });
        Ok(y)
    }

    /// One GRU step h' = GRU(u, s).
    pub fn gru(
        &mut self,
        g: &mut Graph,
        name: &str,
        u: &Tensor,
        s: &Tensor,
        cell: &Gru,
    ) -> Result<GruOut> {
        let out = g.gru(name, u, s, cell)?;
        let (u2, s2, c2, o2, label) = (
            u.clone(),
            s.clone(),
            cell.clone(),
            out.clone(),
            d_name(name),
        );
        let batch = self.batch.clone();
        let mut inputs = with_params(u, &cell.ih);
        inputs.push(s);
        self.push(&inputs, &[&out.h], move |g, adj| {
            let Some(dh) = adj.of(&o2.h)? else {
                return Ok(());
            };
            let gg = crate::nn::backward::GruGrads {
                ih: adj.linear(&c2.ih)?,
                hh: adj.linear(&c2.hh)?,
            };
            let du = adj.dest(g, &u2)?;
            let ds = match adj.dest(g, &s2)? {
                Some(d) => d,
                // The old state carries no gradient: a scratch target.
                None => (g.tensor(&format!("{label}.unused"), &s2.shape)?, false),
            };
            let du = du.as_ref().map(|(t, a)| (t, *a));
            let ds = (&ds.0, ds.1);
            match batch.as_ref().filter(|_| BatchWeights::takes(&u2, &o2.gi)) {
                Some(b) => {
                    let (dgi, dgh) =
                        g.gru_backward(&label, &u2, &s2, &c2, &o2, &dh, du, ds, &gg, None)?;
                    b.put(&c2.ih, gg.ih, &u2, &dgi);
                    b.put(&c2.hh, gg.hh, &s2, &dgh);
                    Ok(())
                }
                None => g
                    .gru_backward(&label, &u2, &s2, &c2, &o2, &dh, du, ds, &gg, Some(true))
                    .map(|_| ()),
            }
        });
        Ok(out)
    }

    /// y [N, F] (+)= Σ_k w[k, p] x[k, p, ·] ([`MixMode::Mix`]).
    #[allow(clippy::too_many_arguments)]
    pub fn mix(
        &mut self,
        g: &mut Graph,
        name: &str,
        s: &MixShape,
        w: &Tensor,
        x: &Tensor,
        y: &Tensor,
        accumulate: bool,
    ) -> Result<()> {
        g.mix(name, MixMode::Mix, s, w, x, y, accumulate)?;
        let (s2, w2, x2, y2, label) = (*s, w.clone(), x.clone(), y.clone(), d_name(name));
        self.push(&[w, x], &[y], move |g, adj| {
            let Some(dy) = adj.of(&y2)? else {
                return Ok(());
            };
            let whole_w = s2.off_w == 0 && s2.slots * s2.n == w2.numel();
            if let Some((dw, acc)) = adj.dest_cover(g, &w2, whole_w)? {
                g.mix(&label, MixMode::WeightGrad, &s2, &dw, &x2, &dy, acc)?;
            }
            let whole_x = s2.ldx == s2.f && s2.slots * s2.n * s2.f == x2.numel();
            if let Some((dx, acc)) = adj.dest_cover(g, &x2, whole_x)? {
                g.mix(&label, MixMode::SlotGrad, &s2, &w2, &dx, &dy, acc)?;
            }
            Ok(())
        });
        Ok(())
    }

    /// y = act(u_k + v_p) over [K, P, H]: u [K, H] broadcast over P, v [P, H] over K.
    pub fn broadcast_sum(
        &mut self,
        g: &mut Graph,
        name: &str,
        u: &Tensor,
        v: &Tensor,
        act: Act,
    ) -> Result<Tensor> {
        let (k, p, h) = (u.rows(), v.rows(), u.cols());
        let y = g.tensor(name, &[k * p, h])?;
        let per_slot = Gather {
            div: p * h,
            stride: h,
            modulo: h,
            mstride: 1,
            off: 0,
        };
        g.eltwise(
            name,
            k * p * h,
            (u, per_slot, 1.0),
            Some((v, Gather::periodic(p * h), 1.0)),
            act,
            &y,
            0,
        )?;
        let (u2, v2, y2, label) = (u.clone(), v.clone(), y.clone(), d_name(name));
        self.push(&[u, v], &[&y], move |g, adj| {
            let Some(dy) = adj.of(&y2)? else {
                return Ok(());
            };
            let dpre = if act == Act::None {
                dy
            } else {
                let t = g.tensor(&format!("{label}.pre"), &dy.shape)?;
                g.act_backward(&label, &y2, act, &dy, (&t, false))?;
                t
            };
            if let Some((du, acc)) = adj.dest(g, &u2)? {
                g.sum_rows(&format!("{label}.slot"), &dpre, k, p, h, (&du, acc))?;
            }
            if let Some((dv, acc)) = adj.dest(g, &v2)? {
                g.sum_rows(&format!("{label}.pos"), &dpre, 1, k, p * h, (&dv, acc))?;
            }
            Ok(())
        });
        Ok(y)
    }

    /// y = act(conv(x)), with the columns the backward reads.
    pub fn conv2d(
        &mut self,
        g: &mut Graph,
        name: &str,
        x: &Tensor,
        conv: &Conv2d,
        act: Act,
    ) -> Result<Tensor> {
        let (cols, y) = g.conv2d(name, x, conv, act)?;
        let (x2, c2, y2) = (x.clone(), conv.clone(), y.clone());
        self.push(&[x, &conv.weight], &[&y], move |g, adj| {
            let Some(dy) = adj.of(&y2)? else {
                return Ok(());
            };
            let cg = Conv2dGrads::of(&c2, |t| adj.param(t))?;
            let dx = adj.dest(g, &x2)?;
            g.conv2d_backward(
                &x2,
                &c2,
                act,
                &cols,
                &y2,
                &dy,
                dx.as_ref().map(|(t, a)| (t, *a)),
                &cg,
                true,
            )
        });
        Ok(y)
    }

    /// y is x from here on for the gradient: the backward adds y's gradient to x's
    /// (bi-level's straight-through link from the last iteration to the initial slots).
    pub fn straight(&mut self, x: &Tensor, y: &Tensor, label: &str) {
        let (x2, y2, label) = (x.clone(), y.clone(), d_name(label));
        self.push(&[x], &[y], move |g, adj| {
            let Some(dy) = adj.of(&y2)? else {
                return Ok(());
            };
            adj.add(g, &label, &x2, &dy, 1.0)
        });
    }
}

/// A layer's input and parameters: what decides whether its op is differentiated.
fn with_params<'t>(x: &'t Tensor, l: &'t Linear) -> Vec<&'t Tensor> {
    let mut v = vec![x];
    v.extend(l.chunks.iter().map(|(_, w)| w));
    v.extend(&l.bias);
    v
}
